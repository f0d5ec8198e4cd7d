"""Gain sweep of the APF baseline on the MuJoCo scenarios (headless eval, the same pipeline as
``cobotguard eval --controller apf``), one gain changed at a time from the defaults (``ApfConfig``):

    .venv/bin/python bench/tune_apf.py --trials 3 --seed 100
    .venv/bin/python bench/tune_apf.py --trials 3 --seed 100 --grid eta=1e-4,2e-4,4e-4 rho0_m=0.08,0.1,0.15

Prints one line per setting: success and collision rates over all scenarios, per scenario (success, collision, tool
violation, mean end error in mm), and the wall time.
Tune on seeds other than the reported ones (docs/baselines.md reports seed 0).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field

import tyro
from cobotguard import eval as ev
from cobotguard.control.apf import ApfConfig, ApfController
from cobotguard.scenario import load_scenario

SCENARIOS = ("free_space", "static_center", "crossing_0.2", "crossing_0.4", "clutter")


@dataclass(frozen=True)
class TuneArgs:
    trials: int = 3
    seed: int = 100
    scenario: tuple[str, ...] = SCENARIOS
    grid: tuple[str, ...] = ()
    """``name=v1,v2,...`` per config field (``a.b``: field b of the nested a); each value is run with the other
    fields at their defaults."""
    base: tuple[str, ...] = field(default_factory=tuple)
    """``name=v`` overrides applied to every setting (the defaults otherwise)."""
    perception: str = "ground_truth"
    """the controller's perception variant: ground_truth or hull (``cobotguard eval --perception``)"""


def _value(text: str):
    return int(text) if text.lstrip("-").isdigit() else float(text)


def parse_grid(items: tuple[str, ...]) -> dict[str, list]:
    """``name=v1,v2`` items -> {name: [values]} (whole numbers as int, the rest as float)."""
    out = {}
    for it in items:
        name, _, vals = it.partition("=")
        out[name] = [_value(v) for v in vals.split(",")]
    return out


def replace_field(cfg, name: str, value):
    """``cfg`` with field ``name`` set; ``a.b`` sets field ``b`` of the nested config ``a``."""
    head, _, rest = name.partition(".")
    return dataclasses.replace(cfg, **{head: replace_field(getattr(cfg, head), rest, value) if rest else value})


def settings(base, args: TuneArgs) -> list[tuple[str, object]]:
    """The base config (``--base`` applied to ``base``), then one setting per value of each ``--grid`` field."""
    for name, values in parse_grid(args.base).items():
        base = replace_field(base, name, values[0])
    out = [("base", base)]
    for name, values in parse_grid(args.grid).items():
        out += [(f"{name}={v:g}", replace_field(base, name, v)) for v in values]
    return out


def run(controller: str, make, args: TuneArgs) -> dict:
    """Trials of registry entry ``controller`` (its perception variant ``args.perception``) built by
    ``make(nominal)`` (a config of it), same pipeline."""
    per, t0 = {}, time.perf_counter()
    for name in args.scenario:
        sc = load_scenario(name)
        runner = ev.EvalRunner(controller, perception=args.perception)
        runner.use(make(runner.pipeline.nominal))
        per[name] = ev.summarize([ev.run_trial(sc, runner, args.seed + i) for i in range(args.trials)])
    n = sum(s["trials"] for s in per.values())
    return {"success_rate": round(sum(s["success_rate"] * s["trials"] for s in per.values()) / n, 3),
            "collision_rate": round(sum(max(s["collision_rate"], s["tool_collision_rate"]) * s["trials"]
                                        for s in per.values()) / n, 3),
            "scenarios": {k: (v["success_rate"], v["collision_rate"], v["tool_collision_rate"],
                              v["mean_final_error_mm"]) for k, v in per.items()},
            "wall_s": round(time.perf_counter() - t0, 1)}


def sweep(controller: str, make, base, args: TuneArgs) -> None:
    """One line per setting of ``base`` (:func:`settings`) for registry entry ``controller``, built by
    ``make(nominal, cfg, perception)``."""
    for label, cfg in settings(base, args):
        result = run(controller, lambda nominal, cfg=cfg: make(nominal, cfg, args.perception), args)
        print(json.dumps({"setting": label, **result}), flush=True)


def main(args: TuneArgs) -> None:
    sweep("apf", ApfController, ApfConfig(), args)


if __name__ == "__main__":
    main(tyro.cli(TuneArgs))
