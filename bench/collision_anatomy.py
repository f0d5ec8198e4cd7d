"""Where a controller's Table III collisions come from: per episode, what it hit first and when.

    PYTHONPATH=shared:training OMP_NUM_THREADS=1 .venv/bin/python bench/collision_anatomy.py \
        --controller nominal --task static --mode protective --episodes 256 [--out F.json]
    ... --controller ours --policy models/candidates/policy-tcam3-it1353.pt --critic-threshold 0   # a teacher alone

The protocol is ``cobotguard eval --backend batched`` (the same scenes for the same seed, through
``eval_batched.run_batch``'s per-tick hook). For the first body collision of each episode it records the tick,
the culprit (the table, a standing obstacle, or a moving one: on ``static`` the moving ones are the crossing
obstacles, which head for the first target), the robot link, the TCP's distance to its target and which of
the two targets it was on; for the first tool violation (Protective) the same, and whether the gripper touched
or only a tool-box corner came within the margin. The summary splits the collision rate by these, and also
by whether the episode had a moving obstacle at all, against the arm that never moves
(``bench/static_arm.py``) on the same scenes.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import torch
from cobotguard.robot.table import INDY7
from cobotguard_train.eval_batched import BatchedEvalArgs, evaluate, has_moving_obstacle, moving_slots
from cobotguard_train.sim import costs as cost_fns
from cobotguard_train.sim.scene import obstacle_sdf, park, table_sdf

SOURCES = ("table", "standing", "moving")
NEAR_TARGET_M = 0.05


def _source_sdfs(st, idx: torch.Tensor):
    """For the envs ``idx`` of state ``st``: the signed-distance functions of the table, of the standing
    obstacles and of the moving ones (velocity 0 or not, at this tick), in ``SOURCES``' order."""
    scene = type(st.scene)(*(f[idx] for f in st.scene))
    mb, mc = moving_slots(scene)
    standing, moving = park(scene, ~mb, ~mc), park(scene, mb, mc)
    return table_sdf, lambda x: obstacle_sdf(standing, x), lambda x: obstacle_sdf(moving, x)


class Anatomy:
    """``run_batch``'s observer: per-episode records of the first body collision and tool violation."""

    def __init__(self) -> None:
        self.episodes: list[dict] = []
        self.dt_s: float | None = None
        self._open: dict | None = None

    def _start(self, sim, st) -> None:
        E = sim.num_envs
        self.dt_s = sim.cfg.control_dt_s
        self._open = {"moving": has_moving_obstacle(st.scene).cpu(), "body": [None] * E, "tool": [None] * E}

    def _body(self, sim, st, idx: torch.Tensor) -> list[dict]:
        centres, radii = sim.kin.spheres(sim.kin.link_transforms(st.q[idx]))
        clr = torch.stack([f(centres) for f in _source_sdfs(st, idx)], 1) - radii  # (n, 3, S)
        src = clr.min(-1).values.argmin(1)
        sphere = clr.gather(1, src[:, None, None].expand(-1, 1, clr.shape[-1]))[:, 0].argmin(-1)
        link = sim.kin.sphere_link[sphere]
        return [{"source": SOURCES[int(s)], "link": int(k)} for s, k in zip(src, link)]

    def _tool(self, sim, st, idx: torch.Tensor) -> list[dict]:
        T_tcp = sim.kin.link_transforms(st.q[idx])[:, -1]
        corners = st.tool_corners[idx]
        grip = cost_fns.gripper_points(T_tcp, sim._grip_centre, sim._grip_half)
        per = [(f(corners).min(-1).values - INDY7.tool_margin_m, f(grip).min(-1).values)
               for f in _source_sdfs(st, idx)]
        src = torch.stack([torch.minimum(c, g) for c, g in per], 1).argmin(1)  # the source most in violation
        return [{"source": SOURCES[s], "gripper_contact": bool(per[s][1][i] < 0),
                 "corner_margin": bool(per[s][0][i] < 0)} for i, s in enumerate(src.tolist())]

    def __call__(self, sim, before, after) -> None:
        if int(before.t.max()) == 0:
            self._start(sim, before)
        rec = self._open
        hold = sim.cfg.target_hold_steps
        dist = (after.tcp_pos - after.target_pos).norm(dim=-1)
        for kind, key, fn in (("body", "collision", self._body), ("tool", "tool_violation", self._tool)):
            hit = (after.costs[key] > 0).cpu()
            new = [i for i in torch.nonzero(hit).flatten().tolist() if rec[kind][i] is None]
            if not new:
                continue
            idx = torch.tensor(new, device=after.q.device)
            for i, info in zip(new, fn(sim, after, idx)):
                t = int(after.t[i])
                rec[kind][i] = {**info, "tick": t, "target": int(t > hold), "tcp_to_target_m": round(float(dist[i]), 4)}
        if int(after.t.max()) >= sim.cfg.episode_steps:
            for i in range(sim.num_envs):
                self.episodes.append({"moving_obstacle": bool(rec["moving"][i]), "body": rec["body"][i],
                                      "tool": rec["tool"][i], "final_error_m": round(float(dist[i]), 4)})
            self._open = None


def summary(episodes: list[dict], dt_s: float) -> dict:
    n = len(episodes)
    body = [e for e in episodes if e["body"]]
    tool = [e for e in episodes if e["tool"]]
    moving = sum(e["moving_obstacle"] for e in episodes)

    def split(rows: list[dict], kind: str) -> dict:
        c = Counter(r[kind]["source"] for r in rows)
        near = sum(r[kind]["tcp_to_target_m"] < NEAR_TARGET_M for r in rows)
        ticks = sorted(r[kind]["tick"] for r in rows)
        return {"episodes": len(rows), "rate": round(len(rows) / n, 4),
                "by_source": {s: c.get(s, 0) for s in SOURCES},
                "in_episodes_with_a_moving_obstacle": sum(r["moving_obstacle"] for r in rows),
                "on_the_second_target": sum(r[kind]["target"] for r in rows),
                f"tcp_within_{int(NEAR_TARGET_M * 100)}cm_of_target": near,
                "median_s": round(ticks[len(ticks) // 2] * dt_s, 2) if ticks else None}

    out = {"episodes": n, "with_a_moving_obstacle": moving, "body": split(body, "body"), "tool": split(tool, "tool")}
    out["body"]["by_link"] = dict(sorted(Counter(r["body"]["link"] for r in body).items()))
    out["tool"]["gripper_contact"] = sum(r["tool"]["gripper_contact"] for r in tool)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controller", default="nominal", choices=("nominal", "ours"))
    ap.add_argument("--task", default="static")
    ap.add_argument("--mode", choices=("protective", "engage"), default="protective")
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--policy", default="models/policy.pt")
    ap.add_argument("--perception", default="models/perception.pt")
    ap.add_argument("--critic-threshold", type=float, default=0.0)
    ap.add_argument("--previous-action", default="auto")
    ap.add_argument("--out", type=Path, default=None, help="write the rows, the summary and every episode here")
    a = ap.parse_args()
    args = BatchedEvalArgs(controller=a.controller, task=a.task, mode=a.mode, episodes=a.episodes,
                           batch=a.episodes, seed=a.seed, device=a.device, policy=a.policy,
                           perception=a.perception, critic_threshold=a.critic_threshold,
                           previous_action=a.previous_action)
    anat = Anatomy()
    rows = evaluate(args, observer=anat)
    summ = summary(anat.episodes, anat.dt_s)
    print(json.dumps({"rows": rows, "anatomy": summ}, indent=1))
    if a.out is not None:
        a.out.write_text(json.dumps({"args": vars(a) | {"out": str(a.out)}, "rows": rows, "anatomy": summ,
                                     "episodes": anat.episodes}, indent=1))


if __name__ == "__main__":
    main()
