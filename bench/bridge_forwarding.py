"""The real robot's path, measured without hardware: Table II scenarios through the Indy7 bridge to the MuJoCo sim
behind the fake Indy7 controller, the bridge forwarding each command as it arrives (the default) against at its
next tick (``--no-forward-on-arrival``), and the sim's own bus arm beside them, in the same run.

    .venv/bin/python bench/bridge_forwarding.py --trials 5 --seed 1000 [--rounds 2] \
        [--json docs/bench/bridge-forwarding.json]

Each variant is a :class:`cobotguard.eval_live.LiveSystem` (router, sim or fake_indy7 + indy7_bridge, perception,
policy, ik --controller ours on the shipped models), played as ``cobotguard eval --realtime`` plays it. Variants
alternate per round, so other load on the machine falls on all of them. Reported per variant: success and body
collision per scenario, and for the bridge the time from a joint state's publication to the command answering it
being sent to the controller (``bridge/status`` ``state_to_send_ms``, over the last 1000 commands).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cobotguard.eval_live import FAKE_BRIDGE_ARGS, LiveSystem
from cobotguard.scenario import load_scenario

VARIANTS = {
    "sim arm (bus)": ("sim", FAKE_BRIDGE_ARGS),
    "bridge, forward on arrival": ("fake", FAKE_BRIDGE_ARGS),
    "bridge, forward at the tick": ("fake", (*FAKE_BRIDGE_ARGS, "--no-forward-on-arrival")),
}


def run_variant(arm: str, bridge_args: tuple[str, ...], scenarios: list[str], trials: int, seed: int,
                models: tuple[Path, Path]) -> dict:
    out: dict = {"scenarios": {}}
    with LiveSystem("ours", models=models, arm=arm, bridge_args=bridge_args) as live:
        for name in scenarios:
            sc = load_scenario(name)
            rs = [live.run_trial(sc.randomized(seed + i), 10.0) for i in range(trials)]
            out["scenarios"][name] = {"success": sum(r["success"] for r in rs), "body_collision":
                                      sum(r["body_collision"] for r in rs), "trials": trials}
        if arm == "fake":
            bridge = rs[-1]["bridge"]
            out["state_to_send_ms"] = bridge.get("state_to_send_ms")
            out["bridge_counts"] = {k: bridge.get(k) for k in ("sent", "refused", "faults", "teleop_starts")}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["crossing_0.2", "static_center", "crossing_0.4"])
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--seed", type=int, default=1000, help="validation seeds start here (docs/benchmarks.md)")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--perception-model", type=Path, default=Path("models/perception.pt"))
    ap.add_argument("--policy-model", type=Path, default=Path("models/policy.pt"))
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    results: dict[str, list] = {name: [] for name in VARIANTS}
    for r in range(a.rounds):
        for name, (arm, args) in VARIANTS.items():
            res = run_variant(arm, args, a.scenarios, a.trials, a.seed, (a.perception_model, a.policy_model))
            results[name].append(res)
            print(f"round {r + 1} {name}: {json.dumps(res)}", file=sys.stderr, flush=True)
    print(f"{'variant':30s} " + " ".join(f"{s:>16s}" for s in a.scenarios) + "   state->send p50 / p99 ms")
    for name, rounds in results.items():
        cells = []
        for s in a.scenarios:
            ok = sum(r["scenarios"][s]["success"] for r in rounds)
            n = sum(r["scenarios"][s]["trials"] for r in rounds)
            hit = sum(r["scenarios"][s]["body_collision"] for r in rounds)
            cells.append(f"{ok:>3d}/{n} ok {hit:>2d} hit")
        lat = [r.get("state_to_send_ms") or {} for r in rounds]
        lat_s = " ".join(f"{x.get('p50', float('nan')):.1f} / {x.get('p99', float('nan')):.1f}" for x in lat if x)
        print(f"{name:30s} " + " ".join(f"{c:>16s}" for c in cells) + f"   {lat_s or '-'}")
    if a.json:
        a.json.write_text(json.dumps({"command": " ".join(["bench/bridge_forwarding.py", *(argv or sys.argv[1:])]),
                                      "results": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
