"""What an occupancy policy's features cost a tick, by the two ways to the same grid SDF.

    .venv/bin/python bench/occupancy_features.py --json docs/bench/occupancy-features.json

An occupancy policy (``PolicyConfig.occupancy_input``) reads the clearance features of the decoded grid
(``cobotguard.learn.clearance.OccupancyFeatures``): per collision link and tool-box corner, the grid's signed
distance and its central-difference gradient, seven probes a point. ``OccupancySDF`` computes that distance
either against every occupied cell (``dense``) or only against the cells a k-d tree of the occupied centres says
can hold the minimum (``nearest``); the two agree to the last bit (tests/test_occupancy_policy.py). This times the
whole features call, both methods in the same run on the same grids and joints, at ``--cells`` occupied cells
above the table (boxes of 2-4 cells a side placed at random in the workspace until the count is reached, as
obstacles fill a grid), for ``--envs`` robots at once: 1 is the policy service, 128 the CPU's batched evaluator.
Prints a table (median ms a call, ratio dense / nearest) and checks that the features are equal; ``--json``
writes the figures with the machine's CPU count and torch's threads.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
from pathlib import Path

import torch


def grid(cells: int, envs: int, seed: int) -> torch.Tensor:
    """(envs, X, Y, Z) bool: random boxes of 2-4 cells a side, above the bottom layer, until ``cells`` occupied."""
    from cobotguard.robot.table import INDY7

    dims = INDY7.workspace.dims
    g = torch.Generator().manual_seed(seed)
    occ = torch.zeros(envs, *dims, dtype=torch.bool)
    for e in range(envs):
        while int(occ[e, :, :, 1:].sum()) < cells:
            size = torch.randint(2, 5, (3,), generator=g)
            at = [int(torch.randint(0, max(d - int(s), 1), (1,), generator=g)) for d, s in zip(dims, size)]
            at[2] = max(at[2], 1)
            occ[e, at[0]:at[0] + size[0], at[1]:at[1] + size[1], at[2]:at[2] + size[2]] = True
    return occ


def time_call(fn, repeats: int) -> float:
    fn()  # warm
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return 1e3 * ts[len(ts) // 2]


def run(args) -> dict:
    from cobotguard.learn.clearance import OccupancyFeatures
    from cobotguard.robot.table import INDY7

    torch.manual_seed(args.seed)
    rows = []
    for envs in args.envs:
        q = torch.tensor(INDY7.q_home_rad, dtype=torch.float32)[None].repeat(envs, 1)
        q = q + (torch.rand(envs, 6) - 0.5)
        size = torch.tensor([[0.10, 0.10, 0.15]]).repeat(envs, 1)
        offset = torch.tensor([[0.0, 0.0, 0.08]]).repeat(envs, 1)
        for cells in args.cells:
            occ = grid(cells, envs, args.seed + cells)
            row = {"envs": envs, "cells": cells, "ms": {}}
            out = {}
            for method in ("dense", "nearest"):
                f = OccupancyFeatures(method=method, change_ticks=3)
                out[method] = f(occ, q, size, offset)
                reps = args.repeats if envs == 1 else max(args.repeats // 10, 3)
                row["ms"][method] = round(time_call(functools.partial(f, occ, q, size, offset), reps), 3)
            row["equal"] = bool(torch.equal(out["dense"], out["nearest"]))
            row["ratio"] = round(row["ms"]["dense"] / row["ms"]["nearest"], 2)
            rows.append(row)
            print(f"envs {envs:4d}  cells {cells:5d}  dense {row['ms']['dense']:9.2f} ms  nearest "
                  f"{row['ms']['nearest']:8.2f} ms  ratio {row['ratio']:6.2f}  equal {row['equal']}", flush=True)
    return {"cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(), "rows": rows,
            "command": "bench/occupancy_features.py " + " ".join(
                [f"--envs {' '.join(map(str, args.envs))}", f"--cells {' '.join(map(str, args.cells))}",
                 f"--repeats {args.repeats}", f"--seed {args.seed}"])}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 128])
    ap.add_argument("--cells", type=int, nargs="+", default=[100, 400, 1000])
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch's threads (1: one core, as the service gets)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = run(args)
    if not all(r["equal"] for r in out["rows"]):
        raise SystemExit("the two methods disagree: see the table above")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
