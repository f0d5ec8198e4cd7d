"""A privileged teacher on MuJoCo's Table II scenarios, beside the nominal controller on the same seeds: its
avoidance on the deployed sim, apart from what distillation loses (a diagnostic; the teacher reads ground truth).

    PYTHONPATH=shared:training OMP_NUM_THREADS=1 .venv/bin/python bench/teacher_mujoco.py \\
        --policy models/candidates/policy-tpfd-it117.pt --trials 20 --json out.json

Each trial is ``cobotguard.eval.run_trial``: the ik's pipeline (the safety filter last) with the teacher as its
controller (``cobotguard_train.policy.teacher_mujoco``): RL only (no switch, no IK refinement), or with
``--oracle-switch-m M`` the deployed switch with a perfect critic (the teacher within M of the world, the IK
refining its target elsewhere). ``--feature-period-ticks 3.33 [--feature-delay-ticks K]`` feeds it its exact
features at a 15 Hz camera's rate [and K ticks late]: what the camera's rate alone costs a student.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cobotguard.control.observation import ObservationBuilder
from cobotguard.eval import EvalRunner, run_trial, summarize
from cobotguard.scenario import load_scenario
from cobotguard_train.eval_batched import wilson
from cobotguard_train.policy.teacher_mujoco import TeacherController

SCENARIOS = ("static_center", "crossing_0.2", "crossing_0.4")


def runner_for(controller: str, policy: Path | None, oracle_switch_m: float = 0.0, period: float | None = None,
               delay: int | None = None) -> EvalRunner:
    runner = EvalRunner("nominal")
    if controller == "teacher":
        teacher = TeacherController(policy, runner.pipeline.nominal, oracle_switch_m, period, delay)
        runner.pipeline.controller = teacher
        runner.observe = ObservationBuilder(teacher.needs)
    return runner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", type=Path, default=Path("models/candidates/policy-tpfd-it117.pt"))
    ap.add_argument("--scenario", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--controllers", nargs="+", default=["teacher", "nominal"])
    ap.add_argument("--oracle-switch-m", type=float, default=0.0,
                    help="the teacher passes through only within this of the world, else the IK refines it")
    ap.add_argument("--feature-period-ticks", type=float, default=None,
                    help="refresh the teacher's features only every this many ticks (3.33: a 15 Hz camera; "
                         "default: as the file was trained, else every tick)")
    ap.add_argument("--feature-delay-ticks", type=int, default=None,
                    help="feed the features this many ticks late (default: as the file was trained, else 0)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rows = []
    for controller in args.controllers:
        runner = runner_for(controller, args.policy, args.oracle_switch_m, args.feature_period_ticks,
                            args.feature_delay_ticks)
        teacher = runner.pipeline.controller if controller == "teacher" else None
        for name in args.scenario:
            sc = load_scenario(name)
            rs = [run_trial(sc, runner, args.seed + i) for i in range(args.trials)]
            s = summarize(rs)
            n = s["trials"]
            row = {"controller": controller, "scenario": name, "mode": sc.mode, **s,
                   "success_ci": wilson(round(s["success_rate"] * n), n),
                   "collision_ci": wilson(round(s["collision_rate"] * n), n),
                   "policy": str(args.policy) if controller == "teacher" else None, "seed": args.seed,
                   "oracle_switch_m": args.oracle_switch_m if controller == "teacher" else None,
                   "feature_period_ticks": teacher.feature_period_ticks if teacher else None,
                   "feature_delay_ticks": teacher.feature_delay_ticks if teacher else None,
                   "wall_s": round(sum(r.wall_s for r in rs), 1)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.json:
        args.json.write_text("".join(json.dumps(r) + "\n" for r in rows))


if __name__ == "__main__":
    main()
