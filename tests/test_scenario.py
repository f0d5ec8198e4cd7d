"""Scenario files: the packaged ones load and are reachable; bad files are rejected with the field."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from cobotguard.geometry import rotation_error, rpy_to_matrix
from cobotguard.interface.commands import Tool
from cobotguard.robot.kinematics import tcp_pose
from cobotguard.robot.table import INDY7
from cobotguard.scenario import (
    GoalPath,
    Obstacle,
    Scenario,
    ScenarioError,
    list_scenarios,
    load_scenario,
    parse_scenario,
)

REQUIRED = {"free_space", "static_center", "crossing_0.2", "crossing_0.4", "clutter"}

GOOD = {
    "name": "t",
    "duration": 5.0,
    "mode": "protective",
    "tool": {"size": [0.1, 0.14, 0.1], "offset": [0, 0, 0.05]},
    "robot": {"q0": list(INDY7.q_home_rad)},
    "goal_path": {"waypoints": [[0.5, -0.3, 0.3], [0.5, 0.3, 0.3]], "speed": 0.2},
    "obstacles": [
        {"shape": "box", "size": [0.1, 0.2, 0.3], "position": [0.5, 0, 0.15], "velocity": [0, 0.1, 0], "yaw": 0.3},
        {"shape": "cylinder", "size": [0.05, 0.4], "position": [0.6, 0.2, 0.2]},
    ],
    "success": {"position_tol": 0.01},
    "randomize": {"obstacle_position": 0.02, "goal_position": 0.01, "obstacle_speed": 0.1},
}


def _ik(p, rpy, q, iters: int = 200) -> tuple[np.ndarray, float]:
    """Damped least squares with a finite-difference Jacobian (test-only reference IK)."""
    q = np.array(q, dtype=float)
    Rd = rpy_to_matrix(rpy)
    for _ in range(iters):
        T = tcp_pose(q)
        e = np.concatenate([np.asarray(p) - T[:3, 3], rotation_error(Rd, T[:3, :3])])
        if np.linalg.norm(e) < 1e-10:
            break
        J = np.zeros((6, 6))
        for k in range(6):
            dq = np.zeros(6)
            dq[k] = 1e-6
            T2 = tcp_pose(q + dq)
            J[:3, k] = (T2[:3, 3] - T[:3, 3]) / 1e-6
            J[3:, k] = rotation_error(T2[:3, :3], T[:3, :3]) / 1e-6
        q = q + J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), e)
    return q, float(np.linalg.norm(np.asarray(p) - tcp_pose(q)[:3, 3]))


def test_packaged_scenarios_load():
    assert REQUIRED <= set(list_scenarios())
    for name in list_scenarios():
        s = load_scenario(name)
        assert s.name == name
        assert parse_scenario(json.loads(json.dumps(s.to_dict()))) == s


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_packaged_goal_paths_are_reachable_tool_down(name):
    """q0 puts the TCP on the first waypoint, and the whole path is reachable (continuation IK from q0)
    within the joint limits with the tool pointing down."""
    s = load_scenario(name)
    p0, rpy = s.goal_path.target_at(0.0)
    T0 = tcp_pose(s.q0_rad)
    assert np.linalg.norm(T0[:3, 3] - p0) < 1e-4
    assert T0[2, 2] < -0.999  # tool z points down
    q = np.asarray(s.q0_rad)
    lo, hi = INDY7.workspace.lower_m, INDY7.workspace.upper_m
    for t in np.arange(0.0, s.goal_path.travel_time_s + 0.2, 0.1):
        p, rpy = s.goal_path.target_at(t)
        assert all(lo[i] <= p[i] <= hi[i] for i in range(3)), (t, p)
        q, err = _ik(p, rpy, q)
        assert err < 1e-6, (t, p)
        assert np.all(q > INDY7.lower_rad + 0.1) and np.all(q < INDY7.upper_rad - 0.1), (t, q)


def test_crossing_setup_matches_table_ii():
    for v in (0.2, 0.4):
        s = load_scenario(f"crossing_{v}")
        (ob,) = s.obstacles
        start, end = s.goal_path.waypoints[0], s.goal_path.waypoints[-1]
        assert start[1] < end[1]  # EE right (-y) -> left (+y)
        assert s.goal_path.speed_m_s == 0.25
        assert ob.position[1] > 0.3 and ob.velocity[1] == pytest.approx(-v)  # from the left toward the path
    s = load_scenario("static_center")
    assert s.goal_path.waypoints[0][1] > s.goal_path.waypoints[-1][1]  # left -> right
    assert not s.obstacles[0].moving and s.obstacles[0].position[:2] == (0.5, 0.0)
    assert len(load_scenario("clutter").obstacles) >= 4
    assert not load_scenario("free_space").obstacles


def test_goal_path_target_at():
    g = GoalPath(((0.0, 0.0, 0.2), (0.3, 0.0, 0.2), (0.3, 0.4, 0.2)), speed_m_s=0.1)
    assert g.length_m == pytest.approx(0.7)
    np.testing.assert_allclose(g.target_at(0.0)[0], [0, 0, 0.2])
    np.testing.assert_allclose(g.target_at(1.5)[0], [0.15, 0, 0.2])
    np.testing.assert_allclose(g.target_at(5.0)[0], [0.3, 0.2, 0.2])
    np.testing.assert_allclose(g.target_at(100.0)[0], [0.3, 0.4, 0.2])
    np.testing.assert_allclose(g.target_at(-1.0)[0], [0, 0, 0.2])
    np.testing.assert_allclose(g.target_at(3.0)[1], [math.pi, 0, math.pi])
    np.testing.assert_allclose(g.final_target()[0], [0.3, 0.4, 0.2])
    single = GoalPath(((0.5, 0.0, 0.3),))
    np.testing.assert_allclose(single.target_at(2.0)[0], [0.5, 0, 0.3])



def test_scenario_command_holds_the_final_goal_or_the_goal_at_t():
    """The benches' command (cobotguard.bench.commands): the goal path's final target or its target at t, plain
    floats, in the scenario's mode and tool."""
    from cobotguard.bench.commands import scenario_command
    from cobotguard.control.observation import CommandState
    from cobotguard.interface.commands import Goal

    sc = Scenario("c", 10.0, GoalPath(((0.4, -0.2, 0.3), (0.4, 0.2, 0.3)), speed_m_s=0.1), mode="protective",
                  tool=Tool((0.1, 0.1, 0.1), (0.0, 0.0, 0.06)))
    final = scenario_command(sc)
    assert final == CommandState(Goal((0.4, 0.2, 0.3), (math.pi, 0.0, math.pi)), "protective", sc.tool)
    assert all(type(v) is float for v in (*final.goal.position, *final.goal.rpy))
    np.testing.assert_allclose(scenario_command(sc, 2.0).goal.position, [0.4, 0.0, 0.3])
    assert scenario_command(sc, 100.0) == final and not final.stopped

def test_obstacle_position_at():
    ob = Obstacle("box", (0.1, 0.1, 0.1), (0.5, 0.4, 0.05), (0.0, -0.2, 0.0))
    np.testing.assert_allclose(ob.position_at(2.5), [0.5, -0.1, 0.05])


def test_parse_full_and_defaults():
    s = parse_scenario(GOOD)
    assert s.mode == "protective" and s.tool == Tool((0.1, 0.14, 0.1), (0.0, 0.0, 0.05))
    assert s.obstacles[0].yaw == 0.3 and s.obstacles[1].velocity == (0.0, 0.0, 0.0)
    minimal = parse_scenario({"name": "m", "duration": 1, "goal_path": {"waypoints": [[0.5, 0, 0.3]]}})
    assert minimal.mode == "engage" and minimal.tool == Tool() and minimal.obstacles == ()
    assert minimal.q0_rad == INDY7.q_home_rad


def test_randomized_is_deterministic_and_bounded():
    s = parse_scenario(GOOD)
    a, b, c = s.randomized(1), s.randomized(1), s.randomized(2)
    assert a == b and a != c
    for ob0, ob in zip(s.obstacles, a.obstacles):
        assert abs(ob.position[0] - ob0.position[0]) <= 0.02 and ob.position[2] == ob0.position[2]
    d = np.asarray(a.goal_path.waypoints) - np.asarray(s.goal_path.waypoints)
    assert np.all(np.abs(d) <= 0.01 + 1e-12) and np.allclose(d, d[0])  # one offset for the whole path
    assert a.randomized(5).obstacles == a.obstacles  # no jitter left to apply


def _bad(path: list, value, *, delete: bool = False) -> dict:
    obj = copy.deepcopy(GOOD)
    node = obj
    for k in path[:-1]:
        node = node[k]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return obj


@pytest.mark.parametrize(
    "obj, reason",
    [
        (_bad(["name"], None, delete=True), "missing field(s) ['name']"),
        (_bad(["goal_path"], None, delete=True), "missing field(s) ['goal_path']"),
        (_bad(["duration"], -1.0), "duration"),
        (_bad(["duration"], float("nan")), "duration: non-finite"),
        (_bad(["mode"], "careful"), "mode"),
        (_bad(["colour"], "red"), "unknown field(s) ['colour']"),
        (_bad(["goal_path", "waypoints"], [[0.5, 0.0]]), "goal_path.waypoints[0]"),
        (_bad(["goal_path", "waypoints"], []), "goal_path.waypoints"),
        (_bad(["goal_path", "waypoints"], [[0.5, 0.0, float("nan")]]), "goal_path.waypoints[0][2]: non-finite"),
        (_bad(["goal_path", "waypoints"], [[3.0, 0.0, 0.3]]), "outside the goal box"),
        (_bad(["goal_path", "speed"], 0), "goal_path.speed"),
        (_bad(["robot", "q0"], [0.0] * 5), "robot.q0"),
        (_bad(["robot", "q0"], [9.0] * 6), "joint limits"),
        (_bad(["tool", "size"], [0.1, 0.1]), "tool.size"),
        (_bad(["tool", "size"], [0.1, 0.1, -0.1]), "tool.size"),
        (_bad(["obstacles", 0, "shape"], "sphere"), "obstacles[0].shape: unknown shape 'sphere'"),
        (_bad(["obstacles", 1, "size"], [0.05, 0.4, 0.1]), "obstacles[1].size"),
        (_bad(["obstacles", 0, "size"], [0.1, 0.0, 0.3]), "obstacles[0]"),
        (_bad(["obstacles", 0, "position"], None, delete=True), "obstacles[0]: missing field(s) ['position']"),
        (_bad(["obstacles", 0, "velocity"], [0, "fast", 0]), "obstacles[0].velocity[1]"),
        (_bad(["obstacles", 0, "yaw"], float("inf")), "obstacles[0].yaw: non-finite"),
        (_bad(["obstacles"], {"shape": "box"}), "obstacles: expected a list"),
        (_bad(["success", "position_tol"], 0.0), "success.position_tol"),
        (_bad(["randomize", "goal_position"], 5.0), "randomize.goal_position"),
        ([1, 2, 3], "expected a mapping"),
    ],
)
def test_bad_scenarios_are_rejected_with_reason(obj, reason):
    with pytest.raises(ScenarioError) as err:
        parse_scenario(obj)
    assert reason in str(err.value)


def test_bad_files_name_the_file(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("name: broken\nduration: 2\ngoal_path: {waypoints: [[0.5, 0, .nan]]}\n")
    with pytest.raises(ScenarioError, match=r"broken\.yaml: goal_path\.waypoints\[0\]\[2\]: non-finite"):
        load_scenario(p)
    p2 = tmp_path / "bad.json"
    p2.write_text("{not json")
    with pytest.raises(ScenarioError, match=r"bad\.json: unreadable"):
        load_scenario(p2)
    with pytest.raises(ScenarioError, match="no such scenario"):
        load_scenario("no_such_scenario")
    p3 = tmp_path / "ok.json"
    p3.write_text(json.dumps(GOOD))
    assert isinstance(load_scenario(p3), Scenario)
