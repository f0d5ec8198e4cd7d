"""``cobotguard train <what> [args]``: the training pipelines under the one CLI (each with ``--help``).

    cobotguard train perception --out-dir runs/perception --num-envs 2048 --device cuda --budget-min 9
    cobotguard train policy --out-dir runs/policy --perception models/perception.pt --device cuda --budget-min 9
    cobotguard train policy --privileged --out-dir runs/teacher --device cuda --budget-min 9
    cobotguard train distill --teacher runs/teacher/policy.pt --perception models/perception.pt --out-dir runs/distill
    cobotguard train sdf --out-dir runs/sdf
    cobotguard train sdf-eval --model models/sdf.pt
"""

from __future__ import annotations

import sys

PIPELINES = {
    "perception": ("cobotguard_train.perception.train", "encoder-decoder + safety critic (Section III-D-3)"),
    "policy": ("cobotguard_train.policy.train", "P3O collision-avoidance policy, perception frozen (Section III-D-3)"),
    "distill": ("cobotguard_train.policy.distill", "the deployable policy from a privileged P3O teacher (DAgger)"),
    "sdf": ("cobotguard_train.sdf.train", "learned per-obstacle SDF (ReDSDF) on hull clusters of sim frames (CPU)"),
    "sdf-eval": ("cobotguard_train.sdf.evaluate", "re-score an SDF model file on the held-out scenes (no training)"),
}


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        rows = "\n".join(f"  {k.ljust(12)}{v[1]}" for k, v in PIPELINES.items())
        print(f"usage: cobotguard train <pipeline> [args]\n\npipelines:\n{rows}")
        return 0
    if args[0] not in PIPELINES:
        print(f"cobotguard train: unknown pipeline {args[0]!r}; known: {sorted(PIPELINES)}", file=sys.stderr)
        return 2
    import importlib

    return int(importlib.import_module(PIPELINES[args[0]][0]).main(args[1:]) or 0)
