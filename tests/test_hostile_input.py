"""Hostile payloads on every key, without a bus (issue 15): each parser raises only its own error with a reason,
sizes are checked before parsing, and the counts of ``interface.keys`` are enforced. The same payloads over
a real router against the running services: ``tests/test_fuzz_bus.py``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cobotguard.interface import messages as M
from cobotguard.interface.commands import (
    CommandError,
    command_state_json,
    event,
    parse_command_state,
    parse_event,
    parse_goal,
    parse_mode,
    parse_stop,
    parse_tool,
)
from cobotguard.interface.keys import (
    EVENT_MESSAGE_MAX_CHARS,
    GOAL_PATH_MAX_WAYPOINTS,
    LATENT_MAX_VALUES,
    PAYLOAD_MAX_BYTES,
    SCENARIO_MAX_OBSTACLES,
    TABLE,
    VOXEL_DIMS,
    attr_of,
)
from cobotguard.interface.payload import load_json
from cobotguard.record.channels import json_stamp_ns, spec_for
from cobotguard.record.control import parse_start
from cobotguard.robot.table import INDY7
from cobotguard.scenario import ScenarioError, load_scenario, parse_scenario_payload
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

DEEP = b"[" * 10000 + b"]" * 10000  # issue 15: RecursionError in json.loads
BIG_INT = b"1" + b"0" * 900  # 1e900: parses (under the 4300-digit limit), then math.isfinite overflows
JSON_PARSERS = {
    "events": parse_event,
    "goal": parse_goal,
    "mode": parse_mode,
    "tool": parse_tool,
    "stop": parse_stop,
    "command_state": parse_command_state,
    "recorder_start": lambda p: parse_start(p, "cobotguard/**"),
}


def _scenario(**over) -> dict:
    s = load_scenario("static_center").to_dict()
    s.update(over)
    return s


# ------------------------------------------------------------------ the reported bugs
def test_deep_nesting_is_a_command_error_on_every_json_command():
    # (before: parse_goal raised RecursionError and killed ik's command thread)
    for parse in JSON_PARSERS.values():
        with pytest.raises(CommandError):
            parse(DEEP)
        within = b"[" * 500 + b"]" * 500  # under the size limit, still nested
        with pytest.raises(CommandError):
            parse(within)
    with pytest.raises(CommandError, match="over the limit of 1024 bytes for cmd/goal"):
        parse_goal(DEEP)


def test_deep_nesting_on_scenario_is_a_scenario_error():
    # (before: json.loads in the sim's on_scenario raised RecursionError and the sim crashed)
    with pytest.raises(ScenarioError, match="nested too deeply"):
        parse_scenario_payload(DEEP)


def test_huge_integers_are_rejected_not_overflowing():
    # (before: OverflowError from math.isfinite)
    with pytest.raises(CommandError, match="too large"):
        parse_goal(b'{"position": [' + BIG_INT + b", 0, 0.3]}")
    with pytest.raises(CommandError, match="too large"):
        parse_tool(b'{"size": [' + BIG_INT + b", 0.1, 0.1]}")
    s = json.dumps(_scenario(duration=0)).replace('"duration": 0', '"duration": ' + BIG_INT.decode())
    with pytest.raises(ScenarioError, match="too large"):
        parse_scenario_payload(s.encode())


def test_voxel_dims_overflow_is_a_decode_error():
    # (before: np.prod wrapped (2**31, 2**31, 4) to 0 bytes, and reshape raised ValueError)
    g = M.VoxelGrid(voxel_m=0.05)
    g.dims.extend([2**31, 2**31, 4])
    with pytest.raises(M.DecodeError, match="0 bytes"):
        M.voxel_array(g)


def test_recorder_stamps_and_channels_survive_deep_nesting():
    # (before: RecursionError in the recorder's writer thread, which ends the recorder)
    assert json_stamp_ns(DEEP) is None
    assert spec_for("cobotguard/indy7/not/a/key", DEEP).message_encoding == "application/octet-stream"


def test_sim_node_survives_deep_nesting_and_garbage():
    from cobotguard_services.sim.main import SimConfig, SimNode

    class Events:
        def __init__(self):
            self.errors: list[tuple[str, str]] = []

        def error(self, kind, message, **extra):
            self.errors.append((kind, message))

        def info(self, kind, message, **extra):
            pass

    ev = Events()
    node = SimNode(SimConfig(scenario="static_center", camera=False), ev)
    q_cmd, obstacles = node.world.q_cmd.copy(), node.world.obstacles
    bad_scenarios = [DEEP, b"\xff\xfe", json.dumps({"obstacles": [{"shape": "box", "size": [0.1] * 3,
                                                                    "position": [0.5, 0, 0]}] * 5000}).encode()]
    for payload in bad_scenarios:
        node.on_scenario(payload)
    assert [k for k, _ in ev.errors] == ["scenario"] * 3, ev.errors
    assert "SCENARIO_MAX_OBSTACLES" in ev.errors[2][1] or "PAYLOAD_MAX_BYTES" in ev.errors[2][1]
    for payload in (DEEP, b'{"mode": [' + b"[" * 900 + b"]" * 900 + b"]}", b'{"tool": {"size": [' + BIG_INT + b"]}}"):
        node.on_command_state(payload)
    for payload in (DEEP, b"\x0a\xff\xff\xff\xff\x0f", b"\x12" + b"\xff" * 9):
        node.on_joint_command(payload)
    assert len(ev.errors) == 9 and node.world.obstacles == obstacles and len(obstacles) == 1
    np.testing.assert_array_equal(node.world.q_cmd, q_cmd)


# ------------------------------------------------------------------ limits
def test_every_parsed_key_has_a_size_limit_and_it_is_checked_first():
    parsed = {attr for attr, _rel, kind, *_ in TABLE if kind != "token"}
    assert parsed == set(PAYLOAD_MAX_BYTES), parsed ^ set(PAYLOAD_MAX_BYTES)
    assert PAYLOAD_MAX_BYTES["depth"] == 2 * 1280 * 720 + 1024
    assert max(PAYLOAD_MAX_BYTES[a] for a in ("goal", "mode", "tool", "stop")) * 1000 < PAYLOAD_MAX_BYTES["depth"]
    assert VOXEL_DIMS == INDY7.workspace.dims == (12, 20, 12)
    for name, parse in JSON_PARSERS.items():
        over = b" " * PAYLOAD_MAX_BYTES[name] + b"{}"  # valid JSON, but one byte too many per space
        with pytest.raises(CommandError, match="PAYLOAD_MAX_BYTES"):
            parse(over)
    with pytest.raises(ScenarioError, match="PAYLOAD_MAX_BYTES"):
        parse_scenario_payload(b" " * PAYLOAD_MAX_BYTES["scenario"] + b"{}")
    for attr in ("joint_state", "joint_command", "policy_target", "critic", "depth", "voxels", "latent"):
        with pytest.raises(M.DecodeError, match="PAYLOAD_MAX_BYTES"):
            M.decode_stream(attr, bytes(PAYLOAD_MAX_BYTES[attr] + 1))
    assert attr_of("cobotguard/indy7/cmd/goal") == "goal" and attr_of("cobotguard/arm/alive/ik") == "alive"
    assert attr_of("elsewhere/indy7/cmd/goal") is None


def test_count_limits_name_themselves():
    obstacle = {"shape": "box", "size": [0.1, 0.1, 0.1], "position": [0.5, 0.3, 0.05]}
    ok, _ = parse_scenario_payload(json.dumps({"obstacles": [obstacle] * SCENARIO_MAX_OBSTACLES}))
    assert len(ok) == SCENARIO_MAX_OBSTACLES
    with pytest.raises(ScenarioError, match="SCENARIO_MAX_OBSTACLES"):
        parse_scenario_payload(json.dumps({"obstacles": [obstacle] * (SCENARIO_MAX_OBSTACLES + 1)}))
    with pytest.raises(ScenarioError, match="SCENARIO_MAX_OBSTACLES"):
        parse_scenario_payload(json.dumps(_scenario(obstacles=[obstacle] * (SCENARIO_MAX_OBSTACLES + 1))))
    path = {"waypoints": [[0.5, 0.0, 0.3]] * GOAL_PATH_MAX_WAYPOINTS}
    _, sc = parse_scenario_payload(json.dumps(_scenario(goal_path=path)))
    assert len(sc.goal_path.waypoints) == GOAL_PATH_MAX_WAYPOINTS
    path = {"waypoints": [[0.5, 0.0, 0.3]] * (GOAL_PATH_MAX_WAYPOINTS + 1)}
    with pytest.raises(ScenarioError, match="GOAL_PATH_MAX_WAYPOINTS"):
        parse_scenario_payload(json.dumps(_scenario(goal_path=path)))
    for bad, limit in (({"size": [1e6, 1, 1]}, "OBSTACLE_SIZE_MAX_M"), ({"position": [1e300, 0, 0]}, "POSITION")):
        with pytest.raises(ScenarioError, match=limit):
            parse_scenario_payload(json.dumps({"obstacles": [dict(obstacle, **bad)]}))


def _frame(w: int, h: int) -> bytes:
    f = M.DepthFrame(width=w, height=h, fx=1.0, fy=1.0, cx=0.0, cy=0.0, depth_scale_m=0.001, data=bytes(2 * w * h))
    return f.SerializeToString()


def test_stream_limits():
    assert M.decode_stream("depth", _frame(1280, 720)).width == 1280  # the largest mode fits its limit
    with pytest.raises(M.DecodeError, match="largest depth mode"):
        M.decode_stream("depth", M.DepthFrame(width=2000, height=10, data=bytes(40000)).SerializeToString())
    g = M.VoxelGrid(voxel_m=0.05, data=bytes(int(np.prod(VOXEL_DIMS))))
    g.dims.extend(VOXEL_DIMS)
    g.origin_m.extend(INDY7.workspace.lower_m)
    assert M.decode_stream("voxels", g.SerializeToString()).dims == list(VOXEL_DIMS)
    g2 = M.VoxelGrid(voxel_m=0.05, data=bytes(8))
    g2.dims.extend([2, 2, 2])
    with pytest.raises(M.DecodeError, match="VOXEL_DIMS"):
        M.decode_stream("occupancy", g2.SerializeToString())
    for n, ok in ((0, False), (1, True), (LATENT_MAX_VALUES, True), (LATENT_MAX_VALUES + 1, False)):
        lat = M.Latent()
        lat.values.extend([0.5] * n)
        if ok:
            assert len(M.decode_stream("latent", lat.SerializeToString()).values) == n
        else:
            with pytest.raises(M.DecodeError, match="Latent|PAYLOAD"):
                M.decode_stream("latent", lat.SerializeToString())


def _obstacles(**over) -> bytes:
    o = {"shape": "box", "size_m": [0.1, 0.2, 0.3], "position_m": [0.5, 0.0, 0.2], "velocity_m_s": [0.0, 0.2, 0.0],
         "yaw_rad": 0.3, **over}
    m = M.Obstacles()
    m.obstacles.add(**o)
    return m.SerializeToString()


def test_the_obstacle_stream_round_trips_and_refuses_what_no_scenario_could_hold():
    from cobotguard.scenario import SCENARIO_MAX_OBSTACLES, Obstacle

    obs = (Obstacle("box", (0.1, 0.2, 0.3), (0.5, 0.1, 0.2), (0.0, 0.2, 0.0), 0.3),
           Obstacle("cylinder", (0.05, 0.4), (0.5, -0.3, 0.2)))
    payload = M.stamp(M.obstacles_message(obs, 1.5), 1).SerializeToString()
    assert M.obstacles_from_message(M.decode_stream("sim_obstacles", payload)) == obs
    far = M.obstacles_from_message(M.decode_stream("sim_obstacles", _obstacles(position_m=[4.0, 0.0, 0.2])))
    assert far[0].position == (4.0, 0.0, 0.2)  # a moving obstacle may leave a scenario's bounds: still the world
    for over, reason in (({"position_m": [float("nan"), 0.0, 0.2]}, "non-finite"),
                         ({"position_m": [0.5, 0.0]}, "expected 3 values"),
                         ({"position_m": [1e6, 0.0, 0.0]}, "from the base"),
                         ({"velocity_m_s": [0.0, 9.0, 0.0]}, "speed"),
                         ({"size_m": [0.1, 0.2]}, "size must be 3 numbers"),
                         ({"size_m": [0.1, -0.2, 0.3]}, "size must be"),
                         ({"shape": "sphere"}, "unknown"),
                         ({"yaw_rad": float("inf")}, "non-finite")):
        with pytest.raises(M.DecodeError, match=reason):
            M.obstacles_from_message(M.decode_stream("sim_obstacles", _obstacles(**over)))
    many = M.obstacles_message([obs[1]] * (SCENARIO_MAX_OBSTACLES + 1)).SerializeToString()
    with pytest.raises(M.DecodeError, match="at most"):
        M.obstacles_from_message(M.decode_stream("sim_obstacles", many))


def test_event_messages_are_cut_to_fit_the_events_limit():
    ev = json.loads(event("ik", "error", "rejected_command", "x" * 100_000))
    assert len(ev["message"]) == EVENT_MESSAGE_MAX_CHARS
    assert len(event("ik", "error", "k", "é" * 100_000, key="cobotguard/indy7/cmd/goal")) < PAYLOAD_MAX_BYTES["events"]


# ------------------------------------------------------------------ property tests (seeded, bounded)
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=5),
    max_leaves=30,
)
FUZZ = settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))


def _dumps(v) -> bytes:
    return json.dumps(v, allow_nan=True).encode()


@FUZZ
@given(name=st.sampled_from(sorted(JSON_PARSERS)), value=json_values | st.binary(max_size=200))
def test_json_parsers_raise_only_command_errors(name, value):
    payload = value if isinstance(value, bytes) else _dumps(value)
    try:
        JSON_PARSERS[name](payload)
    except CommandError as exc:
        assert str(exc)  # a reason


@FUZZ
@given(value=json_values, field=st.sampled_from(["obstacles", "goal_path", "robot", "tool", "name", "duration",
                                                 "mode", "success", "randomize"]))
def test_scenario_parser_raises_only_scenario_errors(value, field):
    for obj in (_scenario(**{field: value}), {"obstacles": value}, value):
        try:
            parse_scenario_payload(_dumps(obj))
        except ScenarioError as exc:
            assert str(exc)


@FUZZ
@given(attr=st.sampled_from(["joint_state", "joint_command", "policy_target", "critic", "depth", "voxels",
                             "occupancy", "latent", "sim_obstacles"]), payload=st.binary(max_size=300))
def test_stream_decoders_raise_only_decode_errors(attr, payload):
    try:
        M.decode_stream(attr, payload)
    except M.DecodeError as exc:
        assert str(exc)


def test_load_json_reasons():
    with pytest.raises(ValueError, match="malformed JSON"):
        load_json(b"\xff", "events", ValueError)
    with pytest.raises(ValueError, match="malformed JSON"):
        load_json(b"1" * 5000, "events", ValueError)  # over Python's 4300-digit limit
    with pytest.raises(ValueError, match="nested too deeply"):
        load_json(DEEP, "scenario", ValueError)


def test_events_and_command_state_as_the_dashboard_reads_them():
    # (found by bench/fuzz_bus.py: one event with a list for its level, or a command state with a list for its
    # tool, made every dashboard render step fail until the event scrolled out of its log)
    from cobotguard.dashboard.panels import EventLog

    log = EventLog()
    for bad in (b'{"level": [1], "service": "x", "kind": "k", "message": "m"}', b'{"level": "error"}',
                b'{"level": "error", "service": "s", "kind": "k", "message": "m", "stamp_ns": 1e300}'):
        with pytest.raises(CommandError, match="events"):
            parse_event(bad)
    ev = parse_event(event("ik", "error", "rejected_command", "goal: ...", key="cobotguard/indy7/cmd/goal"))
    log.add_event(ev)
    assert "rejected_command" in log.markdown() and "REJECTED" in log.alert_html()
    with pytest.raises(CommandError, match="tool"):
        command_state_json(b'{"mode": "engage", "tool": [1, 2]}')
    cs = command_state_json(b'{"goal": {"position": [0.5, 0, 0.3]}, "tool": {"size": [0.1, 0.14, 0.1]}}')
    assert cs["tool"] == {"size": [0.1, 0.14, 0.1], "offset": [0.0, 0.0, 0.05]} and cs["mode"] is None
    assert cs["goal"]["position"] == [0.5, 0.0, 0.3] and cs["stopped"] is False


@FUZZ
@given(value=json_values, level=st.sampled_from(["error", "warn", "info"]))
def test_any_event_that_parses_renders_in_the_dashboard_log(value, level):
    from cobotguard.dashboard.panels import EventLog

    for obj in ({"level": level, "service": value, "kind": "k", "message": "m"},
                {"level": level, "service": "s", "kind": "k", "message": "m", "stamp_ns": value}, value):
        try:
            ev = parse_event(_dumps(obj))
        except CommandError:
            continue
        log = EventLog()
        log.add_event(ev)
        assert log.markdown() and log.alert_html()
