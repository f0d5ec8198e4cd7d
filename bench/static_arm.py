"""How many Table III episodes collide with an arm that never moves: the collisions that moving obstacles
cause by themselves, the floor under which no controller's collision rate can be read as its own fault.

    PYTHONPATH=shared:training .venv/bin/python bench/static_arm.py --mode protective --episodes 512

The same protocol as ``cobotguard eval --backend batched`` (``cobotguard_train.eval_batched.run_batch``):
each episode's arm holds its start pose (zero joint residual every tick).
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import torch
from cobotguard_train.eval_batched import _rate, run_batch
from cobotguard_train.sim.config import TASKS
from cobotguard_train.sim.env import BatchedSim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mode", choices=("protective", "engage"), default="protective")
    ap.add_argument("--episodes", type=int, default=512)
    ap.add_argument("--task", default="default", choices=sorted(TASKS))
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    base = TASKS[a.task]
    task = dataclasses.replace(base, protective_prob=1.0 if a.mode == "protective" else 0.0, moving_target_prob=0.0)
    sim = BatchedSim(task, a.episodes, a.device, render=False, labels=False)
    gen = torch.Generator(device=a.device).manual_seed(a.seed)
    r = run_batch(sim, lambda s, st: torch.zeros_like(st.q), gen, 0.01)
    n = a.episodes
    print(json.dumps({"controller": "static arm", "task": a.task, "mode": a.mode, "episodes": n, "seed": a.seed,
                      "collision_rate": _rate(int(r["collision"].sum()), n),
                      "tool_collision_rate": _rate(int(r["tool_collision"].sum()), n)}))


if __name__ == "__main__":
    main()
