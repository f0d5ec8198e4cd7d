"""The robot table, the generated URDF/MJCF and every FK implementation agree with each other and with
the published checks (docs/robot.md), to 0.1 mm."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest
import yourdfpy
from cobotguard.control.kinematics import ArmKinematics
from cobotguard.robot import gen
from cobotguard.robot.kinematics import tcp_pose
from cobotguard.robot.table import INDY7, TCP_CHECKS

TOL = 1e-4


def test_generated_files_are_fresh():
    assert gen.URDF_PATH.read_text() == gen.build_urdf(), "indy7.urdf is stale: run `cobotguard gen-robot`"
    assert gen.MJCF_PATH.read_text() == gen.build_mjcf(), "indy7.xml is stale: run `cobotguard gen-robot`"
    assert gen.main(["--check"]) == 0


def test_urdf_has_no_capsules_and_loads_in_viser_parser():
    text = gen.URDF_PATH.read_text()
    assert "<capsule" not in text  # yourdfpy rejects capsules (docs/libraries.md)
    urdf = yourdfpy.URDF.load(str(gen.URDF_PATH))
    assert "tcp" in urdf.link_map and len(urdf.actuated_joint_names) == 8


@pytest.mark.parametrize("q, p_expected", TCP_CHECKS)
def test_published_tcp_checks_all_models(q, p_expected):
    # numpy FK from the table
    assert np.allclose(tcp_pose(q)[:3, 3], p_expected, atol=TOL)
    # Pinocchio on the URDF
    kin = ArmKinematics()
    assert np.allclose(kin.fk(np.array(q))[:3, 3], p_expected, atol=TOL)
    # MuJoCo on the MJCF
    m = mujoco.MjModel.from_xml_path(str(gen.MJCF_PATH))
    d = mujoco.MjData(m)
    d.qpos[:6] = q
    mujoco.mj_kinematics(m, d)
    assert np.allclose(d.site("tcp").xpos, p_expected, atol=TOL)


def test_tool_axis_direction_at_checks():
    assert np.allclose(tcp_pose(TCP_CHECKS[0][0])[:3, 2], [0, 0, 1], atol=1e-9)  # up at q = 0
    assert np.allclose(tcp_pose(TCP_CHECKS[1][0])[:3, 2], [0, 0, -1], atol=1e-9)  # down at home


def test_fk_three_ways_random_configurations():
    rng = np.random.default_rng(1)
    kin = ArmKinematics()
    m = mujoco.MjModel.from_xml_path(str(gen.MJCF_PATH))
    d = mujoco.MjData(m)
    for _ in range(50):
        q = rng.uniform(INDY7.lower_rad, INDY7.upper_rad)
        T_np, T_pin = tcp_pose(q), kin.fk(q)
        d.qpos[:6] = q
        mujoco.mj_kinematics(m, d)
        assert np.allclose(T_np, T_pin, atol=1e-9)
        assert np.allclose(d.site("tcp").xpos, T_np[:3, 3], atol=1e-9)
        assert np.allclose(d.site("tcp").xmat.reshape(3, 3), T_np[:3, :3], atol=1e-9)


def test_limits_and_masses_match_table():
    model = pin.buildModelFromUrdf(str(gen.URDF_PATH))
    for j in INDY7.joints:
        jid = model.getJointId(j.name)
        idx = model.joints[jid].idx_q
        assert model.lowerPositionLimit[idx] == pytest.approx(j.lower_rad, abs=1e-8)
        assert model.upperPositionLimit[idx] == pytest.approx(j.upper_rad, abs=1e-8)
        assert model.velocityLimit[model.joints[jid].idx_v] == pytest.approx(j.vmax_rad_s, abs=1e-8)
    m = mujoco.MjModel.from_xml_path(str(gen.MJCF_PATH))
    for link in INDY7.links:
        assert m.body(link.name).mass[0] == pytest.approx(link.mass_kg)
    assert sum(lk.mass_kg for lk in INDY7.links) == pytest.approx(26.381, abs=1e-3)


def test_mjcf_structure():
    m = mujoco.MjModel.from_xml_path(str(gen.MJCF_PATH))
    assert m.opt.timestep <= 0.002  # physics >= 500 Hz
    assert [m.actuator(i).name for i in range(m.nu)][:6] == list(INDY7.joint_names)
    assert m.camera("depth").id >= 0 and m.geom("table").id >= 0
