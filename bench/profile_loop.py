"""Where a training loop's time goes: the distillation rollout (sim + camera + perception + teacher + student) or
the simulator alone, stage by stage and kernel by kernel.

    PYTHONPATH=shared:training .venv/bin/python bench/profile_loop.py --num-envs 64 --device cpu --steps 6
    PYTHONPATH=shared:training python bench/profile_loop.py --num-envs 4096 --device cuda --compile --out $OUT/prof

Three measurements of the same loop, in one run:
1. **plain**: env-steps/s of ``steps`` control steps as training runs them (no synchronisation added);
2. **stages**: the same steps with each stage (safety filter, joint physics, scene and costs, target resampling,
   camera render, voxelize, episode resets, perception network, teacher features, actor forwards) wrapped in a
   timer that synchronises the device before and after: the wall seconds each stage holds the loop, which add
   up to more than (1) on a GPU, since nothing overlaps;
3. **kernels**: ``torch.profiler`` over ``steps`` plain steps: the top operators by device (or CPU) self time,
   the number of kernel launches and of host-device synchronisations per step.

The GPU box has only torch and numpy: argparse, no tyro. JSON and the profiler's tables go to ``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import time
from collections import defaultdict
from pathlib import Path

import torch
from cobotguard.learn.perception import load_model
from cobotguard.learn.policy import load_policy
from cobotguard_train.policy import task as task_mod
from cobotguard_train.policy.distill import clearance_student
from cobotguard_train.policy.task import PolicyTask, task_for
from cobotguard_train.sim import camera as cam
from cobotguard_train.sim import env as env_mod
from cobotguard_train.sim.config import TASKS
from cobotguard_train.sim.env import BatchedSim, use_compiled
from torch.utils._python_dispatch import TorchDispatchMode


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


class OpCounter(TorchDispatchMode):
    """Counts the aten operators dispatched (on a GPU each is a kernel launch or a host-side op)."""

    def __init__(self):
        super().__init__()
        self.n = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.n += 1
        return func(*args, **(kwargs or {}))


class StageTimer:
    """Wraps callables so that each call's wall time (device synchronised around it) adds to its stage, and,
    with ``counter`` set, the aten operators it dispatches."""

    def __init__(self, device: torch.device):
        self.device, self.sec, self.calls, self.depth = device, defaultdict(float), defaultdict(int), 0
        self.ops: dict[str, int] = defaultdict(int)
        self.active = False
        self.counter: OpCounter | None = None

    def wrap(self, name: str, fn):
        def timed(*a, **kw):
            if not self.active or self.depth:  # nested stages count in the outer one only
                return fn(*a, **kw)
            _sync(self.device)
            t0 = time.perf_counter()
            n0 = self.counter.n if self.counter else 0
            self.depth += 1
            try:
                return fn(*a, **kw)
            finally:
                self.depth -= 1
                _sync(self.device)
                if self.counter:
                    self.ops[name] += self.counter.n - n0
                else:
                    self.sec[name] += time.perf_counter() - t0
                    self.calls[name] += 1
        return timed


def instrument(timer: StageTimer, sim: BatchedSim, teacher=None, student=None) -> None:
    """Route the loop's stages through ``timer`` (instance attributes and the modules' globals)."""
    sim.safety = _Callable(timer.wrap("safety filter", sim.safety))
    sim.dynamics.step = timer.wrap("joint physics", sim.dynamics.step)
    sim._sample_targets = timer.wrap("target resampling", sim._sample_targets)
    sim.reset_done = timer.wrap("episode resets (sample + render)", sim.reset_done)
    env_mod.cost_fns.cost_indicators = timer.wrap("costs (scene SDF)", env_mod.cost_fns.cost_indicators)
    env_mod.move = timer.wrap("scene motion", env_mod.move)
    env_mod.cam.cast = timer.wrap("camera ray casting", cam.cast)
    env_mod.cam.sensor_effects = timer.wrap("depth noise", cam.sensor_effects)
    env_mod.cam.voxelize = timer.wrap("voxelize", cam.voxelize)
    env_mod.lab.esdf_grid = timer.wrap("labels: ESDF grid", env_mod.lab.esdf_grid)
    env_mod.lab.occluded = timer.wrap("labels: occlusion", env_mod.lab.occluded)
    if teacher is None:
        return
    task_mod.perceive = timer.wrap("perception network", task_mod.perceive)
    task_mod.privileged_features = timer.wrap("teacher features (clearances)", task_mod.privileged_features)
    teacher.forward = timer.wrap("teacher forward", teacher.forward)
    student.forward = timer.wrap("student forward", student.forward)


class _Callable:
    def __init__(self, fn):
        self.fn = fn
        self.levels = getattr(fn, "levels", None)

    def __call__(self, *a, **kw):
        return self.fn(*a, **kw)


def build_sim(args):
    """The simulator alone with full observations (camera, voxels, labels, costs), as ``bench/batch_sim.py``."""
    device = torch.device(args.device)
    gen = torch.Generator(device=device).manual_seed(0)
    task = TASKS[args.task]
    if args.camera_period:
        task = dataclasses.replace(task, camera=dataclasses.replace(task.camera, period_steps=args.camera_period))
    if device.type == "cuda" and (args.compile or args.compile_arm):
        use_compiled(camera=args.compile, arm=args.compile_arm)
    sim = BatchedSim(task, args.num_envs, device)
    box = {"state": sim.reset(gen)}
    action = 0.02 * torch.randn(args.num_envs, sim.kin.dof, device=device, generator=gen)

    def step() -> None:
        box["state"] = sim.step(box["state"], action, gen)

    return device, sim, task, step


def build(args):
    device = torch.device(args.device)
    gen = torch.Generator(device=device).manual_seed(0)
    teacher, _ = load_policy(Path(args.teacher), device, allow_privileged=True)
    perception, info = load_model(Path(args.perception), device)
    teacher.requires_grad_(False)
    perception.requires_grad_(False)
    student = clearance_student(teacher, perception)
    student.requires_grad_(False)
    task = task_for(TASKS[args.task], info)
    if args.camera_period:
        task = dataclasses.replace(task, camera=dataclasses.replace(task.camera, period_steps=args.camera_period))
    if device.type == "cuda" and (args.compile or args.compile_arm):
        use_compiled(camera=args.compile, arm=args.compile_arm)
    env = PolicyTask(task, args.num_envs, device, student.cfg, perception, gen, teacher_obs=True)
    return device, gen, env, teacher, student


def step(env: PolicyTask, teacher, student, gen, clip: float, noise: float = 0.2) -> None:
    """One control step of the distillation rollout after its teacher is done driving (beta 0)."""
    with torch.no_grad():
        teacher(env.teacher_obs).clamp(-clip, clip)  # the label
        u = student(env.obs)
        env.step(u + noise * torch.randn(u.shape, device=u.device, generator=gen))


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--loop", choices=("distill", "sim"), default="distill",
                   help="distill: the clearance student's DAgger rollout; sim: the simulator alone, labels on")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--device", default="cpu")
    p.add_argument("--task", default="static")
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--warmup", type=int, default=6)
    p.add_argument("--compile", action="store_true", help="the camera's ray tests through torch.compile")
    p.add_argument("--compile-arm", action="store_true", help="and the tick's fixed-shape part (sim.env.use_compiled)")
    p.add_argument("--camera-period", type=int, default=0, help="0 keeps the perception model's")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--teacher", default="models/candidates/policy-teacher-it616.pt")
    p.add_argument("--perception", default="models/candidates/perception-s4-it358.pt")
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.loop == "sim":
        device, sim, task, one = build_sim(args)
        teacher = student = None
    else:
        device, gen, env, teacher, student = build(args)
        sim, task = env.sim, env.cfg
        clip = student.cfg.action_clip

        def one() -> None:
            step(env, teacher, student, gen, clip)
    res: dict = {"loop": args.loop, "num_envs": args.num_envs, "device": str(device), "task": args.task,
                 "compile": args.compile, "compile_arm": args.compile_arm, "camera_period": task.camera.period_steps,
                 "camera_stride": task.camera.stride, "steps": args.steps}
    if device.type == "cuda":
        res["gpu"] = torch.cuda.get_device_name()
    for _ in range(args.warmup):
        one()
    _sync(device)

    # 1. plain
    t0 = time.perf_counter()
    for _ in range(args.steps):
        one()
    _sync(device)
    plain = (time.perf_counter() - t0) / args.steps
    res.update(plain_step_ms=1e3 * plain, plain_env_steps_per_s=args.num_envs / plain)
    print(f"plain  : {1e3 * plain:8.1f} ms/step  {args.num_envs / plain:9.0f} env-steps/s")

    # 3. kernels (before the instrumentation, which adds synchronisations)
    acts = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        acts.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=acts) as prof:
        for _ in range(args.steps):
            one()
        _sync(device)
    ka = prof.key_averages()
    sort = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    table = ka.table(sort_by=sort, row_limit=args.top)
    by_count = ka.table(sort_by="count", row_limit=args.top)
    counts = {e.key: e.count for e in ka}
    launches = sum(c for k, c in counts.items() if k in ("cudaLaunchKernel", "cuLaunchKernel", "cudaLaunchKernelExC"))
    syncs = sum(c for k, c in counts.items() if k in ("cudaStreamSynchronize", "cudaDeviceSynchronize",
                                                      "aten::_local_scalar_dense", "aten::item", "aten::nonzero"))
    aten_ops = sum(c for k, c in counts.items() if k.startswith("aten::"))
    res.update(kernel_launches_per_step=launches / args.steps, syncs_per_step=syncs / args.steps,
               aten_ops_per_step=aten_ops / args.steps,
               item_per_step=counts.get("aten::_local_scalar_dense", 0) / args.steps,
               nonzero_per_step=counts.get("aten::nonzero", 0) / args.steps)
    print(f"kernels: {res['kernel_launches_per_step']:.0f} launches, {res['aten_ops_per_step']:.0f} aten ops, "
          f"{res['item_per_step']:.1f} .item(), {res['nonzero_per_step']:.1f} nonzero per step")

    # 2. stages
    timer = StageTimer(device)
    instrument(timer, sim, teacher, student)
    timer.active = True
    t0 = time.perf_counter()
    for _ in range(args.steps):
        one()
    _sync(device)
    total = time.perf_counter() - t0
    timer.active = False
    stages = {k: 1e3 * v / args.steps for k, v in sorted(timer.sec.items(), key=lambda kv: -kv[1])}
    stages["(rest: the loop's own glue)"] = 1e3 * total / args.steps - sum(stages.values())
    res.update(instrumented_step_ms=1e3 * total / args.steps, stage_ms_per_step=stages,
               stage_calls_per_step={k: v / args.steps for k, v in timer.calls.items()})
    # 4. operators per stage (a dispatch mode sees every aten call; slower, so timed apart)
    timer.counter = OpCounter()
    timer.active = True
    with timer.counter:
        for _ in range(args.steps):
            one()
    _sync(device)
    timer.active = False
    ops = {k: v / args.steps for k, v in timer.ops.items()}
    ops["(rest: the loop's own glue)"] = timer.counter.n / args.steps - sum(ops.values())
    res["stage_aten_ops_per_step"] = ops
    print(f"stages (synchronised, {1e3 * total / args.steps:.1f} ms/step; aten ops per step, "
          f"{timer.counter.n / args.steps:.0f} in all):")
    for k, v in stages.items():
        print(f"  {v:8.2f} ms  {100 * v / (1e3 * total / args.steps):5.1f} %  {ops.get(k, 0):7.0f} ops  {k}")
    print(table)
    print(by_count)
    print(json.dumps(res))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "profile.json").write_text(json.dumps(res, indent=1) + "\n")
        (out / "kernels.txt").write_text(table + "\n\n" + by_count + "\n")
    return res


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        main()
