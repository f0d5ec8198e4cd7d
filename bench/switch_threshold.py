"""Choose the arbiter's switch threshold for a perception + policy pair on MuJoCo validation seeds.

    .venv/bin/python bench/switch_threshold.py --thresholds 0.6 0.65 0.7 0.75 0.8 --trials 20 --seed 1000 \
        [--perception-model models/perception.pt --policy-model models/policy.pt] [--out docs/bench/switch.json]

The critic's value is a discounted look-ahead (0.99 per 50 Hz tick, training/perception): the threshold sets
how early the policy takes over (V = 0.8: a violation ~0.44 s ahead, 0.65: ~0.86 s), and the right one depends
on the critic model. Each threshold runs the deployed stack headless (``cobotguard eval --controller ours
--critic-threshold T``) on Table II's scenarios, on seeds that the reported figures do not use (those use 0-49),
and the table printed at the end ranks them by success, then by fewer collisions. Pick from the best band, then
report Table II on the test seeds (docs/benchmarks.md, "Choosing the switch threshold").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cobotguard.eval import EvalArgs, evaluate

SCENARIOS = ("static_center", "crossing_0.2", "crossing_0.4")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--thresholds", type=float, nargs="+", default=[0.6, 0.65, 0.7, 0.75, 0.8])
    ap.add_argument("--scenario", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1000, help="first validation seed (Table II reports use 0-49)")
    ap.add_argument("--perception-model", type=Path, default=Path("models/perception.pt"))
    ap.add_argument("--policy-model", type=Path, default=Path("models/policy.pt"))
    ap.add_argument("--out", type=Path, default=None, help="write every report here (JSON)")
    a = ap.parse_args()
    reports = []
    for thr in a.thresholds:
        r = evaluate(EvalArgs(scenario=tuple(a.scenario), controller="ours", trials=a.trials, seed=a.seed,
                              perception_model=a.perception_model, policy_model=a.policy_model,
                              critic_threshold=thr))
        reports.append(r)
        cells = "  ".join(f"{name}: {100 * s['success_rate']:.0f} / {100 * s['collision_rate']:.0f} / "
                          f"{100 * s['tool_collision_rate']:.0f} %" for name, s in r["scenarios"].items())
        print(f"threshold {thr:g}  (success / collision / tool)  {cells}  [{r['wall_s']:.0f} s]", flush=True)
    ranked = sorted(reports, key=lambda r: (-r["success_rate"], r["collision_rate"], r["tool_collision_rate"]))
    print("best first:", ", ".join(f"{r['critic_threshold']:g} ({100 * r['success_rate']:.0f} % success, "
                                   f"{100 * r['collision_rate']:.0f} % collision)" for r in ranked))
    if a.out is not None:
        a.out.write_text(json.dumps({"seed": a.seed, "trials": a.trials, "reports": reports}, indent=1))


if __name__ == "__main__":
    main()
