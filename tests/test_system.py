"""The walking skeleton end to end, over a real Zenoh router on loopback with real MuJoCo and Pinocchio:
each service is its own process, started as users start it (``cobotguard <service>``)."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest
from cobotguard.bus import query_json
from cobotguard.control.kinematics import ArmKinematics
from cobotguard.interface import messages as M
from conftest import put_json, wait_alive, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.serial]
KIN = ArmKinematics()


class Watch:
    """Latest joint state, joint commands and events seen on the bus."""

    def __init__(self, session, keys):
        self.q = None
        self.q_stamp = 0.0
        self.cmds: list[tuple[float, np.ndarray, str]] = []
        self.events: list[dict] = []
        self._lock = threading.Lock()
        self.subs = [
            session.declare_subscriber(keys.joint_state, self._on_js),
            session.declare_subscriber(keys.joint_command, self._on_cmd),
            session.declare_subscriber(keys.events, self._on_event),
        ]

    def _on_js(self, s):
        js = M.decode(M.JointState, s.payload.to_bytes())
        self.q, self.q_stamp = np.array(js.q_rad), time.monotonic()

    def _on_cmd(self, s):
        c = M.decode(M.JointCommand, s.payload.to_bytes())
        with self._lock:
            self.cmds.append((time.monotonic(), np.array(c.q_rad), c.controller))

    def _on_event(self, s):
        with self._lock:
            self.events.append(json.loads(s.payload.to_bytes()))

    def events_since(self, n: int) -> list[dict]:
        with self._lock:
            return self.events[n:]

    def errors_since(self, n: int) -> list[dict]:
        return [e for e in self.events_since(n) if e.get("level") == "error"]

    def tcp(self) -> np.ndarray:
        return KIN.tcp_position(self.q)

    def close(self):
        for s in self.subs:
            s.undeclare()


@pytest.fixture(scope="module")
def system(bus, session):
    bus.start("sim", "--no-camera")  # nothing here reads depth: spare the shared CPUs the renderer (about a core)
    bus.start("ik")
    wait_alive(session, bus.keys, ["router", "sim", "ik"])
    w = Watch(session, bus.keys)
    wait_until(lambda: w.q is not None, 20, what="joint state")
    yield w
    w.close()


def status(session, keys) -> dict:
    st = query_json(session, keys.status, timeout_s=3.0)
    assert st is not None, "no status answer"
    return st


def reach(system, session, keys, position, tol_m=1e-3, timeout_s=15.0):
    put_json(session, keys.goal, {"position": list(position)})
    return wait_until(
        lambda: np.linalg.norm(system.tcp() - np.asarray(position)) < tol_m, timeout_s, what=f"TCP at {position}"
    )


def settle(system, tol_rad=1e-5, window_s=0.25, timeout_s=10.0) -> np.ndarray:
    """Wait until the measured joints stop moving (the position-controlled arm's final convergence on its
    target takes a few hundred ms after the TCP is within tolerance); returns the settled q."""
    def still():
        q0 = system.q.copy()
        time.sleep(window_s)
        return np.abs(system.q - q0).max() < tol_rad

    wait_until(still, timeout_s, interval_s=0.0, what="arm at rest")
    return system.q.copy()


def test_goal_reached_within_1mm(system, session, bus):
    goal = (0.5, 0.2, 0.3)
    reach(system, session, bus.keys, goal)
    time.sleep(1.0)  # settle: the measured TCP stays within 1 mm
    err = np.linalg.norm(system.tcp() - np.asarray(goal))
    assert err < 1e-3, f"TCP error {err * 1000:.3f} mm"
    st = status(session, bus.keys)
    assert st["controller"] == "ik" and st["goal"]["position"] == list(goal)
    assert st["services"].get("sim") and st["services"].get("ik") and st["services"].get("router")
    assert np.linalg.norm(np.asarray(st["tcp"]["position"]) - goal) < 1e-3
    assert st["critic"] is None


def test_commands_within_safety_limits(system, session, bus):
    n0 = len(system.cmds)
    reach(system, session, bus.keys, (0.35, -0.4, 0.15), tol_m=2e-3)
    cmds = system.cmds[n0:]
    qs = np.array([c[1] for c in cmds])
    steps = np.abs(np.diff(qs, axis=0))
    from cobotguard.robot.table import INDY7

    assert np.all(steps <= 0.8 * INDY7.vmax_rad_s * 0.02 + 1e-9)
    dp = np.linalg.norm(np.diff(np.array([KIN.tcp_position(q) for q in qs]), axis=0), axis=1)
    assert dp.max() <= 0.5 * 0.02 + 1e-6


@pytest.mark.parametrize(
    "key, payload, reason",
    [
        ("goal", b"{broken", "malformed JSON"),
        ("goal", b'{"position": [0.5, NaN, 0.3]}', "non-finite"),
        ("goal", b'{"position": [0.5, 0.1]}', "list of 3"),
        ("goal", b'{"position": [1.5, 0.0, 0.3]}', "outside the workspace"),
        ("goal", b'{"position": [0.9, 0.7, 0.95]}', "unreachable"),
        ("mode", b'{"mode": "warp"}', "unknown mode"),
        ("tool", b'{"size": [0.1, -1, 0.1]}', "size"),
        ("tool", b'{"size": [0.1, 0.1, 0.1], "offset": [0, 0, "x"]}', "numbers"),
        ("stop", b"stop!", "malformed JSON"),
    ],
)
def test_bad_commands_rejected_and_robot_does_not_move(system, session, bus, key, payload, reason):
    keys = bus.keys
    reach(system, session, keys, (0.45, 0.0, 0.35), tol_m=1e-3)
    q_before = settle(system)
    before = status(session, keys)
    n = len(system.events)
    session.put(getattr(keys, key), payload)
    errs = wait_until(lambda: system.errors_since(n), 5, what="error event")
    assert reason in errs[0]["message"], errs[0]
    time.sleep(0.5)
    after = status(session, keys)
    assert reason in (after["last_error"] or "")
    assert after["goal"] == before["goal"] and after["mode"] == before["mode"] and after["tool"] == before["tool"]
    assert np.abs(system.q - q_before).max() < 1e-4


def test_bad_joint_state_rejected(system, session, bus):
    """A rogue publisher sending NaN joint state: ik reports it and never commands from it."""
    n = len(system.events)
    bad = M.JointState()
    bad.q_rad.extend([0.0, math.nan, 0.0, 0.0, 0.0, 0.0])
    session.put(bus.keys.joint_state, M.stamp(bad, 1).SerializeToString())
    session.put(bus.keys.joint_state, b"\x01\x02garbage")
    errs = wait_until(lambda: [e for e in system.errors_since(n) if e["kind"] == "bad_joint_state"], 5,
                      what="bad_joint_state")
    assert errs
    time.sleep(0.2)
    assert all(np.all(np.isfinite(c[1])) for c in system.cmds[-20:])


class PolicyStream:
    """Stands in for perception + policy on the bus: critic and policy target at 50 Hz from a thread."""

    def __init__(self, session, keys, critic, q_target):
        self.critic, self.q_target = critic, np.asarray(q_target, dtype=float)
        self._stop = threading.Event()
        self._pub_c = session.declare_publisher(keys.critic)
        self._pub_p = session.declare_publisher(keys.policy_target)
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        seq = 0
        while not self._stop.is_set():
            seq += 1
            self._pub_c.put(M.stamp(M.Critic(body=self.critic[0], tool=self.critic[1]), seq).SerializeToString())
            pt = M.PolicyTarget()
            pt.q_rad.extend(self.q_target.tolist())
            self._pub_p.put(M.stamp(pt, seq).SerializeToString())
            time.sleep(0.02)

    def close(self):
        self._stop.set()
        self._t.join()
        self._pub_c.undeclare()
        self._pub_p.undeclare()


def test_policy_target_passes_through_the_safety_filter(system, session, bus):
    """Critic >= 0.8: ik passes the policy target through; a target far away is still rate-limited by the
    safety filter; bad critic / policy samples are each reported and never used; without the streams ik
    falls back to the nominal controller."""
    from cobotguard.robot.table import INDY7

    keys = bus.keys
    reach(system, session, keys, (0.45, 0.0, 0.35))
    q0 = settle(system)
    far = q0 + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])  # 0.3 rad: 4+ ticks at 0.8 x the joint-1 speed limit
    n_cmd, n_ev = len(system.cmds), len(system.events)
    stream = PolicyStream(session, keys, (0.95, 0.1), far)
    try:
        wait_until(lambda: status(session, keys)["controller"] == "policy", 5, what="policy controller")
        wait_until(lambda: np.abs(system.q - far).max() < 1e-3, 10, what="arm at the policy target")
        st = status(session, keys)
        assert st["critic"] == {"body": 0.95, "tool": 0.1, "unknown": False}
        qs = np.array([c[1] for c in system.cmds[n_cmd:] if c[2] == "policy"])
        assert len(qs) > 5 and np.abs(qs[-1] - far).max() < 1e-9
        steps = np.abs(np.diff(np.vstack([q0, qs]), axis=0))
        assert np.all(steps <= 0.8 * INDY7.vmax_rad_s * 0.02 + 1e-9)
        # rogue samples between the good ones: each one is reported, none is used
        bad_critic = [M.Critic(body=math.nan, tool=0.1), M.Critic(body=1.5, tool=0.1)]
        for i, c in enumerate(bad_critic):
            session.put(keys.critic, M.stamp(c, 10_000 + i).SerializeToString())
        session.put(keys.policy_target, b"\x01\x02garbage")
        bad_q = M.PolicyTarget()
        bad_q.q_rad.extend([0.0, math.inf, 0.0, 0.0, 0.0, 0.0])
        session.put(keys.policy_target, M.stamp(bad_q, 10_002).SerializeToString())
        errs = wait_until(lambda: (lambda e: e if len(e) >= 4 else None)(
            [e for e in system.errors_since(n_ev) if e["kind"] in ("bad_critic", "bad_policy_target")]), 5,
            what="four bad-stream errors")
        kinds = sorted(e["kind"] for e in errs)
        assert kinds == ["bad_critic", "bad_critic", "bad_policy_target", "bad_policy_target"], kinds
        time.sleep(0.3)
        assert all(np.all(np.isfinite(c[1])) for c in system.cmds[n_cmd:])
        assert np.abs(system.q - far).max() < 1e-3
    finally:
        stream.close()
    # streams gone -> stale after a few ticks -> the nominal controller takes the arm back to the goal
    wait_until(lambda: status(session, keys)["controller"] == "ik", 5, what="nominal controller again")
    reach(system, session, keys, (0.45, 0.0, 0.35))


class ReactivePolicy:
    """Stands in for perception + policy as they run: on each joint state, after ``delay_s`` (their compute), a
    critic and a policy target computed from that state: q + delta on joint 1, delta's sign from the state's
    origin stamp, so that each command tells which joint state's target it carries."""

    def __init__(self, session, keys, delay_s=0.004, delta=1e-3):
        self.delay_s, self.delta = delay_s, delta
        self.states: dict[int, np.ndarray] = {}
        self.cmds: list[tuple[int, np.ndarray]] = []
        self._lock = threading.Lock()
        self._pub_lock, self._closed = threading.Lock(), False  # no put while close undeclares (docs/libraries.md)
        self._pub_c = session.declare_publisher(keys.critic)
        self._pub_p = session.declare_publisher(keys.policy_target)
        self._seq = 0
        self.subs = [session.declare_subscriber(keys.joint_state, self._on_js),
                     session.declare_subscriber(keys.joint_command, self._on_cmd)]

    def sign(self, origin_ns: int) -> float:
        return 1.0 if (origin_ns // 1000) % 2 else -1.0

    def _on_js(self, s):
        js = M.decode(M.JointState, s.payload.to_bytes())
        origin, q = js.header.origin_stamp_ns, np.array(js.q_rad)
        with self._lock:
            self.states[origin] = q
        time.sleep(self.delay_s)  # (Zenoh delivers the next state after this callback returns)
        self._seq += 1
        pt = M.PolicyTarget()
        pt.q_rad.extend((q + np.array([self.sign(origin) * self.delta, 0, 0, 0, 0, 0])).tolist())
        with self._pub_lock:
            if self._closed:
                return
            self._pub_c.put(M.stamp(M.Critic(body=0.95, tool=0.1), self._seq, origin).SerializeToString())
            self._pub_p.put(M.stamp(pt, self._seq, origin).SerializeToString())

    def _on_cmd(self, s):
        c = M.decode(M.JointCommand, s.payload.to_bytes())
        if c.controller == "policy":
            with self._lock:
                self.cmds.append((c.header.origin_stamp_ns, np.array(c.q_rad)))

    def carried_own_state(self) -> tuple[int, int]:
        """(commands that carry the target computed from their own joint state, commands)."""
        with self._lock:
            cmds, states = list(self.cmds), dict(self.states)
        own = sum(1 for origin, q in cmds if origin in states
                  and abs(q[0] - states[origin][0] - self.sign(origin) * self.delta) < 1e-7)
        return own, len(cmds)

    def close(self):
        for x in self.subs:
            x.undeclare()
        with self._pub_lock:
            self._closed = True
            self._pub_c.undeclare()
            self._pub_p.undeclare()


def _carried(react, n=40):
    react.cmds.clear()
    wait_until(lambda: react.carried_own_state()[1] >= n, 10, what=f"{n} policy commands")
    return react.carried_own_state()


def test_each_command_carries_the_policy_target_of_its_own_joint_state(system, session, bus):
    """``--policy-wait-s``: with perception + policy answering each joint state a few ms later, an ik that waits
    for that answer sends commands that carry the policy target computed from the same joint state; the default
    ik (no wait) carries the last tick's, one period older. Without the streams it does not wait."""
    keys = bus.keys
    reach(system, session, keys, (0.45, 0.0, 0.35))
    settle(system)
    react = ReactivePolicy(session, keys)
    try:
        own, n = _carried(react)
        assert own <= 0.2 * n, f"no wait: {own} of {n} commands carried their own joint state's target"
    finally:
        react.close()
    bus.start("ik", "--policy-wait-s", "0.01")
    try:
        wait_alive(session, keys, ["ik"])
        reach(system, session, keys, (0.45, 0.0, 0.35))
        settle(system)
        met0 = status(session, keys)["policy_waits"]["met"]
        react = ReactivePolicy(session, keys)
        try:
            own, n = _carried(react, 60)
            st = status(session, keys)
        finally:
            react.close()
        assert own >= 0.9 * n, f"{own} of {n} commands carried their own joint state's target"
        assert st["policy_waits"]["met"] - met0 >= 0.9 * n
        wait_until(lambda: status(session, keys)["controller"] == "ik", 5, what="nominal controller again")
        t0 = status(session, keys)["policy_waits"]
        time.sleep(0.5)
        assert status(session, keys)["policy_waits"] == t0  # silent streams: no waits, met or timed out
    finally:
        bus.start("ik")
        wait_alive(session, keys, ["ik"])
    reach(system, session, keys, (0.45, 0.0, 0.35))


def test_flood_of_bad_joint_state_is_reported_within_budget(system, session, bus):
    """500 garbage joint states in a burst: a bounded number of error events plus one suppression notice,
    the next one after the window says how many were held back, and control carries on."""
    keys = bus.keys
    reach(system, session, keys, (0.5, 0.1, 0.3))
    n = len(system.events)
    pub = session.declare_publisher(keys.joint_state)
    for _ in range(500):
        pub.put(b"\x01\x02garbage")
    wait_until(lambda: any(e["kind"] == "events_suppressed" for e in system.events_since(n)), 5, what="suppression")
    time.sleep(1.2)  # the window ends
    pub.put(b"\x01\x02garbage")
    later = wait_until(lambda: [e for e in system.events_since(n) if e.get("suppressed_before")], 5,
                       what="event with the suppressed count")
    pub.undeclare()
    bad = [e for e in system.events_since(n) if e["kind"] == "bad_joint_state"]
    assert 2 <= len(bad) <= 2 * 10 + 1, len(bad)  # at most one burst per window (the flood may span two)
    assert sum(e["suppressed_before"] for e in later) + len(bad) <= 501
    reach(system, session, keys, (0.45, 0.0, 0.35))  # ik kept control through it


def test_stop_holds_until_next_goal(system, session, bus):
    keys = bus.keys
    reach(system, session, keys, (0.5, 0.2, 0.3))
    put_json(session, keys.goal, {"position": [0.5, -0.3, 0.3]})
    time.sleep(0.4)
    put_json(session, keys.stop, {})
    wait_until(lambda: status(session, keys)["controller"] == "hold", 3, what="hold")
    time.sleep(0.3)
    q_hold = system.q.copy()
    time.sleep(1.0)
    assert np.abs(system.q - q_hold).max() < 2e-3  # stopped (position-controlled arm settles on its target)
    assert status(session, keys)["stopped"] is True
    reach(system, session, keys, (0.5, -0.3, 0.3))


def test_stale_joint_state_hold_and_restart_in_any_order(system, session, bus):
    keys = bus.keys
    reach(system, session, keys, (0.5, 0.2, 0.3))
    # sim gone -> ik holds on stale joint state; health shows the sim as gone
    bus.kill("sim")
    wait_until(lambda: status(session, keys)["controller"] == "hold", 5, what="hold on stale joint state")
    wait_until(lambda: status(session, keys)["services"].get("sim") is False, 10, what="sim gone")
    # both down, then back in the other order: ik first, then sim
    bus.kill("ik")
    bus.start("ik")
    wait_alive(session, keys, ["ik"])
    bus.start("sim", "--no-camera")
    wait_alive(session, keys, ["sim"])
    wait_until(lambda: system.q_stamp > time.monotonic() - 0.5, 20, what="joint state again")
    reach(system, session, keys, (0.45, -0.2, 0.35), timeout_s=20)
    # sim restarted alone while ik runs: commands resume without a jump
    bus.kill("sim")
    bus.start("sim", "--no-camera")
    wait_alive(session, keys, ["sim"])
    reach(system, session, keys, (0.5, 0.2, 0.3), timeout_s=20)


def test_router_restart_everything_reconnects(system, session, bus):
    keys = bus.keys
    bus.kill("router")
    time.sleep(1.0)
    bus.start("router")
    wait_alive(session, keys, ["router", "sim", "ik"], timeout_s=40)
    wait_until(lambda: system.q_stamp > time.monotonic() - 0.5, 30, what="joint state after router restart")
    reach(system, session, keys, (0.45, 0.1, 0.4), timeout_s=20)


def test_play_scenario_over_the_bus(system, session, bus):
    """``cobotguard play`` drives a scenario through the running system like a task script."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "play", "free_space"], env=bus.env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["final_error_m"] < 1e-3 and out["collisions"]["body_events"] == 0


def test_scenario_reset_resyncs_without_errors(system, session, bus):
    """Loading a scenario resets (teleports) the sim's robot: ik re-seeds from the new joint state, the sim
    refuses the stale targets quietly, and control continues to the next goal."""
    keys = bus.keys
    reach(system, session, keys, (0.5, 0.2, 0.3))
    n = len(system.events)
    from cobotguard.scenario import load_scenario

    put_json(session, keys.scenario, load_scenario("free_space").to_dict())
    wait_until(lambda: any(e.get("kind") == "resync" for e in system.events_since(n)), 10, what="ik resync")
    reach(system, session, keys, (0.45, -0.2, 0.35), timeout_s=20)
    kinds = {e.get("kind") for e in system.errors_since(n)}
    assert "joint_command_jump" not in kinds, kinds
    put_json(session, keys.scenario, {"obstacles": []})
