"""Where a distilled student's action error lies: its squared error against the teacher's action (actor units,
summed over the joints, both clipped: the distillation's loss), binned by the ground-truth clearance of the
state, on DAgger's own rollouts (the student drives, with the training's exploration noise).

    PYTHONPATH=shared:training OMP_NUM_THREADS=1 .venv/bin/python bench/student_error.py \\
        --student models/policy.pt --envs 64 --steps 150

Body clearance: the collision links' smallest sphere clearance to an obstacle (the table left out: the first
link sits on it); tool clearance: the tool box's corners to anything collidable, Protective episodes only. The
near rule of ``train distill --near-weight`` is either under ``near_m`` (docs/policy.md).

For a teacher with the nominal prior (``train policy --nominal-prior``) it also gives the size of the teacher's
own part, its residual on the nominal law (``teacher_residual_sq_near`` / ``_far``, the same units): what the
student's error has to be small beside for the teacher's avoidance to survive the distillation.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from cobotguard.learn.policy import load_policy
from cobotguard_train.policy.distill import DistillConfig, Distiller, near_clearances, near_obstacles

BINS_M = (-1.0, 0.02, 0.05, 0.1, 0.2, 10.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--student", type=Path, default=Path("models/policy.pt"))
    ap.add_argument("--teacher", type=Path, default=Path("models/candidates/policy-teacher-it616.pt"))
    ap.add_argument("--perception", type=Path, default=Path("models/perception.pt"))
    ap.add_argument("--previous-action", default="commanded", help="the student's input (training: commanded)")
    ap.add_argument("--task", default="default")
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--near-m", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    cfg = DistillConfig(teacher=a.teacher, perception=a.perception, task=a.task, num_envs=a.envs, seed=a.seed,
                        previous_action=a.previous_action, device=a.device, out_dir=Path("unused"))
    d = Distiller(cfg)
    student, sinfo = load_policy(a.student, d.device, allow_privileged=True)
    on_nominal = bool(sinfo.get("nominal_prior"))  # a ``distill --on-nominal`` student: compose as it acts
    env, clip = d.env, d.policy_cfg.action_clip
    errs, body, tool, near, resid = [], [], [], [], []
    with torch.no_grad():
        for _ in range(a.steps):
            st = env.state
            u_nom = env.nominal_u() if d.teacher_prior or on_nominal else None  # one solve for both
            u_t = env.teacher_action(d.teacher, d.teacher_prior, u_nom)
            if d.teacher_prior:
                resid.append((d.teacher(env.teacher_obs) ** 2).sum(-1))
            u_s = (u_nom + student(env.obs) if on_nominal else student(env.obs)).clamp(-clip, clip)
            errs.append(((u_s - u_t) ** 2).sum(-1))
            c = near_clearances(env.sim, st)
            body.append(c[0])
            tool.append(torch.where(st.protective, c[1], torch.full_like(c[1], float("nan"))))
            near.append(near_obstacles(env.sim, st, a.near_m, c))
            env.step(u_s + cfg.action_noise * torch.randn(u_s.shape, device=d.device, generator=d.gen))
    e, n = torch.cat(errs), torch.cat(near)
    out = {"student": str(a.student), "task": a.task, "envs": a.envs, "steps": a.steps, "samples": e.numel(),
           "previous_action": a.previous_action, "action_mse": e.mean().item(),
           "near_m": a.near_m, "near_fraction": n.float().mean().item(), "action_mse_near": e[n].mean().item(),
           "action_mse_far": e[~n].mean().item()}
    if resid:
        r = torch.cat(resid)
        out.update(teacher_residual_sq_near=r[n].mean().item(), teacher_residual_sq_far=r[~n].mean().item())
    for name, c in (("body", torch.cat(body)), ("tool", torch.cat(tool))):
        valid = ~c.isnan()
        rows = []
        for lo, hi in zip(BINS_M[:-1], BINS_M[1:]):
            m = valid & (c >= lo) & (c < hi)
            rows.append({"clearance_m": [lo, hi], "share": m.float().sum().item() / max(int(valid.sum()), 1),
                         "action_mse": e[m].mean().item() if m.any() else None})
        out[name] = rows
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
