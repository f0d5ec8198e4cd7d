"""Throughput of the batched training simulator with full observations (camera, voxels, labels, costs).

    .venv/bin/python bench/batch_sim.py --num-envs 64 --device cpu
    .venv/bin/python bench/batch_sim.py --num-envs 4096 --device cuda --compile

Prints env-steps/s of the batched sim, of a baseline measured in the same run (the same sim stepped one env
at a time in a Python loop, i.e. what a per-env simulator would do), their ratio, and memory per env
(CUDA: peak allocated / envs; CPU: the State's tensors / envs, plus the process's peak RSS).
"""

from __future__ import annotations

import dataclasses
import json
import platform
import resource
import time
from dataclasses import dataclass

import torch
from cobotguard_train.sim.config import TASKS
from cobotguard_train.sim.env import BatchedSim, State, use_compiled
from cobotguard_train.sim.safety import BatchedSafetyFilter


@dataclass(frozen=True)
class BenchConfig:
    num_envs: int = 64
    device: str = "cpu"
    task: str = "default"  # a training distribution of ``cobotguard_train.sim.config.TASKS``
    steps: int = 20
    warmup: int = 3
    threads: int = 1  # torch intra-op threads (CPU); 1 unless measuring threading
    env_chunk: int = 0  # envs ray-cast at once; 0 keeps the task's
    stride: float = 0.0  # camera ray stride (a float); 0 keeps the task's
    camera_period: int = 0  # render every n-th step (3 = the deployed 15 Hz camera); 0 keeps the task's
    compile: bool = False  # torch.compile the ray tests
    compile_arm: bool = False  # and the tick's fixed-shape part (safety filter .. rewards; sim.env.use_compiled)
    reset_pool: int = -1  # episodes drawn ahead for resets (BatchedSim); -1 keeps the device's default, 0 none
    no_labels: bool = False  # skip the grid labels (what policy rollouts and the evaluator do)
    safety_levels: int = 0  # TCP-speed bisection halvings per kinematics pass (sim/safety.py); 0 = the device's default
    baseline_envs: int = 4  # envs stepped one by one for the baseline (0 skips it)
    baseline_steps: int = 5


def state_bytes(s: State) -> int:
    n = 0
    for f in dataclasses.fields(s):
        x = getattr(s, f.name)
        for t in x.values() if isinstance(x, dict) else (x if isinstance(x, tuple) else [x]):
            n += t.numel() * t.element_size()
    return n


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_steps(sim: BatchedSim, steps: int, warmup: int, device: str) -> tuple[float, State, float]:
    """Seconds per step of ``sim`` (after ``warmup`` steps), the last state, and the seconds of the reset and the
    warm-up steps (where torch.compile compiles)."""
    g = torch.Generator(device=device).manual_seed(0)
    t0 = time.perf_counter()
    s = sim.reset(g)
    a = 0.02 * torch.randn(sim.num_envs, sim.kin.dof, device=device, generator=g)
    for _ in range(warmup):
        s = sim.step(s, a, g)
    _sync(device)
    t1 = time.perf_counter()
    for _ in range(steps):
        s = sim.step(s, a, g)
    _sync(device)
    return (time.perf_counter() - t1) / steps, s, t1 - t0


def main(cfg: BenchConfig) -> dict:
    torch.set_num_threads(cfg.threads)
    task = TASKS[cfg.task]
    cc = task.camera
    cc = dataclasses.replace(cc, env_chunk=cfg.env_chunk or cc.env_chunk, stride=cfg.stride or cc.stride,
                             period_steps=cfg.camera_period or cc.period_steps)
    task = dataclasses.replace(task, camera=cc)
    if cfg.compile or cfg.compile_arm:
        use_compiled(camera=cfg.compile, arm=cfg.compile_arm)
    if cfg.device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    sim = BatchedSim(task, cfg.num_envs, cfg.device, labels=not cfg.no_labels,
                     reset_pool=None if cfg.reset_pool < 0 else cfg.reset_pool)
    if cfg.safety_levels:
        sim.safety = BatchedSafetyFilter(sim.kin, task.control_dt_s, levels_per_pass=cfg.safety_levels)
    sec, s, warm_s = time_steps(sim, cfg.steps, cfg.warmup, cfg.device)
    res = {
        "num_envs": cfg.num_envs, "device": cfg.device, "task": cfg.task, "stride": cc.stride,
        "rays_per_env": sim.rays.height * sim.rays.width, "rays_cast_per_env": int(sim.rays.cast_index.numel()),
        "env_chunk": cc.env_chunk, "compile": cfg.compile, "compile_arm": cfg.compile_arm,
        "safety_levels": sim.safety.levels, "reset_pool": sim.reset_pool,
        "labels": sim.labels,
        "threads": cfg.threads, "warmup_s": warm_s, "step_ms": 1e3 * sec, "env_steps_per_s": cfg.num_envs / sec,
        "state_bytes_per_env": state_bytes(s) / cfg.num_envs,
    }
    if cfg.device.startswith("cuda"):
        res["gpu"] = torch.cuda.get_device_name()
        res["peak_gpu_bytes_per_env"] = torch.cuda.max_memory_allocated() / cfg.num_envs
    else:
        res["cpu"] = platform.processor() or platform.machine()
        res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if cfg.baseline_envs:
        one = BatchedSim(task, 1, cfg.device)
        per = [time_steps(one, cfg.baseline_steps, 1, cfg.device)[0] for _ in range(cfg.baseline_envs)]
        res["baseline_env_steps_per_s"] = cfg.baseline_envs / sum(per)
        res["speedup_vs_per_env_loop"] = res["env_steps_per_s"] / res["baseline_env_steps_per_s"]
    print(f"batched  {cfg.num_envs:6d} envs on {cfg.device}: {res['env_steps_per_s']:10.0f} env-steps/s "
          f"({res['step_ms']:.1f} ms/step, {res['rays_cast_per_env']} of {res['rays_per_env']} rays cast per env)")
    if cfg.baseline_envs:
        print(f"baseline per-env loop        : {res['baseline_env_steps_per_s']:10.0f} env-steps/s  "
              f"-> ratio {res['speedup_vs_per_env_loop']:.1f}x")
    mem = res.get("peak_gpu_bytes_per_env", res["state_bytes_per_env"])
    print(f"memory per env: {mem / 1024:.1f} KiB ({'peak GPU' if 'gpu' in res else 'state tensors'})")
    print(json.dumps(res))
    return res


def parse(argv: list[str] | None = None) -> BenchConfig:
    """``--num-envs 4096 --compile ...`` -> BenchConfig (argparse: the GPU box has only torch + numpy)."""
    import argparse

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(BenchConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            p.add_argument(flag, action="store_true")
        else:
            p.add_argument(flag, type=type(f.default), default=f.default)
    return BenchConfig(**vars(p.parse_args(argv)))


if __name__ == "__main__":
    main(parse())
