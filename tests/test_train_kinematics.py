"""Torch FK of the training simulator against Pinocchio (generated URDF), the numpy FK and the published checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cobotguard.robot import kinematics as np_kin
from cobotguard.robot.table import INDY7, TCP_CHECKS
from cobotguard_train.sim.kinematics import TorchKinematics, orientation_error, rotation_angle, tool_corners

URDF = "shared/cobotguard/robot/assets/indy7.urdf"


@pytest.fixture(scope="module")
def kin():
    return TorchKinematics(dtype=torch.float64)


def _random_q(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(INDY7.lower_rad, INDY7.upper_rad, size=(n, INDY7.dof))


def test_tcp_checks(kin):
    q = torch.tensor([c[0] for c in TCP_CHECKS], dtype=torch.float64)
    p = kin.link_transforms(q)[:, -1, :3, 3].numpy()
    np.testing.assert_allclose(p, [c[1] for c in TCP_CHECKS], atol=1e-4)


def test_matches_numpy_fk(kin):
    qs = _random_q(64, seed=1)
    T = kin.link_transforms(torch.tensor(qs)).numpy()
    for q, Tq in zip(qs, T):
        ref = np_kin.link_transforms(q)
        for i, name in enumerate(kin.link_names + ("tcp",)):
            np.testing.assert_allclose(Tq[i], ref[name], atol=1e-9)


def test_matches_pinocchio(kin):
    pin = pytest.importorskip("pinocchio")
    model = pin.buildModelFromUrdf(URDF)
    data = model.createData()
    frames = [model.getFrameId(n, pin.FrameType.BODY) for n in kin.link_names + ("tcp",)]
    qs = _random_q(200, seed=2)
    T = kin.link_transforms(torch.tensor(qs, dtype=torch.float32).double()).numpy()
    T32 = TorchKinematics().link_transforms(torch.tensor(qs, dtype=torch.float32)).numpy()
    for q, Tq, Tq32 in zip(qs, T, T32):
        pin.framesForwardKinematics(model, data, np.concatenate([np.asarray(q, dtype=np.float32), [0.0, 0.0]]))
        for i, f in enumerate(frames):
            M = data.oMf[f]
            np.testing.assert_allclose(Tq[i, :3, 3], M.translation, atol=1e-5)
            np.testing.assert_allclose(Tq[i, :3, :3], M.rotation, atol=1e-5)
            np.testing.assert_allclose(Tq32[i, :3, 3], M.translation, atol=1e-5)  # float32, as training runs


def test_jacobian_matches_finite_differences(kin):
    q = torch.tensor(_random_q(8, seed=3))
    J = kin.jacobian(kin.link_transforms(q))
    eps = 1e-6
    T0 = kin.link_transforms(q)[:, -1]
    for i in range(kin.dof):
        dq = torch.zeros_like(q)
        dq[:, i] = eps
        T1 = kin.link_transforms(q + dq)[:, -1]
        v = (T1[:, :3, 3] - T0[:, :3, 3]) / eps
        w = orientation_error(T1[:, :3, :3], T0[:, :3, :3]) / eps
        np.testing.assert_allclose(J[:, :3, i], v, atol=1e-5)
        np.testing.assert_allclose(J[:, 3:, i], w, atol=1e-5)


def test_tool_corners_and_angles(kin):
    T = kin.link_transforms(torch.tensor([INDY7.q_home_rad], dtype=torch.float64))[:, -1]
    size = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64)
    corners = tool_corners(T, size, torch.tensor([[0.0, 0.0, 0.15]], dtype=torch.float64))[0]
    # Home pose: tool z points down, so the box spans z in [tcp_z - 0.3, tcp_z] around TCP (0.350, -0.1865, 0.5215).
    np.testing.assert_allclose(corners.min(0).values, [0.30, -0.2865, 0.2215], atol=1e-9)
    np.testing.assert_allclose(corners.max(0).values, [0.40, -0.0865, 0.5215], atol=1e-9)
    R = T[:, :3, :3]
    assert rotation_angle(R, R).item() == pytest.approx(0.0, abs=1e-6)


def test_collision_spheres_cover_links(kin):
    assert kin.sphere_radius.shape[0] == kin.sphere_centre_local.shape[0] > 10
    assert 0 not in kin.sphere_link.tolist()  # the base sits on the table and is excluded
