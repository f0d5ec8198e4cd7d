"""The Indy7 bridge: its core with a scripted link; IndyDCP3 against a fake controller (a real gRPC server of the
package's own servicers); the service over a real router with ik driving the fake arm, and its faults."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from cobotguard.hardware.indy7 import (
    DEG_PER_RAD,
    BridgeConfig,
    Command,
    Indy7Bridge,
    LinkError,
    RobotReading,
    TickOutput,
)
from cobotguard.interface import messages
from cobotguard.robot.table import INDY7
from conftest import put_json, wait_alive, wait_until

HOME = np.asarray(INDY7.q_home_rad)


# ------------------------------------------------------------------ the core, scripted link
class ScriptedLink:
    def __init__(self, q_rad=HOME):
        self.q_deg = list(np.asarray(q_rad) * DEG_PER_RAD)
        self.op_state, self.fail = "OP_IDLE", None
        self.calls: list[tuple] = []

    def read(self):
        if self.fail:
            raise LinkError(self.fail)
        return RobotReading(tuple(self.q_deg), (1.0,) * 6, self.op_state)

    def start_teleop(self):
        self.calls.append(("start",))
        return ""

    def move(self, q_deg, vel_ratio, acc_ratio):
        if self.fail:
            raise LinkError(self.fail)
        self.calls.append(("move", list(q_deg), vel_ratio, acc_ratio))
        self.q_deg = list(q_deg)

    def stop_teleop(self):
        if self.fail:
            raise LinkError(self.fail)
        self.calls.append(("stop",))

    def close(self):
        pass


def _kinds(out, level="error"):
    return [k for lv, k, _ in out.events if lv == level]


def _streaming(q=HOME, **cfg):
    link = ScriptedLink(q)
    core = Indy7Bridge(BridgeConfig(**cfg), link, now_s=0.0)
    out = core.tick(0.0, Command(np.asarray(q) + 0.01, 1), goal=True)
    assert core.state == "streaming" and _kinds(out, "info") == ["teleop"]
    return core, link


def test_state_in_degrees_becomes_radians_and_nothing_moves_without_a_goal():
    link = ScriptedLink()
    core = Indy7Bridge(BridgeConfig(), link, now_s=0.0)
    out = core.tick(0.0, Command(HOME + 0.01, 1))  # ik streams, but no goal since the bridge started
    np.testing.assert_allclose(out.q_rad, HOME, atol=1e-12)
    np.testing.assert_allclose(out.qd_rad_s, np.full(6, np.pi / 180))  # 1 deg/s
    np.testing.assert_allclose(out.q_cmd_rad, HOME, atol=1e-12)  # tracking its own position
    assert link.calls == [] and core.state == "idle" and not out.events


def test_a_goal_arms_it_and_commands_stream_in_degrees_with_the_configured_ratios():
    core, link = _streaming(vel_ratio=0.5, acc_ratio=3.0)
    assert link.calls[0] == ("start",)
    _, q_deg, vel, acc = link.calls[1]
    np.testing.assert_allclose(q_deg, (HOME + 0.01) * DEG_PER_RAD)
    assert (vel, acc) == (0.5, 3.0)
    for k in range(2, 6):
        out = core.tick(0.02 * k, Command(HOME + 0.01 * k, k))
        assert not out.events
        np.testing.assert_allclose(out.q_cmd_rad, HOME + 0.01 * k)  # the target it tracks
    assert [c[0] for c in link.calls] == ["start"] + ["move"] * 5 and core.counts["sent"] == 5


def test_a_gap_of_more_than_two_ticks_stops_teleop_until_a_new_goal():
    core, link = _streaming()
    for k in range(2):  # two ticks without a command: tolerated
        assert not core.tick(0.02 * (k + 1), None).events
    out = core.tick(0.06, None)
    assert _kinds(out) == ["command_gap"] and "3 ticks" in out.events[0][2] and link.calls[-1] == ("stop",)
    assert out.q_rad is not None  # joint state goes on
    n = len(link.calls)
    for k in range(5):  # ik streams again: refused to resume
        out = core.tick(0.1 + 0.02 * k, Command(HOME + 0.01, 10 + k))
        assert not out.events and core.state == "faulted"
    assert len(link.calls) == n
    out = core.tick(0.3, Command(HOME + 0.01, 20), goal=True)
    assert _kinds(out, "info") == ["resume", "teleop"] and link.calls[-2:][0] == ("start",)
    assert core.state == "streaming"


def test_missing_sequence_numbers_are_a_gap_too():
    core, link = _streaming()
    assert not core.tick(0.02, Command(HOME + 0.01, 4)).events  # 2 missing (2, 3): tolerated
    out = core.tick(0.04, Command(HOME + 0.01, 8))  # 3 missing
    assert _kinds(out) == ["command_gap"] and "skipped 3" in out.events[0][2] and link.calls[-1] == ("stop",)


def test_a_command_outside_the_joint_limits_is_never_forwarded():
    near = INDY7.upper_rad - 0.01
    core, link = _streaming(q=near - 0.01)
    beyond = near.copy()
    beyond[0] = INDY7.upper_rad[0] + 0.002  # a 0.012 rad step: inside the jump guard, past +175 deg
    out = core.tick(0.02, Command(beyond, 2))
    assert _kinds(out) == ["joint_limit"] and "joint0" in out.events[0][2]
    moves = np.array([c[1] for c in link.calls if c[0] == "move"]) / DEG_PER_RAD
    assert np.all(moves <= INDY7.upper_rad) and np.all(moves >= INDY7.lower_rad)
    core.tick(0.04, Command(beyond, 3))
    out = core.tick(0.06, Command(beyond, 4))  # refused three times: the stream has a gap
    assert "command_gap" in _kinds(out) and core.state == "faulted"
    jump = core.tick(0.1, Command(HOME + 0.5, 5), goal=True)  # armed again, but a jump from the measured pose
    assert _kinds(jump) == ["joint_command_jump"] and core.state == "idle"


def test_a_robot_not_ready_stops_teleop_and_forwards_nothing():
    core, link = _streaming()
    link.op_state = "OP_COLLISION"
    out = core.tick(0.02, Command(HOME + 0.02, 2))
    assert _kinds(out) == ["robot_not_ready"] and "OP_COLLISION" in out.events[0][2]
    assert link.calls[-1] == ("stop",) and core.state == "faulted"
    link.op_state = "OP_IDLE"
    assert not core.tick(0.04, Command(HOME + 0.02, 3)).events and link.calls[-1] == ("stop",)


def test_a_command_between_ticks_is_sent_at_once_by_the_ticks_rules():
    """forward(): the ik's answer to this tick's joint state goes out now, not a period later; the gap rule still
    counts ticks, the guards still judge it, and nothing is forwarded disarmed, faulted or not ready."""
    link = ScriptedLink()
    core = Indy7Bridge(BridgeConfig(), link, now_s=0.0)
    core.tick(0.0, None)
    assert core.forward(0.005, Command(HOME + 0.01, 1)) == () and link.calls == []  # disarmed: dropped
    core.tick(0.02, None, goal=True)
    assert _kinds(TickOutput(events=core.forward(0.025, Command(HOME + 0.01, 2))), "info") == ["teleop"]
    assert [c[0] for c in link.calls] == ["start", "move"] and core.state == "streaming"
    for k in range(3, 9):  # every answer between ticks, none at the ticks: never a gap
        assert not core.tick(0.02 * k, None).events
        assert core.forward(0.02 * k + 0.005, Command(HOME + 0.01, k)) == ()
    assert core.counts["sent"] == 7 and core.state == "streaming"
    events = core.forward(0.2, Command(HOME + 0.5, 9))  # a jump: refused, never sent, no gap counted yet
    assert _kinds(TickOutput(events=events)) == ["joint_command_jump"] and core.counts["sent"] == 7
    for k in range(2):
        assert not core.tick(0.22 + 0.02 * k, None).events
    assert _kinds(core.tick(0.26, None)) == ["command_gap"] and core.state == "faulted"
    n = len(link.calls)
    assert core.forward(0.27, Command(HOME + 0.01, 10)) == () and len(link.calls) == n  # faulted: nothing
    core.tick(0.28, None, goal=True)
    link.op_state = "OP_COLLISION"
    core.tick(0.3, None)  # not ready: faulted at the tick
    link.op_state = "OP_IDLE"
    assert core.forward(0.31, Command(HOME + 0.01, 11)) == () and len(link.calls) == n


def test_a_lost_controller_stops_publishing_and_reports_once():
    core, link = _streaming()
    link.fail = "UNAVAILABLE (connection refused)"
    out = core.tick(0.02, Command(HOME + 0.02, 2))
    assert out.q_rad is None and _kinds(out) == ["robot_connection"]
    assert "stop_teleop failed too" in out.events[0][2]
    assert not core.tick(0.04, None).events  # one event per fault, not one per tick
    link.fail = None
    out = core.tick(0.06, Command(HOME + 0.02, 3))
    assert out.q_rad is not None and core.state == "faulted" and not out.events


def test_another_arm_on_the_bus_and_exit_stop_teleop():
    core, link = _streaming()
    out = core.tick(0.02, Command(HOME + 0.02, 2), other_arm="sim")
    assert out.q_rad is None and _kinds(out) == ["other_arm"] and link.calls[-1] == ("stop",)
    core, link = _streaming()
    assert core.close()[0][1] == "teleop" and link.calls[-1] == ("stop",) and core.state == "idle"
    assert core.close() == []  # idempotent


def test_config_is_validated():
    for bad in ({"vel_ratio": 1.5}, {"acc_ratio": 0.0}, {"max_gap_ticks": 0}, {"port_index": 2},
                {"rpc_timeout_s": 0.0}, {"robot_ip": ""}, {"ready_states": ()}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            BridgeConfig(**bad)


# ------------------------------------------------------------------ IndyDCP3 against the fake controller
pytest.importorskip("neuromeka", reason="the bridge extra (make setup) is not installed")
from cobotguard.hardware.dcp import DcpLink  # noqa: E402
from cobotguard.hardware.fake_indy7 import FakeIndy7, loopback_host  # noqa: E402


def test_indydcp3_client_against_the_fake_controller():
    host = loopback_host()
    with FakeIndy7(host, q0_deg=[10, -20, 30, -40, 50, -60]) as fake:
        link = DcpLink(host, 0, timeout_s=0.04)
        try:
            r = link.read()
            assert r.op_state == "OP_IDLE" and np.allclose(r.q_deg, [10, -20, 30, -40, 50, -60])
            link.start_teleop()
            assert link.read().op_state == "TELE_OP"
            link.move([11, -20, 30, -40, 50, -60], 0.8, 7.0)
            wait_until(lambda: abs(link.read().q_deg[0] - 11) < 1e-9, 2, what="the fake arm tracks")
            assert fake.methods == [10, 10]  # StartTeleOp and MoveTeleJ: TELE_JOINT_ABSOLUTE
            link.stop_teleop()
            assert fake.calls[-1] == "StopTeleOp" and not fake.teleop and fake.moves_outside_teleop == 0
            fake.delay_s = 0.3  # slow answers: past the deadline, a LinkError in ~0.04 s, not a blocked tick
            t0 = time.monotonic()
            with pytest.raises(LinkError, match="DEADLINE_EXCEEDED"):
                link.read()
            assert time.monotonic() - t0 < 0.2
            fake.delay_s = 0.0
            fake.stop()
            with pytest.raises(LinkError, match="UNAVAILABLE"):
                link.read()
        finally:
            link.close()


# ------------------------------------------------------------------ the service over the bus, ik driving
class Events:
    def __init__(self, session, keys):
        self.items: list[dict] = []
        self.sub = session.declare_subscriber(keys.events, self._on)

    def _on(self, sample) -> None:
        self.items.append(json.loads(sample.payload.to_bytes()))

    def bridge(self, kind: str, since: int = 0) -> list[dict]:
        return [e for e in self.items[since:] if e["service"] == "indy7_bridge" and e["kind"] == kind]


@pytest.fixture(scope="module")
def real(bus, session):
    """router + ik + indy7_bridge, the fake controller in this process on a loopback address of its own."""
    host = loopback_host()
    fake = FakeIndy7(host).start()
    state = {"fake": fake, "host": host, "js": None}
    ev = Events(session, bus.keys)
    js = session.declare_subscriber(bus.keys.joint_state,
                                    lambda s: state.__setitem__("js", messages.decode(messages.JointState,
                                                                                      s.payload.to_bytes())))
    # Deadline and gap wider than the defaults (0.04 s, 2 ticks), which are tested above without the bus: on the
    # shared 2-core test machine (load 5) the bridge's joint state arrives with p99 42-60 ms, max 99 ms, and ik
    # answers on it, so a 2-tick gap rule would trip on load alone
    bus.start("indy7_bridge", "--robot-ip", host, "--rpc-timeout-s", "0.25", "--max-gap-ticks", "10")
    bus.start("ik")
    wait_alive(session, bus.keys, ["indy7_bridge", "ik"])
    wait_until(lambda: state["js"] is not None, 10, what="joint state from the bridge")
    yield state, ev
    bus.stop("ik")
    bus.stop("indy7_bridge")
    js.undeclare()
    state["fake"].stop()


def _tcp(session, keys):
    from cobotguard.bus import query_json

    st = query_json(session, keys.status, 2.0) or {}
    return np.asarray((st.get("tcp") or {}).get("position", [np.nan] * 3))


def _reach(session, keys, goal, timeout_s=15.0):
    put_json(session, keys.goal, {"position": list(goal)})
    wait_until(lambda: np.linalg.norm(_tcp(session, keys) - goal) < 1e-3, timeout_s, 0.1, f"goal {goal} reached")


def test_the_stack_reaches_a_goal_through_the_fake_controller(real, bus, session):
    state, ev = real
    fake = state["fake"]
    assert not fake.teleop and not fake.moves  # armed only by a goal
    _reach(session, bus.keys, (0.5, 0.2, 0.3))
    assert fake.teleop and set(fake.methods) == {10} and fake.moves_outside_teleop == 0
    moves = np.asarray(fake.moves) / DEG_PER_RAD
    assert np.all(moves >= INDY7.lower_rad) and np.all(moves <= INDY7.upper_rad)
    np.testing.assert_allclose(state["js"].q_rad, fake.q_rad, atol=0.05)  # published = the controller's, in rad
    assert ev.bridge("teleop") and not [e for e in ev.items if e["service"] == "indy7_bridge"
                                        and e["level"] == "error"]


def _fault_then_resume(real, bus, session, inject, clear, kind, goal):
    state, ev = real
    n = len(ev.items)
    put_json(session, bus.keys.goal, {"position": list(goal)})
    moves = len(state["fake"].moves)
    wait_until(lambda: state["fake"].teleop and len(state["fake"].moves) > moves + 10, 10, what="streaming")
    inject()  # the goal was taken (the arm moves toward it): the fault comes mid-motion
    wait_until(lambda: ev.bridge(kind, n), 10, what=f"{kind} event")
    clear()
    fake = state["fake"]
    wait_until(lambda: not fake.teleop, 5, what="teleop stopped")
    moves = len(fake.moves)
    time.sleep(0.5)  # ik streams all along: the bridge does not resume
    assert not fake.teleop and len(fake.moves) == moves
    _reach(session, bus.keys, goal)
    assert fake.teleop and ev.bridge("resume", n)
    return ev.bridge(kind, n)[0]


def test_robot_not_ready_stops_teleop_until_a_new_goal(real, bus, session):
    fake = real[0]["fake"]
    ev = _fault_then_resume(real, bus, session, lambda: setattr(fake, "op_state", "OP_COLLISION"),
                            lambda: setattr(fake, "op_state", None), "robot_not_ready", (0.45, -0.1, 0.35))
    assert "OP_COLLISION" in ev["message"] and ev["level"] == "error"


def test_slow_answers_stop_teleop_until_a_new_goal(real, bus, session):
    fake = real[0]["fake"]
    ev = _fault_then_resume(real, bus, session, lambda: setattr(fake, "delay_s", 0.6),
                            lambda: setattr(fake, "delay_s", 0.0), "robot_connection", (0.5, 0.15, 0.3))
    assert "DEADLINE_EXCEEDED" in ev["message"]


def test_controller_killed_mid_motion(real, bus, session):
    state = real[0]

    def kill():
        state["q_deg"] = state["fake"].q_rad * DEG_PER_RAD
        state["fake"].stop()

    def restart():  # the controller comes back where the arm stopped
        time.sleep(0.5)
        state["fake"] = FakeIndy7(state["host"], q0_deg=state["q_deg"]).start()

    ev = _fault_then_resume(real, bus, session, kill, restart, "robot_connection", (0.5, 0.2, 0.25))
    assert "UNAVAILABLE" in ev["message"] or "DEADLINE_EXCEEDED" in ev["message"]


def test_a_gap_in_the_command_stream_and_a_command_past_the_limits(real, bus, session):
    state, ev = real
    n = len(ev.items)
    bus.stop("ik")  # mid-motion or holding: the stream stops
    wait_until(lambda: ev.bridge("command_gap", n), 5, what="command_gap event")
    wait_until(lambda: not state["fake"].teleop, 5, what="teleop stopped")
    fake = state["fake"]
    near = INDY7.upper_rad - 0.01
    fake.set_q_deg(near * DEG_PER_RAD)
    put_json(session, bus.keys.goal, {"position": [0.5, 0.2, 0.3]})  # re-arms; this test plays the ik
    stop = threading.Event()
    target = near.copy()

    def stream():
        seq = 0
        while not stop.wait(0.02):
            seq += 1
            msg = messages.JointCommand(controller="ik")
            msg.q_rad[:] = target.tolist()
            session.put(bus.keys.joint_command, messages.stamp(msg, seq).SerializeToString())

    t = threading.Thread(target=stream, daemon=True)
    t.start()
    try:
        wait_until(lambda: fake.teleop, 5, what="teleop from the test's stream")
        target[0] = INDY7.upper_rad[0] + 0.002
        wait_until(lambda: ev.bridge("joint_limit", n), 5, what="joint_limit event")
        wait_until(lambda: len(ev.bridge("command_gap", n)) >= 2, 5, what="refused commands are a gap")
    finally:
        stop.set()
        t.join()
    assert np.all(np.asarray(fake.moves) <= INDY7.upper_rad * DEG_PER_RAD + 1e-9)
    assert not fake.teleop


# ------------------------------------------------------------------ selection, packaging, CLIs
def test_one_switch_selects_the_arm_in_launch_and_compose():
    import shutil
    import subprocess
    import sys

    import yaml
    from cobotguard import graph
    from cobotguard.launch import launch_args, nodes_to_start

    sim = [n.name for n in nodes_to_start(arm="sim")[0]]
    real = [n.name for n in nodes_to_start(arm="real")[0]]
    fake = nodes_to_start(arm="fake")[0]
    assert "sim" in sim and "indy7_bridge" not in sim and "indy7_bridge" in real and "sim" not in real
    assert set(sim) - {"sim"} == set(real) - {"indy7_bridge", "realsense_bridge"}
    # fake: the bridge to the sim behind a fake controller, with the slack of one loaded machine
    assert {n.name for n in fake} == set(sim) - {"sim"} | {"fake_indy7", "indy7_bridge"}
    assert launch_args(fake)["indy7_bridge"] == ["--rpc-timeout-s", "0.25", "--max-gap-ticks", "10"]
    assert "indy7_bridge" not in launch_args(nodes_to_start(arm="real")[0])
    with pytest.raises(ValueError, match="arm"):
        graph.for_arm(graph.NODES, "mujoco")
    bridge = yaml.safe_load(graph.compose_yaml())["services"]["indy7_bridge"]
    assert bridge["profiles"] == ["real"] and bridge["image"] == "cobotguard:bridge"
    assert bridge["command"].split() == ["indy7_bridge", "${COBOTGUARD_INDY7_BRIDGE_ARGS:-}"]
    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "launch", "--robot-ip", "10.0.0.2"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--robot-ip needs --arm real" in r.stderr
    if shutil.which("docker-compose"):
        r = subprocess.run(["docker-compose", "--profile", "real", "config", "--services"], capture_output=True,
                           text=True, timeout=60, cwd=graph.__file__.rsplit("/shared/", 1)[0])
        assert r.returncode == 0 and "indy7_bridge" in r.stdout.split(), r.stderr


def test_neuromeka_is_pinned_once_and_installed_without_its_dependencies():
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    run = [sys.executable, str(root / "docker" / "requirements.py"), str(root / "pyproject.toml")]
    nodeps = subprocess.run([*run, "bridge", "--no-deps"], capture_output=True, text=True, check=True).stdout.split()
    assert nodeps == subprocess.run([*run, "all", "--no-deps"], capture_output=True, text=True,
                                    check=True).stdout.split()
    assert len(nodeps) == 1 and nodeps[0].startswith("neuromeka==")
    assert subprocess.run([*run, "ui", "--no-deps"], capture_output=True, text=True, check=True).stdout.strip() == ""
    reqs = subprocess.run([*run, "bridge"], capture_output=True, text=True, check=True).stdout.split()
    assert "neuromeka" not in " ".join(reqs) and any(r.startswith("grpcio==") for r in reqs)
    from importlib.metadata import version

    import grpc
    import neuromeka  # noqa: F401 - its generated modules load under our protobuf runtime

    assert nodeps[0] == f"neuromeka=={version('neuromeka')}"
    assert f"grpcio=={grpc.__version__}" in reqs


def test_the_bridge_and_fake_controller_clis_run():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "indy7_bridge", "--help"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "--robot-ip" in r.stdout and "--vel-ratio" in r.stdout
    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "indy7_bridge", "--vel-ratio", "2"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "vel_ratio" in r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-m", "cobotguard.hardware.fake_indy7", "--host", loopback_host(),
                        "--seconds", "0.2"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "served 0 calls" in r.stdout, r.stderr
