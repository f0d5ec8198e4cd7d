"""Gain sweep of the APF baseline on the MuJoCo scenarios (headless eval, the same pipeline as
``cobotguard eval --controller apf``), one gain changed at a time from the defaults (``ApfConfig``):

    .venv/bin/python bench/tune_apf.py --trials 3 --seed 100
    .venv/bin/python bench/tune_apf.py --trials 3 --seed 100 --grid eta=1e-4,2e-4,4e-4 rho0_m=0.08,0.1,0.15

Prints one line per setting: success and collision rates over all scenarios, per scenario, and the wall time.
Tune on seeds other than the reported ones (docs/baselines.md reports seed 0).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field

import tyro
from cobotguard import eval as ev
from cobotguard.control.apf import ApfConfig
from cobotguard.scenario import load_scenario

SCENARIOS = ("free_space", "static_center", "crossing_0.2", "crossing_0.4", "clutter")


@dataclass(frozen=True)
class TuneArgs:
    trials: int = 3
    seed: int = 100
    scenario: tuple[str, ...] = SCENARIOS
    grid: tuple[str, ...] = ()
    """``name=v1,v2,...`` per ApfConfig field; each value is run with the other gains at their defaults."""
    base: tuple[str, ...] = field(default_factory=tuple)
    """``name=v`` overrides applied to every setting (the defaults otherwise)."""


def _parse(items: tuple[str, ...]) -> dict[str, list[float]]:
    out = {}
    for it in items:
        name, _, vals = it.partition("=")
        out[name] = [float(v) for v in vals.split(",")]
    return out


def run(cfg: ApfConfig, args: TuneArgs) -> dict:
    per, t0 = {}, time.perf_counter()
    for name in args.scenario:
        sc = load_scenario(name)
        runner = ev.EvalRunner("apf")
        runner.pipeline.controller.__init__(runner.pipeline.nominal, cfg)  # these gains, same pipeline
        per[name] = ev.summarize([ev.run_trial(sc, runner, args.seed + i) for i in range(args.trials)])
    n = sum(s["trials"] for s in per.values())
    return {"success_rate": round(sum(s["success_rate"] * s["trials"] for s in per.values()) / n, 3),
            "collision_rate": round(sum(max(s["collision_rate"], s["tool_collision_rate"]) * s["trials"]
                                        for s in per.values()) / n, 3),
            "scenarios": {k: (v["success_rate"], v["collision_rate"], v["tool_collision_rate"])
                          for k, v in per.items()},
            "wall_s": round(time.perf_counter() - t0, 1)}


def main(args: TuneArgs) -> None:
    base = ApfConfig(**{k: v[0] for k, v in _parse(args.base).items()})
    settings = [("base", base)]
    for name, values in _parse(args.grid).items():
        settings += [(f"{name}={v:g}", dataclasses.replace(base, **{name: v})) for v in values]
    for label, cfg in settings:
        print(json.dumps({"setting": label, **run(cfg, args)}), flush=True)


if __name__ == "__main__":
    main(tyro.cli(TuneArgs))
