"""Values the training loops read back from the device to Python, per tick, and where (on a GPU each one stalls the
launch queue until the device catches up: docs/training_sim.md, "Reads back to the host"):

    PYTHONPATH=shared:training .venv/bin/python bench/readbacks.py [--envs 8] [--ticks 12]

Counts every ``.item()`` / ``bool(t)`` (``aten._local_scalar_dense``), ``nonzero`` and ``is_nonzero`` by a torch
dispatch mode on the CPU, where the same code runs as on CUDA except where it asks ``sample_targets_every_tick``
(set here both ways) or the evaluator's device: the simulator's tick alone, a DAgger rollout (sim + camera +
perception + teacher + student, the policy trainer's loop shares its tally and timer) and a Table III row's tick at
the deployed threshold. Prints one JSON line per loop: read-backs per tick, by site; ``cpu_tensor`` marks those
whose tensor lives on the CPU whatever the device (the sim's clock: no device round trip).
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

import torch
from cobotguard_train.readbacks import ReadBacks


def _on_cpu(dtype: torch.dtype) -> bool:
    """The sim's clock, the one long 0-d tensor read each tick, lives on the CPU by design: no device round trip."""
    return dtype == torch.long


def report(loop: str, hits: collections.Counter, ticks: int, **extra) -> dict:
    sites = {f"{op} {site}" + (" (cpu_tensor)" if _on_cpu(dtype) else ""): round(n / ticks, 3)
             for (op, site, dtype), n in hits.most_common()}
    device = sum(n for (_, _, dtype), n in hits.items() if not _on_cpu(dtype)) / ticks
    row = {"loop": loop, "ticks": ticks, "device_read_backs_per_tick": round(device, 3), **extra, "sites": sites}
    print(json.dumps(row))
    return row


def sim_tick(envs: int, ticks: int, every: bool) -> dict:
    from cobotguard_train.sim.config import TASKS
    from cobotguard_train.sim.env import BatchedSim

    sim = BatchedSim(TASKS["default"], envs, "cpu", reset_pool=envs)
    sim.sample_targets_every_tick = every
    g = torch.Generator().manual_seed(0)
    s = sim.reset(g)
    a = torch.zeros(envs, sim.kin.dof)
    s = sim.step(s, a, g)
    with ReadBacks(sites=True) as m:
        for _ in range(ticks):
            s = sim.step(s, a, g)
    return report("sim", m.sites, ticks, sample_targets_every_tick=every)


def distill_rollout(envs: int, ticks: int) -> dict:
    from cobotguard_train.policy.distill import DistillConfig, Distiller

    cfg = DistillConfig(teacher=Path("models/candidates/policy-teacher-it616.pt"),
                        perception=Path("models/perception.pt"), out_dir=Path("unused"), num_envs=envs,
                        steps_per_env=ticks, iterations=1, beta_iterations=2, device="cpu")
    d = Distiller(cfg)
    d.env.sim.sample_targets_every_tick = True
    with ReadBacks(sites=True) as m:
        d.rollout()
    return report("distill rollout", m.sites, ticks, sample_targets_every_tick=True)


def eval_row(envs: int, ticks: int, threshold: float) -> dict:
    from cobotguard_train import eval_batched as eb
    from cobotguard_train.sim import env as env_mod

    built = []
    init = env_mod.BatchedSim.__init__

    def every_tick(self, *a, **k):  # the evaluator builds its own sim: draw targets as on CUDA
        init(self, *a, **k)
        self.sample_targets_every_tick = True
        built.append(self)

    env_mod.BatchedSim.__init__ = every_tick
    try:
        with ReadBacks(sites=True) as m:
            eb.evaluate(eb.BatchedEvalArgs(controller="ours", mode="protective", episodes=envs, batch=envs, seed=0,
                                           device="cpu", task="static", critic_threshold=threshold,
                                           episode_s=ticks * 0.02), progress=False)
    finally:
        env_mod.BatchedSim.__init__ = init
    per_tick = collections.Counter({k: n for k, n in m.sites.items() if n >= ticks})  # set-up and summary left out
    return report("eval row", per_tick, ticks, critic_threshold=threshold,
                  note="the IK check is skipped only on the CPU; on CUDA the IK runs for every env without asking")


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--ticks", type=int, default=12)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    return [sim_tick(a.envs, a.ticks, every=False), sim_tick(a.envs, a.ticks, every=True),
            distill_rollout(a.envs, a.ticks), eval_row(a.envs, a.ticks, 0.65), eval_row(a.envs, a.ticks, 0.0)]


if __name__ == "__main__":
    main()
