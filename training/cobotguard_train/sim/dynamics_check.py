"""Compare the training simulator's joint dynamics (``dynamics.py``) with the MuJoCo sim's, as trajectories.

    python -m cobotguard_train.sim.dynamics_check [--configs 4] [--seed 0]

Drives both at 50 Hz with the same commands from the same configuration (home plus random ones):
- per joint, a step of one tick's worth at the joint-speed limit (what the safety filter lets through), held
  0.5 s, and a ramp at half the joint-speed limit for 0.6 s, then held 0.4 s (the feed-forward active);
- all joints together: 0.5 Hz sines at half the speed limit, faded in over 0.5 s (inertial coupling).
Prints JSON: per profile, the peak tracking error of MuJoCo and the largest difference between the two
sims' tracking errors [mrad]. Needs MuJoCo (CPU only).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from .dynamics import ArmDynamics
from .kinematics import TorchKinematics

DT = 0.02


def single_joint_profiles(robot, joint: int, q0: np.ndarray) -> dict[str, np.ndarray]:
    """Command sequences (T, dof) at 50 Hz moving one joint from q0: a step, then a ramp."""
    vmax = robot.joint_speed_fraction * robot.vmax_rad_s[joint]
    step = np.repeat(q0[None], 25, 0)
    step[:, joint] += vmax * DT
    ramp = np.repeat(q0[None], 50, 0)
    ramp[:, joint] += 0.5 * vmax * np.minimum(np.arange(1, 51) * DT, 0.6)
    return {f"step{joint}": step, f"ramp{joint}": ramp}


def all_joint_profile(robot, q0: np.ndarray) -> np.ndarray:
    t = np.arange(1, 101) * DT
    vmax = robot.joint_speed_fraction * robot.vmax_rad_s
    amp = 0.5 * vmax / (2 * np.pi * 0.5)
    fade = np.minimum(t / 0.5, 1.0)
    return q0 + amp[None] * (fade * np.sin(2 * np.pi * 0.5 * t))[:, None] * np.array([1, -1, 1, -1, 1, -1])


def mujoco_response(q0: np.ndarray, commands: np.ndarray) -> np.ndarray:
    """Joint positions (T, dof) of the MuJoCo sim after each 50 Hz command of ``commands`` (T, dof)."""
    from cobotguard.sim.world import SimWorld

    world = SimWorld()
    world.reset(q0)
    out = []
    for q_cmd in commands:
        world.apply_command(q_cmd)
        world.step(DT)
        out.append(world.q.copy())
    return np.array(out)


def model_response(q0: np.ndarray, commands: np.ndarray, dyn: ArmDynamics | None = None) -> np.ndarray:
    """The training model's joint positions (T, dof) for the same commands (one env, nominal parameters)."""
    dyn = dyn or ArmDynamics(TorchKinematics(dtype=torch.float64))
    kw = dict(dtype=dyn.kin.dtype, device=dyn.kin.device)
    q = torch.tensor(q0, **kw)[None]
    qd = torch.zeros_like(q)
    prev = torch.tensor(commands[0], **kw)[None]  # the sim's first command after a reset has no feed-forward
    params = dyn.nominal_params(1)
    out = []
    for q_cmd in commands:
        c = torch.tensor(q_cmd, **kw)[None]
        q, qd = dyn.step(q, qd, c, prev, params, DT)
        prev = c
        out.append(q[0].cpu().numpy().copy())
    return np.array(out)


def compare(q0: np.ndarray, commands: np.ndarray, dyn: ArmDynamics | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Tracking errors (T, dof) of MuJoCo and of the model for the same commands."""
    return commands - mujoco_response(q0, commands), commands - model_response(q0, commands, dyn)


def report(n_configs: int = 4, seed: int = 0) -> dict:
    from cobotguard.robot.table import INDY7

    rng = np.random.default_rng(seed)
    home = np.asarray(INDY7.q_home_rad, dtype=float)
    configs = [home] + [np.clip(home + rng.uniform(-1.0, 1.0, 6), INDY7.lower_rad * 0.6, INDY7.upper_rad * 0.6)
                        for _ in range(n_configs - 1)]
    dyn = ArmDynamics(TorchKinematics(dtype=torch.float64))
    rows = []
    for k, q0 in enumerate(configs):
        profiles = {"all_joints": all_joint_profile(INDY7, q0)}
        for j in range(INDY7.dof):
            profiles.update(single_joint_profiles(INDY7, j, q0))
        for name, cmd in profiles.items():
            e_mj, e_model = compare(q0, cmd, dyn)
            rows.append({"config": k, "profile": name,
                         "peak_error_mrad": np.round(1e3 * np.abs(e_mj).max(0), 2).tolist(),
                         "max_diff_mrad": np.round(1e3 * np.abs(e_model - e_mj).max(0), 2).tolist()})
    worst = max(max(r["max_diff_mrad"]) for r in rows)
    return {"configs": n_configs, "seed": seed, "worst_diff_mrad": worst, "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cobotguard_train.sim.dynamics_check",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--configs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    print(json.dumps(report(a.configs, a.seed), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
