"""The sim service over the real router: streams, status, and bad input that must not move the robot."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from cobotguard.bus import query_json
from cobotguard.interface import messages
from cobotguard.robot.table import INDY7
from conftest import put_json, wait_alive, wait_until


class Collector:
    """Keeps every sample of a key (decoded by ``decode``) with its arrival time."""

    def __init__(self, session, key, decode):
        self.items: list[tuple[float, object]] = []
        self._lock = threading.Lock()
        self._decode = decode
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        item = (time.monotonic(), self._decode(sample.payload.to_bytes()))
        with self._lock:
            self.items.append(item)

    def since(self, t: float) -> list:
        with self._lock:
            return [x for ts, x in self.items if ts >= t]

    def last(self):
        with self._lock:
            return self.items[-1][1] if self.items else None


@pytest.fixture(scope="module")
def sim(bus, session):
    bus.start("sim")
    wait_alive(session, bus.keys, ["sim"])
    k = bus.keys
    streams = {
        "joints": Collector(session, k.joint_state, lambda b: messages.decode(messages.JointState, b)),
        "depth": Collector(session, k.depth, lambda b: messages.decode(messages.DepthFrame, b)),
        "events": Collector(session, k.events, json.loads),
    }
    wait_until(lambda: streams["joints"].last() is not None, 20, what="first joint state")
    yield streams
    bus.stop("sim")


def _errors(events: Collector, kind: str, t: float) -> list[dict]:
    return [e for e in events.since(t) if e.get("service") == "sim" and e["level"] == "error" and e["kind"] == kind]


def _command(q, gripper_m: float = 0.0) -> bytes:
    msg = messages.JointCommand(controller="ik", gripper_m=gripper_m)
    msg.q_rad[:] = list(q)
    return messages.stamp(msg, 0).SerializeToString()


def test_joint_state_at_50_hz(sim):
    t0 = time.monotonic()
    time.sleep(2.0)
    got = sim["joints"].since(t0)
    assert 50 <= len(got) <= 110, len(got)  # 2 s at 50 Hz (a loaded 2-core CI machine may lag)
    seqs = [m.header.seq for m in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    m = got[-1]
    assert len(m.q_rad) == 6 and len(m.qd_rad_s) == 6 and len(m.q_cmd_rad) == 6
    assert m.header.stamp_ns > 0 and m.header.origin_stamp_ns == m.header.stamp_ns and m.sim_time_s > 0
    np.testing.assert_allclose(m.q_rad, INDY7.q_home_rad, atol=1e-3)  # no scenario: home pose


def test_depth_frames_arrive_with_the_right_size(sim):
    t0 = time.monotonic()
    time.sleep(2.0)
    frames = sim["depth"].since(t0)
    assert len(frames) >= 16, len(frames)  # 15 Hz nominal; slack for a loaded 2-core machine
    f = frames[-1]
    assert (f.width, f.height) == (INDY7.camera.width_px, INDY7.camera.height_px)
    depth = messages.depth_image(f)
    assert 0.3 <= depth[depth > 0].min() and depth.max() <= 3.0 and np.mean(depth > 0) > 0.3
    assert len(f.p_base_cam_m) == 3 and len(f.q_base_cam_wxyz) == 4


def test_sim_status_answers(sim, bus, session):
    st = query_json(session, bus.keys.sim_status)
    assert st is not None and st["service"] == "sim"
    assert st["time_s"] > 0 and st["mode"] == "engage" and st["obstacles"] == []
    assert st["collisions"]["body"] == 0 and st["collisions"]["tool"] == 0
    assert st["rates"]["joint_state_hz"] > 0
    assert st["workers"]["physics"]["state"] == "running" and st["workers"]["physics"]["on_crash"] == "exit"
    assert st["workers"]["depth"]["state"] == "running" and st["workers"]["depth"]["restarts"] == 0


def test_bad_joint_commands_are_rejected_and_do_not_move_the_robot(sim, bus, session):
    k = bus.keys
    target = np.array(INDY7.q_home_rad) + [0.15, 0.0, 0.1, 0.0, 0.0, 0.0]
    session.put(k.joint_command, _command(target))
    wait_until(lambda: np.allclose(sim["joints"].last().q_cmd_rad, target), 5, what="valid target taken")
    wait_until(lambda: np.allclose(sim["joints"].last().q_rad, target, atol=1e-4), 10, what="robot settled")
    t0 = time.monotonic()
    bad = [
        _command([0.0, 0.0, float("nan"), 0.0, 0.0, 0.0]),
        _command([0.1] * 5),
        _command(target, gripper_m=float("inf")),
        b"\xff\xff not a protobuf",
    ]
    for payload in bad:
        session.put(k.joint_command, payload)
        time.sleep(0.1)
    wait_until(lambda: len(_errors(sim["events"], "joint_command", t0)) >= 3, 5, what="error events")
    reasons = " | ".join(e["message"] for e in _errors(sim["events"], "joint_command", t0))
    assert "non-finite" in reasons and "expected 6 values" in reasons
    time.sleep(0.3)
    last = sim["joints"].last()
    np.testing.assert_allclose(last.q_cmd_rad, target)  # the last valid target is kept
    np.testing.assert_allclose(last.q_rad, target, atol=1e-4)  # and the robot stays there


def test_scenarios_over_the_bus(sim, bus, session):
    k = bus.keys
    q_before = np.array(sim["joints"].last().q_rad)
    t0 = time.monotonic()
    put_json(session, k.scenario, b"{not json")
    put_json(session, k.scenario, {"obstacles": [{"shape": "sphere", "size": [0.1], "position": [0.5, 0, 0.1]}]})
    put_json(session, k.scenario, {"name": "x", "duration": 1.0, "goal_path": {"waypoints": [[0.5, 0, float("nan")]]}})
    wait_until(lambda: len(_errors(sim["events"], "scenario", t0)) >= 3, 5, what="scenario error events")
    reasons = [e["message"] for e in _errors(sim["events"], "scenario", t0)]
    assert any("sphere" in r for r in reasons) and any("non-finite" in r for r in reasons)
    assert query_json(session, k.sim_status)["obstacles"] == []
    np.testing.assert_allclose(sim["joints"].last().q_rad, q_before, atol=1e-4)

    box = {"shape": "box", "size": [0.1, 0.1, 0.2], "position": [0.7, 0.3, 0.1], "velocity": [0.0, -0.05, 0.0]}
    put_json(session, k.scenario, {"obstacles": [box]})
    wait_until(lambda: len(query_json(session, k.sim_status)["obstacles"]) == 1, 5, what="obstacle loaded")
    np.testing.assert_allclose(sim["joints"].last().q_rad, q_before, atol=1e-3)  # obstacles alone keep the arm

    from cobotguard.scenario import load_scenario

    put_json(session, k.scenario, load_scenario("crossing_0.2").to_dict())
    wait_until(lambda: query_json(session, k.sim_status)["scenario"] == "crossing_0.2", 5, what="scenario loaded")
    st = query_json(session, k.sim_status)
    assert st["obstacles"][0]["shape"] == "cylinder"


def test_command_state_sets_mode_and_tool(sim, bus, session):
    k = bus.keys
    put_json(session, k.command_state, {"goal": None, "mode": "protective",
                                        "tool": {"size": [0.1, 0.14, 0.2], "offset": [0, 0, 0.1]}})
    wait_until(lambda: query_json(session, k.sim_status)["mode"] == "protective", 5, what="mode taken")
    assert query_json(session, k.sim_status)["tool"]["size"] == [0.1, 0.14, 0.2]
    t0 = time.monotonic()
    put_json(session, k.command_state, {"mode": "reckless"})
    wait_until(lambda: _errors(sim["events"], "command_state", t0), 5, what="command state error")
    assert query_json(session, k.sim_status)["mode"] == "protective"


def test_cli_help_and_bad_scenario_exit():
    out = subprocess.run([sys.executable, "-m", "cobotguard.cli", "sim", "--help"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and "--joint-state-hz" in out.stdout and "--scenario" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "cobotguard.cli", "sim", "--scenario", "no_such_scenario"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no such scenario" in bad.stderr


class FakeEvents:
    def __init__(self):
        self.errors: list[tuple[str, str, dict]] = []
        self.infos: list[tuple[str, str]] = []

    def error(self, kind, message, **extra):
        self.errors.append((kind, message, extra))

    def info(self, kind, message, **extra):
        self.infos.append((kind, message))


def test_sim_node_without_zenoh():
    """The shell's input handling, scripted (no bus): bad input is reported and ignored (bounding a flood
    of reports is bus.EventBudget's job, tested with the events)."""
    from cobotguard.robot.guards import GuardConfig
    from cobotguard_services.sim.main import SimConfig, SimNode

    ev = FakeEvents()
    cfg = SimConfig(scenario="static_center", camera=False, guards=GuardConfig(reset_grace_s=0.0))
    node = SimNode(cfg, ev)
    q0 = node.world.q_cmd
    for _ in range(3):
        node.on_joint_command(_command([float("nan")] * 6))
    assert [e[0] for e in ev.errors] == ["joint_command"] * 3  # each bad command is reported
    np.testing.assert_array_equal(node.world.q_cmd, q0)
    node.on_joint_command(_command(q0 + 0.1, gripper_m=0.02))
    np.testing.assert_allclose(node.world.q_cmd, q0 + 0.1)
    # the robot side's own guard: a target that jumps too far from the current one is refused
    node.on_joint_command(_command(q0 + 0.5))
    np.testing.assert_allclose(node.world.q_cmd, q0 + 0.1)
    assert "jumps 0.400 rad" in ev.errors[-1][1]
    node.on_scenario(b'{"obstacles": []}')
    assert node.world.obstacles == () and ev.infos[-1][0] == "scenario"
    node.on_command_state(b'{"mode": "engage", "tool": null}')
    assert node.world.mode == "engage"
    node.on_command_state(b"[1, 2]")
    assert ev.errors[-1][0] == "command_state"
    deep = b"[" * 100_000 + b"]" * 100_000  # RecursionError in json.loads (issue 15): reported, never raised
    node.on_scenario(deep)
    node.on_command_state(deep)
    assert [e[0] for e in ev.errors[-2:]] == ["scenario", "command_state"]
    assert node.world.obstacles == () and node.world.mode == "engage"
    js = node.joint_state(seq=3)
    assert js.header.seq == 3 and len(js.q_cmd_rad) == 6 and js.gripper_m >= 0
    assert node.status()["scenario"] == "static_center"
    with pytest.raises(ValueError, match="physics_hz"):
        SimConfig(physics_hz=100)


def test_depth_noise_is_configurable_and_validated():
    import subprocess
    import sys

    from cobotguard.sim.camera import DepthNoise
    from cobotguard_services.sim.main import SimConfig

    cfg = SimConfig(depth_noise=DepthNoise(0.0, 0.0, 0.0))
    assert cfg.depth_noise.dropout == 0.0
    with pytest.raises(ValueError, match="invalid depth noise"):
        DepthNoise(dropout=1.5)
    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "sim", "--depth-noise.dropout", "1.5"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "invalid depth noise" in (r.stderr + r.stdout)
