"""The MPPI baseline's per-tick cost: ``MppiController.act`` (sampling, rollout, FK, costs, update: what one 50 Hz
tick costs) in a closed kinematic loop (the arm at each command) on a scenario's scene toward its last waypoint, per
sample count:

    .venv/bin/python bench/mppi_timing.py --samples 4000 500 --ticks 40 [--device cuda]

Prints one JSON line per sample count and scenario: median / p99 / mean / max in ms, and each median as a ratio to
the first count's, measured in the same run. Needs torch, numpy, PyYAML and tyro only (no MuJoCo or Pinocchio), so
it runs on a GPU machine with ``PYTHONPATH=shared``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass

import numpy as np
import torch
from cobotguard.bench.commands import scenario_command
from cobotguard.control.mppi import MppiConfig, MppiController
from cobotguard.control.observation import ObservationBuilder, Stamped
from cobotguard.robot.table import INDY7
from cobotguard.scenario import load_scenario

DT_S = 0.02


@dataclass(frozen=True)
class _Period:
    """What MppiController reads of the nominal IK (its period and robot): timing needs no Pinocchio."""

    dt_s: float = DT_S
    robot: object = INDY7


@dataclass(frozen=True)
class Timing:
    """Per-tick cost of MppiController.act, per sample count (the first is the ratios' baseline)."""

    samples: tuple[int, ...] = (4000, 500)
    scenario: tuple[str, ...] = ("clutter", "crossing_0.2")
    ticks: int = 40
    warmup: int = 3
    device: str = "cpu"
    threads: int = 0
    """torch threads (0: torch's default, all cores)"""


def time_ticks(cfg: MppiConfig, scenario: str, ticks: int, warmup: int) -> np.ndarray:
    """Seconds (ticks,) of ``act`` in a kinematic loop on ``scenario``'s obstacles (as at t = 0, moving on their
    velocity each tick) toward its last waypoint, in its mode and tool."""
    sc = load_scenario(scenario)
    ctl = MppiController(_Period(), cfg)  # type: ignore[arg-type]
    command = scenario_command(sc)
    build = ObservationBuilder(ctl.needs)
    q = np.asarray(sc.q0_rad, dtype=float)
    out = []
    for k in range(warmup + ticks):
        t = k * DT_S
        now = tuple(dataclasses.replace(ob, position=tuple(ob.position_at(t))) for ob in sc.obstacles)
        obs = build.build(t, command, Stamped((q, None), t), sources={"ground_truth": lambda now=now, t=t: Stamped(
            now, t)})
        t0 = time.perf_counter()
        q_next = ctl.act(obs, q)
        if cfg.device.startswith("cuda"):
            torch.cuda.synchronize()
        if k >= warmup:
            out.append(time.perf_counter() - t0)
        q = q if q_next is None else q_next
    return np.asarray(out)


def timing(args: Timing) -> None:
    base_median: dict[str, float] = {}
    for n in args.samples:
        cfg = MppiConfig(samples=n, device=args.device, threads=args.threads)
        for name in args.scenario:
            s = 1000 * time_ticks(cfg, name, args.ticks, args.warmup)
            med = float(np.median(s))
            base_median.setdefault(name, med)
            print(json.dumps({"samples": n, "horizon_steps": cfg.steps, "scenario": name, "device": args.device,
                              "threads": torch.get_num_threads(), "ticks": len(s), "median_ms": round(med, 2),
                              "p99_ms": round(float(np.percentile(s, 99)), 2), "mean_ms": round(float(s.mean()), 2),
                              "max_ms": round(float(s.max()), 2),
                              "median_ratio_to_first": round(med / base_median[name], 3)}), flush=True)


if __name__ == "__main__":
    import tyro  # here, so that a GPU machine without it can still call timing(Timing(...))

    timing(tyro.cli(Timing))
