"""Train-deploy parity of the joint dynamics: the training sim's arm physics equals the MuJoCo sim's
(the joint-space inertia exactly, and the tracking-error trajectories of steps, ramps and an all-joint motion)."""

import mujoco
import numpy as np
import pytest
import torch
from cobotguard.robot.table import INDY7
from cobotguard.sim.world import SimWorld
from cobotguard_train.sim.dynamics import ArmDynamics, JointDynamicsConfig
from cobotguard_train.sim.dynamics_check import all_joint_profile, compare, single_joint_profiles
from cobotguard_train.sim.kinematics import TorchKinematics

HOME = np.asarray(INDY7.q_home_rad, dtype=float)
OTHER = np.clip(HOME + np.array([0.6, -0.4, 0.5, -0.7, 0.4, 0.9]), INDY7.lower_rad, INDY7.upper_rad)


@pytest.fixture(scope="module")
def dyn():
    return ArmDynamics(TorchKinematics(dtype=torch.float64))


def test_inertia_equals_mujocos(dyn):
    world = SimWorld()
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = np.clip(HOME + rng.uniform(-1.5, 1.5, 6), INDY7.lower_rad, INDY7.upper_rad)
        world.reset(q)
        M = np.zeros((world.model.nv, world.model.nv))
        mujoco.mj_fullM(world.model, world.data, M)
        M_t = dyn.mass_matrix(dyn.kin.link_transforms(torch.tensor(q)[None]))[0].numpy()
        assert np.abs(M[:6, :6] - M_t).max() < 1e-8 * np.abs(M[:6, :6]).max()


@pytest.mark.parametrize("q0", [HOME, OTHER], ids=["home", "other"])
@pytest.mark.parametrize("joint", range(6))
def test_step_and_ramp_tracking_errors_match_mujoco(dyn, q0, joint):
    for cmd in single_joint_profiles(INDY7, joint, q0).values():
        e_mj, e_model = compare(q0, cmd, dyn)
        peak = np.abs(e_mj[:, joint]).max()
        assert peak > 5e-3  # the profile really excites the joint
        assert np.abs(e_model - e_mj).max() <= 0.05 * peak


def test_all_joints_moving_together_match_mujoco(dyn):
    """Coupled through the inertia; what is left is Coriolis, which the model omits (~1.4 mrad measured)."""
    cmd = all_joint_profile(INDY7, OTHER)
    e_mj, e_model = compare(OTHER, cmd, dyn)
    peak = np.abs(e_mj).max(0)
    assert peak.min() > 5e-3
    diff = np.abs(e_model - e_mj).max(0)
    assert np.all(diff <= 0.15 * peak) and diff.max() <= 3e-3, (diff, peak)


def test_randomized_parameters_stay_in_their_ranges(dyn):
    cfg = JointDynamicsConfig()
    g = torch.Generator().manual_seed(0)
    p = dyn.sample_params(512, g)
    assert p.mass_scale.min() >= cfg.mass_scale[0] and p.mass_scale.max() <= cfg.mass_scale[1]
    ratio = p.kp / dyn.kp
    assert ratio.min() >= cfg.gain_scale[0] and ratio.max() <= cfg.gain_scale[1] and ratio.std() > 0.05
    assert set(p.delay.tolist()) == set(range(cfg.max_delay_ticks + 1))
    q = torch.tensor(HOME).expand(512, -1)
    q2, qd2 = dyn.step(q, torch.zeros_like(q), q + 0.02, q, p, 0.02)
    assert torch.isfinite(q2).all() and (q2 - q).abs().max() > 1e-3
