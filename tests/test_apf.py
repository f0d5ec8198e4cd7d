"""The APF baseline (cobotguard.control.apf): FIRAS terms, analytic distances, point Jacobians, the registry
entry through the pipeline (bad inputs hold), and headless eval against nominal."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cobotguard import eval as ev
from cobotguard.bus import query_json
from cobotguard.control import registry
from cobotguard.control.apf import Apf, ApfConfig, firas, point_jacobians
from cobotguard.control.distance import box_distance, cylinder_distance, scene_distances
from cobotguard.control.kinematics import ArmKinematics
from cobotguard.control.observation import CommandState, ObservationBuilder, Stamped
from cobotguard.control.pipeline import make_pipeline
from cobotguard.interface.commands import CommandError, Goal, parse_goal
from cobotguard.robot.kinematics import link_transforms
from cobotguard.robot.table import INDY7
from cobotguard.scenario import Obstacle, load_scenario
from cobotguard.sim.esdf import box_sdf, cylinder_sdf

HOME = np.asarray(INDY7.q_home_rad)
HOME_GOAL = Goal((0.35, -0.1865, 0.5215), (math.pi, 0.0, math.pi))


@pytest.fixture(scope="module")
def kin():
    return ArmKinematics()


def test_firas_is_zero_beyond_rho0_and_grows_toward_contact():
    cfg = ApfConfig()
    rho = np.linspace(0.0, 2 * cfg.rho0_m, 400)
    f = firas(rho, cfg.eta, cfg.rho0_m, cfg.rho_min_m)
    assert np.all(f[rho >= cfg.rho0_m] == 0.0) and np.all(f[rho < cfg.rho0_m] > 0.0)
    inside = f[(rho >= cfg.rho_min_m) & (rho < cfg.rho0_m)]
    assert np.all(np.diff(inside) < 0)  # strictly larger the closer
    # by hand at rho = rho0 / 2: eta (2/rho0 - 1/rho0) / (rho0/2)^2 = 4 eta / rho0^3
    assert firas(np.array([cfg.rho0_m / 2]), cfg.eta, cfg.rho0_m, cfg.rho_min_m)[0] == pytest.approx(
        4 * cfg.eta / cfg.rho0_m**3)
    assert np.isfinite(firas(np.array([-0.1, 0.0]), cfg.eta, cfg.rho0_m, cfg.rho_min_m)).all()  # in contact


def test_distances_match_the_sim_esdf_and_normals_its_gradient():
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.4, 0.4, (3000, 3))
    h = 1e-6
    for dist, sdf in (
        (lambda X: box_distance(X, (0.05, -0.02, 0.01), (0.1, 0.15, 0.2), 0.4),
         lambda X: box_sdf(X, (0.05, -0.02, 0.01), (0.1, 0.15, 0.2), 0.4)),
        (lambda X: cylinder_distance(X, (0.05, -0.02, 0.01), 0.12, 0.3),
         lambda X: cylinder_sdf(X, (0.05, -0.02, 0.01), 0.12, 0.3)),
    ):
        d, n = dist(P)
        np.testing.assert_allclose(d, sdf(P), atol=1e-12)
        grad = np.stack([(sdf(P + h * e) - sdf(P - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
        np.testing.assert_allclose(n, grad, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    d, n = scene_distances(P[:5], (), table=None)
    assert d.shape == (0, 5) and n.shape == (0, 5, 3)


def test_point_jacobians_match_finite_differences(kin):
    q = np.array([0.3, -0.4, -1.2, 0.5, -1.0, 0.2])
    T, J, _, _ = kin.link_jacobians(q)
    local = np.array([[0.03, -0.02, 0.05], [0.0, 0.01, -0.04]])
    for k in range(6):
        p = local @ T[k, :3, :3].T + T[k, :3, 3]
        Jp = point_jacobians(J, T, np.array([k, k]), p)
        h = 1e-6
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            Tp = link_transforms(q + dq)[kin.link_names[k]]
            Tm = link_transforms(q - dq)[kin.link_names[k]]
            fd = ((local @ Tp[:3, :3].T + Tp[:3, 3]) - (local @ Tm[:3, :3].T + Tm[:3, 3])) / (2 * h)
            np.testing.assert_allclose(Jp[:, :, j], fd, atol=1e-6)


def test_the_repulsion_pushes_the_arm_away_from_an_obstacle(kin):
    """With the goal where the TCP is (no attraction), the joint velocity is all repulsion, and a small step
    along it increases the clearance; beyond rho0 there is none."""
    apf = Apf(ApfConfig(table=False), kin)
    T_links, _, T_tcp, _ = kin.link_jacobians(HOME)
    p, r, _ = apf.control_points(T_links, T_tcp, None)
    i = int(np.argmax(p[:, 0] + r))  # the arm's front-most sphere: a box 4 cm in front of it
    ob = Obstacle("box", (0.1, 0.1, 0.1), (float(p[i, 0] + r[i] + 0.04 + 0.05), float(p[i, 1]), float(p[i, 2])))
    t = apf.terms(HOME, T_tcp, (ob,))
    assert t.active_points > 0 and 0 < t.min_clearance_m < apf.cfg.rho0_m
    assert np.linalg.norm(t.qd_attractive) < 1e-9 and np.linalg.norm(t.qd_repulsive) > 0
    after = apf.terms(HOME + 0.01 * t.qd_rad_s / np.abs(t.qd_rad_s).max(), T_tcp, (ob,))
    assert after.min_clearance_m > t.min_clearance_m
    far = Obstacle("box", (0.1, 0.1, 0.1), (-0.8, 0.8, 0.5))
    t = apf.terms(HOME, T_tcp, (far,))
    assert t.active_points == 0 and np.linalg.norm(t.qd_rad_s) < 1e-9


def _tick(pipe, now, obstacles, goal=HOME_GOAL, gt_stamp=None):
    obs = ObservationBuilder(pipe.controller.needs).build(
        now, CommandState(goal, "engage"), Stamped((HOME, None), now),
        sources={"ground_truth": (lambda: None) if obstacles is None
                 else (lambda: Stamped(obstacles, now if gt_stamp is None else gt_stamp))})
    return pipe.step(obs)


def test_registry_entry_and_bad_inputs_never_move_the_arm():
    assert registry.spec("apf").needs == frozenset({"ground_truth"}) and not registry.spec("apf").requires_policy
    pipe = make_pipeline("apf")
    assert pipe.controller.active in registry.ACTIVE_LABELS
    goal = Goal((0.5, 0.0, 0.3), (math.pi, 0.0, math.pi))
    out = _tick(pipe, 0.0, (), goal)
    assert out.controller == "apf" and np.abs(out.q_cmd_rad - HOME).max() > 1e-4  # it moves on good input
    nan = Obstacle("box", (0.1, 0.1, 0.1), (0.5, 0.0, 0.2))
    object.__setattr__(nan, "position", (float("nan"), 0.0, 0.2))  # as a bad ground-truth sample would be
    cases = {"nan obstacle": dict(obstacles=(nan,)), "no ground truth": dict(obstacles=None),
             "stale ground truth": dict(obstacles=(), gt_stamp=-1.0),
             "goal outside the workspace": dict(obstacles=(), goal=Goal((2.0, 0.0, 0.3), (math.pi, 0.0, math.pi))),
             "nan goal": dict(obstacles=(), goal=Goal((float("nan"), 0.0, 0.3), (math.pi, 0.0, math.pi)))}
    for what, kw in cases.items():
        pipe = make_pipeline("apf")
        for k in range(5):
            out = _tick(pipe, 0.02 * k, **kw)
            assert out.controller == "hold", what
            np.testing.assert_array_equal(out.q_cmd_rad, HOME, err_msg=what)
    with pytest.raises(CommandError):  # and the ik never accepts such a goal in the first place
        parse_goal(b'{"position": [2.0, 0.0, 0.3]}')


def test_eval_free_space_reaches_the_goal():
    r = ev.run_trial(load_scenario("free_space"), ev.EvalRunner("apf"), seed=0)
    assert r.success and not r.body_collision and r.final_error_m < 1e-3
    assert set(r.active_ticks) <= {"apf", "hold"}


def test_eval_apf_goes_round_the_static_box_nominal_hits():
    """static_center (Protective): the goal path runs through a box; nominal drives into it, APF goes round it
    (the tangential term) and reaches the goal."""
    sc = load_scenario("static_center")
    nominal = ev.run_trial(sc, ev.EvalRunner("nominal"), seed=0)
    apf = ev.run_trial(sc, ev.EvalRunner("apf"), seed=0)
    assert nominal.body_collision and nominal.tool_collision
    assert not apf.body_collision and not apf.tool_collision and apf.success


def test_eval_apf_avoids_the_crossing_obstacle_nominal_hits():
    sc = load_scenario("crossing_0.2")
    nominal = ev.run_trial(sc, ev.EvalRunner("nominal"), seed=0)
    apf = ev.run_trial(sc, ev.EvalRunner("apf"), seed=0)
    assert nominal.body_collision and not apf.body_collision
    assert apf.body_collision_steps < nominal.body_collision_steps
    assert apf.success



def test_cli_eval_runs_apf(capsys):
    import json

    assert ev.main(["--scenario", "free_space", "--controller", "apf", "--trials", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["controller"] == "apf" and report["perception"] == ["ground_truth"]
    assert report["success_rate"] == 1.0 and report["collision_rate"] == 0.0


def test_apf_on_the_bus_moves_on_the_sims_obstacles_and_holds_without_them(bus, session):
    """ik --controller apf over a real router: the test publishes the joint state and, as the sim does,
    ``sim/obstacles``. Without that stream the ik holds; with it, APF drives; stopped, or turned bad (NaN, an
    unknown shape), the ik holds again within the 0.1 s age limit, each bad message an error event."""
    import json
    import threading
    import time

    from cobotguard.interface import messages as M
    from conftest import put_json, wait_alive, wait_until

    keys = bus.keys
    sc = load_scenario("static_center")
    q0 = np.asarray(sc.q0_rad, dtype=float)
    state = {"obstacles": None}  # None: not published; bytes: this payload every tick
    cmds, events, lock, stop = [], [], threading.Lock(), threading.Event()

    def on_cmd(sample):
        m = M.decode_stream("joint_command", sample.payload.to_bytes())
        with lock:
            cmds.append((time.monotonic(), m.controller, np.asarray(m.q_rad)))

    def on_event(sample):
        with lock:
            events.append((time.monotonic(), json.loads(sample.payload.to_bytes())))

    def feed():
        seq = 0
        while not stop.is_set():
            js = M.JointState()
            js.q_rad[:] = q0.tolist()
            session.put(keys.joint_state, M.stamp(js, seq).SerializeToString())
            if state["obstacles"] is not None:
                session.put(keys.sim_obstacles, state["obstacles"])
            seq += 1
            time.sleep(0.02)

    subs = [session.declare_subscriber(keys.joint_command, on_cmd), session.declare_subscriber(keys.events, on_event)]
    bus.start("ik", "--controller", "apf")
    thread = threading.Thread(target=feed, daemon=True)
    thread.start()

    def controllers_since(t: float) -> set[str]:
        with lock:
            return {c for ts, c, _ in cmds if ts >= t}

    def settled(t: float, want: str, s: float = 0.5) -> bool:
        time.sleep(s)
        return controllers_since(t + 0.25) == {want}

    try:
        wait_alive(session, keys, ["ik"], timeout_s=30)
        put_json(session, keys.goal, {"position": [0.5, -0.3, 0.3], "rpy": [math.pi, 0.0, math.pi]})
        t = time.monotonic()
        assert settled(t, "hold"), controllers_since(t)  # no ground truth on the bus: no APF answer
        box = Obstacle("box", (0.1, 0.1, 0.3), (0.45, 0.35, 0.15))
        state["obstacles"] = M.stamp(M.obstacles_message([box]), 1).SerializeToString()
        t = time.monotonic()
        wait_until(lambda: "apf" in controllers_since(t), 5, what="APF driving on sim/obstacles")
        wait_until(lambda: len([1 for ts, c, _ in cmds if ts >= t and c == "apf"]) > 10, 5, what="APF commands")
        with lock:
            moved = [q for ts, c, q in cmds if ts >= t and c == "apf"]
        assert np.abs(moved[-1] - q0).max() > 1e-3  # toward the goal
        nan = M.Obstacles()
        nan.obstacles.add(shape="box", size_m=[0.1, 0.1, 0.3], position_m=[float("nan"), 0.0, 0.1],
                          velocity_m_s=[0.0, 0.0, 0.0])
        sphere = M.Obstacles()
        sphere.obstacles.add(shape="sphere", size_m=[0.1], position_m=[0.5, 0.0, 0.1], velocity_m_s=[0.0, 0.0, 0.0])
        for payload, what in ((None, "stopped"), (nan.SerializeToString(), "non-finite"),
                              (sphere.SerializeToString(), "unknown")):
            state["obstacles"] = payload
            t = time.monotonic()
            assert settled(t, "hold"), (what, controllers_since(t))
            with lock:
                held = [q for ts, c, q in cmds if ts >= t + 0.25]
            assert np.ptp(np.stack(held), axis=0).max() < 1e-12, what  # not one joint moved
            if payload is not None:
                with lock:
                    bad = [e for ts, e in events if ts >= t and e.get("kind") == "bad_sim_obstacles"]
                assert bad and bad[0]["level"] == "error" and what in bad[0]["message"], (what, bad[:1])
            state["obstacles"] = M.stamp(M.obstacles_message([box]), 1).SerializeToString()  # good again
            t_good = time.monotonic()
            wait_until(lambda t_good=t_good: "apf" in controllers_since(t_good), 5, what=f"APF again after {what}")
        st = query_json(session, keys.status, timeout_s=3.0)
        assert st["controller_name"] == "apf" and st["perception"] == "ground_truth"
    finally:
        stop.set()
        thread.join(timeout=2)
        for sub in subs:
            sub.undeclare()
        bus.stop("ik")
