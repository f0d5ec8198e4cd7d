"""Keys, protobuf messages and JSON command validation (no bus)."""

import json
import math

import numpy as np
import pytest
from cobotguard.interface import messages as M
from cobotguard.interface.commands import CommandError, parse_goal, parse_mode, parse_stop, parse_tool
from cobotguard.interface.keys import TABLE, Keys, markdown_table


def test_keys_under_robot_prefix():
    k = Keys("indy7")
    assert k.joint_state == "cobotguard/indy7/state/joints"
    assert k.goal == "cobotguard/indy7/cmd/goal" and k.status == "cobotguard/indy7/status"
    assert all(getattr(k, attr).startswith("cobotguard/indy7/") for attr, *_ in TABLE)
    assert Keys("arm2").joint_command == "cobotguard/arm2/control/joint_command"
    with pytest.raises(ValueError):
        Keys("a/b")
    assert "cobotguard/indy7/cmd/mode" in markdown_table()


def test_joint_state_round_trip_and_header():
    js = M.JointState(gripper_m=0.01, sim_time_s=1.5)
    js.q_rad.extend([0.1, -0.2, 0.3, 0.4, 0.5, 0.6])
    js.qd_rad_s.extend([0.0] * 6)
    M.stamp(js, 7, origin_stamp_ns=123)
    back = M.decode(M.JointState, js.SerializeToString())
    assert back.header.seq == 7 and back.header.origin_stamp_ns == 123 and back.header.stamp_ns > 0
    assert np.allclose(M.finite_vector(back.q_rad, 6, "q"), [0.1, -0.2, 0.3, 0.4, 0.5, 0.6])


def test_depth_frame_round_trip():
    depth = (np.arange(12, dtype=np.uint16).reshape(3, 4) * 100).astype("<u2")
    f = M.DepthFrame(width=4, height=3, depth_scale_m=0.001, data=depth.tobytes())
    back = M.decode(M.DepthFrame, f.SerializeToString())
    assert np.allclose(M.depth_image(back), depth * 0.001)
    bad = M.DepthFrame(width=5, height=3, depth_scale_m=0.001, data=depth.tobytes())
    with pytest.raises(M.DecodeError, match="bytes for 5x3"):
        M.depth_image(bad)


def test_voxel_grid_shape_checked():
    g = M.VoxelGrid(voxel_m=0.05, data=bytes(12 * 20 * 12))
    g.dims.extend([12, 20, 12])
    assert M.voxel_array(g).shape == (12, 20, 12)
    g2 = M.VoxelGrid(voxel_m=0.05, data=bytes(10))
    g2.dims.extend([12, 20, 12])
    with pytest.raises(M.DecodeError):
        M.voxel_array(g2)


def test_decode_errors():
    with pytest.raises(M.DecodeError, match="undecodable"):
        M.decode(M.JointState, b"\xff\xff\xff\xff")
    with pytest.raises(M.DecodeError, match="expected 6"):
        M.finite_vector([1.0] * 5, 6, "q")
    with pytest.raises(M.DecodeError, match="non-finite"):
        M.finite_vector([1.0, math.nan, 0, 0, 0, 0], 6, "q")


def test_critic_range_and_the_unknown_convention():
    ok = M.decode_stream("critic", M.Critic(body=0.2, tool=0.9).SerializeToString())
    assert (ok.body, ok.tool, ok.unknown) == (0.2, 0.9, False)  # a producer without the field: known
    unknown = M.decode_stream("critic", M.Critic(body=1.0, tool=1.0, unknown=True).SerializeToString())
    assert unknown.unknown
    with pytest.raises(M.DecodeError, match="unknown critic reports body = tool = 1.0"):
        M.decode_stream("critic", M.Critic(body=0.1, tool=1.0, unknown=True).SerializeToString())
    with pytest.raises(M.DecodeError, match=r"\[0, 1\]"):
        M.decode_stream("critic", M.Critic(body=1.5, tool=0.0).SerializeToString())


def test_a_policy_target_is_a_joint_target_or_a_correction_never_both():
    """``PolicyTarget``: q_rad (an absolute target) or correction_rad with its step limit (a correction on the
    nominal law's step, composed by the ik); anything else is a DecodeError naming the field."""
    def target(**kw) -> bytes:
        return M.PolicyTarget(**kw).SerializeToString()

    assert list(M.decode_stream("policy_target", target(q_rad=[0.1] * 6, residual_rad=[0.0] * 6)).q_rad) == [0.1] * 6
    ok = M.decode_stream("policy_target", target(correction_rad=[0.01] * 6, step_limit_rad=0.1))
    assert list(ok.correction_rad) == [0.01] * 6 and ok.step_limit_rad == 0.1
    for kw, reason in [({}, "PolicyTarget.q_rad: expected 6"),
                       ({"correction_rad": [0.0] * 6, "step_limit_rad": 0.1, "q_rad": [0.0] * 6}, "not both"),
                       ({"correction_rad": [0.0] * 5, "step_limit_rad": 0.1}, "correction_rad: expected 6"),
                       ({"correction_rad": [0.0] * 5 + [math.nan], "step_limit_rad": 0.1}, "non-finite"),
                       ({"correction_rad": [0.0] * 6}, "step_limit_rad must be in"),
                       ({"correction_rad": [0.0] * 6, "step_limit_rad": math.inf}, "step_limit_rad must be in"),
                       ({"correction_rad": [0.0] * 6, "step_limit_rad": 0.6}, "step_limit_rad must be in")]:
        with pytest.raises(M.DecodeError, match=reason):
            M.decode_stream("policy_target", target(**kw))


def test_schema_descriptor_and_proto_text():
    assert len(M.file_descriptor_set()) > 100
    text = M.proto_text()
    assert "message JointState" in text and "repeated double q_rad = 2;" in text


def test_goal_parsing():
    g = parse_goal(json.dumps({"position": [0.5, 0.0, 0.3], "rpy": [3.14159, 0, 0]}))
    assert g.position == (0.5, 0.0, 0.3)
    assert parse_goal(b'{"position": [0.5, 0.1, 0.3]}').rpy == (math.pi, 0.0, math.pi)


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"{not json", "malformed JSON"),
        (b"[1, 2]", "expected a JSON object"),
        (b'{"rpy": [0, 0, 0]}', "missing field 'position'"),
        (b'{"position": [0.5, 0.1]}', "list of 3 numbers"),
        (b'{"position": [0.5, "a", 0.1]}', "must hold numbers"),
        (b'{"position": [0.5, NaN, 0.1]}', "non-finite"),
        (b'{"position": [0.5, Infinity, 0.1]}', "non-finite"),
        (b'{"position": [3.0, 0.0, 0.3]}', "outside the workspace"),
        (b'{"position": [0.5, 0.0, -0.1]}', "outside the workspace"),
        (b'{"position": [0.5, 0.0, 0.3], "speed": 3}', "unknown field"),
    ],
)
def test_goal_rejections(payload, reason):
    with pytest.raises(CommandError, match=reason):
        parse_goal(payload)


def test_mode_tool_stop():
    assert parse_mode(b'{"mode": "protective"}') == "protective"
    with pytest.raises(CommandError, match="unknown mode"):
        parse_mode(b'{"mode": "turbo"}')
    t = parse_tool(b'{"size": [0.1, 0.14, 0.2], "offset": [0, 0, 0.1]}')
    assert t.size == (0.1, 0.14, 0.2)
    # outside the trained tool range (the one definition in the robot table): refused, the range named
    with pytest.raises(CommandError, match="trained range is lower y in"):
        parse_tool(b'{"size": [0.1, 0.1, 0.1], "offset": [0, 0, 0.05]}')  # narrower than the gripper
    with pytest.raises(CommandError, match="trained range"):
        parse_tool(b'{"size": [0.1, 0.14, 0.4], "offset": [0, 0, 0.2]}')  # beyond 0.15 m ahead of the fingers
    assert parse_tool(b'{"size": [0.08, 0.14, 0.1]}').offset == (0.0, 0.0, 0.05)  # default: from the flange
    bads = (b'{"size": [0.1, 0.1]}', b'{"size": [0.1, 0.1, -0.2]}', b'{"size": [0.1, 0.1, 0.1], "offset": [0, 0, 2]}')
    for bad in bads:
        with pytest.raises(CommandError):
            parse_tool(bad)
    assert parse_stop(b"{}") is None and parse_stop(b"") is None
    with pytest.raises(CommandError):
        parse_stop(b"nope")


def test_event_budget_limits_each_kind_and_counts_the_rest():
    from cobotguard.bus import EventBudget

    b = EventBudget(burst=3, window_s=1.0)
    got = [b.admit("bad_joint_state", 0.01 * i) for i in range(10)]
    assert [g[0] for g in got] == [True] * 3 + [False] * 7
    assert [g[2] for g in got].count(True) == 1 and got[3][2]  # one notice, at the first suppressed event
    assert b.admit("bad_critic", 0.2)[0]  # kinds have their own budget
    send, suppressed_before, _ = b.admit("bad_joint_state", 1.05)  # next window: reports what it held back
    assert send and suppressed_before == 7
    assert b.admit("bad_joint_state", 1.06)[1] == 0
