"""SimWorld (pure core): tracking, obstacles, ground-truth contacts; the analytic ESDF by hand."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from cobotguard.interface.commands import Tool
from cobotguard.robot.kinematics import tcp_pose
from cobotguard.robot.table import INDY7
from cobotguard.scenario import Obstacle, load_scenario
from cobotguard.sim import world as world_mod
from cobotguard.sim.esdf import box_corners, box_sdf, cylinder_sdf, scene_sdf, table_sdf
from cobotguard.sim.world import SimWorld

# IK solutions (tool down, rpy [pi, 0, pi]) checked against the FK below.
Q_ABOVE_CENTRE = (0.38224, -0.287543, -1.002508, 0.0, -1.851542, 0.38224)  # TCP (0.5, 0, 0.6)
Q_AT_CENTRE = (0.38224, -0.452665, -1.820756, 0.0, -0.868171, 0.38224)  # TCP (0.5, 0, 0.25)


def test_ik_constants():
    np.testing.assert_allclose(tcp_pose(Q_ABOVE_CENTRE)[:3, 3], [0.5, 0, 0.6], atol=1e-5)
    np.testing.assert_allclose(tcp_pose(Q_AT_CENTRE)[:3, 3], [0.5, 0, 0.25], atol=1e-5)


def test_tracks_commanded_q_at_steady_state():
    w = SimWorld()
    np.testing.assert_allclose(w.q, INDY7.q_home_rad)
    target = np.array(INDY7.q_home_rad) + np.array([0.4, -0.3, 0.3, 0.5, 0.4, -0.6])
    w.apply_command(target)
    for _ in range(150):  # 3 s at 50 Hz
        w.step(0.02)
    assert np.abs(w.q - target).max() < 1e-3
    assert np.abs(w.qd).max() < 1e-2
    np.testing.assert_allclose(w.q_cmd, target)
    assert w.time_s == pytest.approx(3.0)
    np.testing.assert_allclose(w.tcp_pose(), tcp_pose(w.q), atol=1e-6)  # MJCF FK == table FK
    w.apply_command(target, gripper_m=0.03)
    for _ in range(50):
        w.step(0.02)
    assert w.gripper_m == pytest.approx(0.03, abs=1e-3)


def test_substeps_and_fractional_dt():
    w = SimWorld(physics_hz=1000)
    assert w.model.opt.timestep == pytest.approx(1e-3)
    for _ in range(10):
        w.step(0.0025)  # 2.5 substeps each: the half steps carry over
    assert w.time_s == pytest.approx(0.025)
    with pytest.raises(ValueError, match="physics_hz"):
        SimWorld(physics_hz=200)


def test_bad_commands_raise_and_keep_target():
    w = SimWorld()
    before = w.q_cmd
    for bad in ([0.0] * 5, [0.0] * 7, [[0.0] * 6], [0, 0, float("nan"), 0, 0, 0], [0, 0, 0, float("inf"), 0, 0]):
        with pytest.raises(ValueError):
            w.apply_command(bad)
    with pytest.raises(ValueError):
        w.apply_command(INDY7.q_home_rad, gripper_m=float("nan"))
    np.testing.assert_array_equal(w.q_cmd, before)
    w.apply_command([10.0, -10.0, 0, 0, 0, 10.0])  # clamped to the actuator ranges
    np.testing.assert_allclose(w.q_cmd[[0, 1, 5]], [INDY7.upper_rad[0], INDY7.lower_rad[1], INDY7.upper_rad[5]])


def test_obstacle_moves_with_its_velocity():
    w = SimWorld(load_scenario("crossing_0.4"))
    (ob,) = w.obstacles
    for _ in range(50):
        w.step(0.02)
    expected = np.asarray(ob.position) + np.asarray(ob.velocity) * 1.0
    np.testing.assert_allclose(w.obstacle_positions()[0], expected, atol=1e-9)
    np.testing.assert_allclose(w.data.geom_xpos[w.model.geom("obstacle0").id], expected, atol=1e-9)
    assert w.status()["obstacles"][0]["position"] == pytest.approx(expected.tolist())
    w.reset()
    np.testing.assert_allclose(w.obstacle_positions()[0], ob.position)


def test_set_obstacles_keeps_the_robot_and_spawns_now():
    w = SimWorld()
    w.apply_command(Q_ABOVE_CENTRE)
    for _ in range(50):
        w.step(0.02)
    q, t = w.q, w.time_s
    w.set_obstacles([Obstacle("box", (0.1, 0.1, 0.1), (0.7, 0.3, 0.05), (0.0, -0.1, 0.0))])
    assert w.time_s == t and w.model.nmocap == 1
    np.testing.assert_allclose(w.q, q)
    np.testing.assert_allclose(w.q_cmd, Q_ABOVE_CENTRE)
    w.step(0.5)
    np.testing.assert_allclose(w.obstacle_positions()[0], [0.7, 0.25, 0.05], atol=1e-9)
    assert np.abs(w.q - q).max() < 1e-4  # the recompile did not disturb the arm


def test_gripper_contact_is_the_tool_and_link_contact_is_the_body():
    """The one collision rule: the palm and fingers are the tool (a contact counts only in Protective mode);
    links 1-6 are the body (in either mode)."""
    w = SimWorld()
    w.reset(Q_ABOVE_CENTRE)
    w.set_obstacles([Obstacle("box", (0.1, 0.1, 0.3), (0.5, 0.0, 0.15))])
    w.set_tool(Tool((0.02, 0.02, 0.02), (0.0, 0.0, -0.3)))  # a tool box far behind the flange: contacts decide
    w.apply_command(Q_ABOVE_CENTRE)
    for _ in range(25):
        w.step(0.02)
    c = w.contacts()
    assert not c.body and not c.gripper and not c.tool_raw and w.counts.body_steps == 0
    for a in np.linspace(0.0, 1.0, 100):  # lower the TCP from 0.6 m to 0.25 m: the gripper onto the box top
        w.apply_command((1 - a) * np.asarray(Q_ABOVE_CENTRE) + a * np.asarray(Q_AT_CENTRE))
        w.step(0.02)
    c = w.contacts()
    assert c.gripper and not c.body and c.tool_raw and not c.tool  # engage: the tool may touch
    assert c.pairs and all(g in ("palm", "finger_left", "finger_right") and e == "obstacle0" for g, e in c.pairs)
    assert w.counts.gripper_steps > 0 and w.counts.body_steps == 0 and w.counts.tool_steps == 0
    w.set_mode("protective")
    w.step(0.02)
    assert w.contacts().tool and w.counts.tool_steps == 1 and w.counts.tool_events == 1 and not w.counts.body
    # A column sweeping into the wrist: a link contact, a body collision whatever the mode.
    w.set_mode("engage")
    w.set_obstacles([Obstacle("box", (0.08, 0.08, 0.8), (0.5, -0.35, 0.7), (0.0, 0.5, 0.0))])
    for _ in range(40):
        w.step(0.02)
    assert w.counts.body and w.counts.body_events >= 1
    assert w.status()["collisions"]["body"] >= 1

    free = SimWorld(load_scenario("free_space"))
    for i in range(200):  # a joint-space move through free space
        a = min(1.0, i / 150)
        free.apply_command((1 - a) * np.asarray(free.scenario.q0_rad) + a * np.asarray(Q_ABOVE_CENTRE))
        free.step(0.02)
    assert not free.counts.body and not free.counts.tool and free.counts.steps == 200


def test_the_table_touched_by_the_gripper_is_the_tool_by_a_link_the_body():
    q_low = (0.38224, -0.832146, -1.925218, 0.0, -0.384229, 0.38224)  # TCP 5 cm above the table, tool down
    np.testing.assert_allclose(tcp_pose(q_low)[:3, 3], [0.5, 0, 0.05], atol=1e-5)
    for mode in ("engage", "protective"):
        w = SimWorld()
        w.reset(Q_AT_CENTRE)
        w.set_mode(mode)
        w.set_tool(Tool((0.02, 0.02, 0.02), (0.0, 0.0, -0.1)))  # behind the flange, clear of the table
        w.apply_command(q_low)
        for _ in range(100):
            w.step(0.02)
        assert w.counts.gripper_steps and not w.counts.body  # the fingers (8 cm long) reach the table
        assert any(e == "table" for _, e in w.contacts().pairs)
        assert bool(w.counts.tool) == (mode == "protective")
    w = SimWorld()
    q_elbow_down = (1.43, -1.866, -0.652, -1.297, -0.118, 0.166)  # links 3-5 in the table, the gripper clear
    w.reset(q_elbow_down)
    c = w.contacts()
    assert c.body and not c.gripper and {e for _, e in c.pairs} == {"table"}


def test_tool_region_violation_at_the_corners():
    w = SimWorld()  # home pose: TCP (0.35, -0.1865, 0.5215), tool z down, tool box 0.10 m long
    tcp = w.tcp_pose()[:3, 3]
    bottom = tcp[2] - 0.10
    gap = 0.015  # < 2.5 cm below the tool's bottom corners, > 2.5 cm below the fingers (0.08 m)
    w.set_obstacles([Obstacle("box", (0.3, 0.3, 0.2), (tcp[0], tcp[1], bottom - gap - 0.1))])
    w.set_mode("engage")
    w.step(0.02)
    c = w.contacts()
    assert c.tool_raw and not c.tool and not c.body
    assert c.tool_sdf_m == pytest.approx(gap, abs=1e-4)
    assert w.counts.tool_steps == 0
    w.set_mode("protective")
    w.step(0.02)
    w.step(0.02)
    assert w.contacts().tool and w.counts.tool_steps == 2 and w.counts.tool_events == 1
    w.set_tool(Tool((0.08, 0.14, 0.06), (0.0, 0.0, 0.03)))  # a shorter tool clears the margin
    w.step(0.02)
    assert not w.contacts().tool and w.contacts().tool_sdf_m == pytest.approx(gap + 0.04, abs=1e-4)
    with pytest.raises(ValueError):
        w.set_mode("careless")
    json.dumps(w.status())  # JSON-able


def test_tool_margin_is_the_robot_tables(monkeypatch):
    """The sim has no margin of its own: it reads Table I's tool margin from the robot table."""
    assert INDY7.tool_margin_m == 0.025
    w = SimWorld()
    tcp = w.tcp_pose()[:3, 3]
    w.set_obstacles([Obstacle("box", (0.3, 0.3, 0.2), (tcp[0], tcp[1], tcp[2] - 0.10 - 0.015 - 0.1))])  # gap 1.5 cm
    w.set_mode("protective")
    assert w.contacts().tool
    monkeypatch.setattr(world_mod, "INDY7", dataclasses.replace(INDY7, tool_margin_m=0.01))
    w.step(0.02)
    assert not w.contacts().tool and not w.contacts().tool_raw and w.counts.tool_steps == 0


def test_load_sets_mode_tool_q0_and_resets_counts():
    w = SimWorld()
    s = load_scenario("static_center")
    w.load(s)
    assert w.mode == "protective" and w.tool == s.tool and w.counts.steps == 0
    np.testing.assert_allclose(w.q, s.q0_rad)
    st = w.status()
    assert st["scenario"] == "static_center" and st["goal"]["position"] == pytest.approx([0.5, 0.35, 0.25])


# ------------------------------------------------------------------------------------------- ESDF
def test_box_sdf_hand_computed():
    c, h = (0.0, 0.0, 0.0), (1.0, 2.0, 3.0)
    pts = np.array([[2, 0, 0], [0, 0, 0], [2, 3, 0], [2, 3, 5], [0.5, 0, 0], [0, -2.5, 0]], dtype=float)
    np.testing.assert_allclose(box_sdf(pts, c, h), [1.0, -1.0, math.sqrt(2), math.sqrt(6), -0.5, 0.5])
    # yaw 90 deg: the long (y) side now lies along x
    np.testing.assert_allclose(box_sdf([[3, 0, 0], [0, 2, 0]], c, h, yaw=math.pi / 2), [1.0, 1.0], atol=1e-12)
    # yaw 45 deg, unit cube: the corner direction along x is at distance sqrt(0.5) from the centre
    np.testing.assert_allclose(box_sdf([[1.0, 0, 0]], c, (0.5, 0.5, 0.5), yaw=math.pi / 4),
                               [1.0 - math.sqrt(0.5)], atol=1e-12)


def test_cylinder_and_table_sdf_hand_computed():
    c = (1.0, 1.0, 1.0)
    pts = np.array([[1, 1, 3], [2.5, 1, 1], [1, 1, 1], [2, 1, 2.5], [1, 1.2, 1.9]], dtype=float)
    np.testing.assert_allclose(cylinder_sdf(pts, c, 0.5, 2.0), [1.0, 1.0, -0.5, math.sqrt(0.5), -0.1], atol=1e-12)
    np.testing.assert_allclose(table_sdf([[0.5, 0, 0.1], [0.5, 0, -0.01], [1.3, 0, 0.0]]), [0.1, -0.01, 0.2],
                               atol=1e-12)


def test_scene_sdf_is_the_minimum():
    obs = [Obstacle("box", (0.2, 0.2, 0.2), (0.5, 0, 0.1)), Obstacle("cylinder", (0.1, 0.4), (0.5, 0.5, 0.2),
                                                                      (0.0, -0.1, 0.0))]
    pts = np.array([[0.5, 0, 0.5], [0.5, 0.5, 0.5], [0.5, 0.25, 0.3]])
    np.testing.assert_allclose(scene_sdf(pts, obs, t_s=0.0), [0.3, 0.1, 0.15])
    np.testing.assert_allclose(scene_sdf(pts, obs, t_s=1.0)[2], 0.05)  # the cylinder came 0.1 m closer
    assert scene_sdf(pts, [], table=None).tolist() == [math.inf] * 3
    assert scene_sdf(pts, [])[0] == pytest.approx(0.5)


def test_box_corners():
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tool z down
    T[:3, 3] = [0.5, 0.0, 0.5]
    corners = box_corners(T, (0.2, 0.4, 0.1), (0.0, 0.0, 0.05))
    assert corners.shape == (8, 3)
    np.testing.assert_allclose(sorted(set(np.round(corners[:, 2], 9))), [0.4, 0.5])
    np.testing.assert_allclose(sorted(set(np.round(corners[:, 0], 9))), [0.4, 0.6])


def test_episode_result_success_needs_the_final_target_and_no_collision():
    with pytest.raises(ValueError):
        SimWorld().episode_result()
    w = SimWorld(load_scenario("free_space"))
    w.step(0.1)
    r = w.episode_result()
    assert not r["success"] and r["final_error_m"] == pytest.approx(load_scenario("free_space").goal_path.length_m,
                                                                    abs=1e-3)
    q_final = (0.5995303, -0.5296423, -1.5154347, 0.0, -1.0965156, 0.5995303)  # TCP at the last waypoint
    w.apply_command(q_final)
    for _ in range(150):
        w.step(0.02)
    r = w.episode_result()
    assert r["success"] and r["final_error_m"] < 1e-4 and r["counts_steps"] == 151
    w.set_obstacles([Obstacle("box", (0.3, 0.3, 0.1), (0.55, 0.15, 0.14))])  # 1 cm under the tool region
    w.step(0.02)
    assert w.episode_result()["success"]  # engage mode: the tool region does not count
    w.set_mode("protective")
    w.step(0.02)
    assert not w.episode_result()["success"] and w.episode_result()["tool_violation"]


def test_velocity_feed_forward_tracks_a_moving_target_closely():
    """Streamed targets at half the joint speed limit: the position actuator's kv would lag them by
    kv/kp * qd (~0.1 s); the feed-forward keeps the lag small, and the arm settles on the last target."""
    from cobotguard.robot.table import INDY7

    w = SimWorld()
    q = np.array(INDY7.q_home_rad)
    v = 0.4 * INDY7.vmax_rad_s
    lags = []
    for _ in range(40):
        q = q + v * 0.02
        w.apply_command(q)
        w.step(0.02)
        lags.append(np.abs(w.q - q).max())
    assert max(lags[10:]) < 0.03, max(lags[10:])
    for _ in range(50):
        w.step(0.02)
    np.testing.assert_allclose(w.q, q, atol=1e-3)
    np.testing.assert_allclose(w.q_cmd, q)


def test_moving_obstacles_may_leave_the_scenario_bounds_without_crashing():
    """crossing_0.2's obstacle leaves the +-3 m bound a scenario file must start within after ~17 s; the world
    keeps reporting it (status, ground truth) instead of raising."""
    from cobotguard.scenario import load_scenario
    from cobotguard.sim.world import SimWorld

    w = SimWorld(load_scenario("crossing_0.2"))
    w.data.time = 30.0  # obstacles move kinematically with time since spawn
    w.step(0.02)
    far = [ob for ob in w.current_obstacles() if max(abs(v) for v in ob.position[:2]) > 3.0]
    assert far and w.status()["obstacles"]
