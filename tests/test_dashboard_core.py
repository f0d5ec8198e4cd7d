"""Pure parts of the dashboard (``cobotguard.dashboard``): no viser, no Zenoh, no browser."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from cobotguard.dashboard import commands as C
from cobotguard.dashboard.history import CRITIC_THRESHOLD, CriticHistory
from cobotguard.dashboard.latency import LatencyTracker, format_ms, latency_markdown, percentiles_ms
from cobotguard.dashboard.panels import EventLog, ToastThrottle, health_html, state_markdown
from cobotguard.dashboard.scene import (
    CUBE_FACES,
    CUBE_VERTICES,
    depth_points,
    goal_rpy,
    goal_wxyz,
    obstacles_from_status,
    tool_box_pose,
    voxel_view,
)
from cobotguard.interface import messages as M
from cobotguard.interface.commands import CommandError, Tool
from cobotguard.robot.kinematics import tcp_pose
from cobotguard.robot.table import INDY7
from cobotguard.scenario import list_scenarios
from cobotguard.sim.camera import depth_to_points, fill_depth_frame


# ------------------------------------------------------------------ scene
def _grid(occ: np.ndarray, origin=(0.2, -0.5, 0.0), voxel_m=0.05):
    g = M.VoxelGrid(voxel_m=voxel_m)
    g.dims[:] = list(occ.shape)
    g.origin_m[:] = list(origin)
    g.data = occ.astype(np.uint8).tobytes()
    return g


def test_voxel_view_centres_by_hand():
    occ = np.zeros((12, 20, 12), np.uint8)
    occ[0, 0, 0] = 255
    occ[3, 4, 5] = 200
    occ[1, 1, 1] = 100  # below the threshold
    v = voxel_view(_grid(occ), threshold=128)
    assert v.total == 2 and v.voxel_m == 0.05
    np.testing.assert_allclose(v.positions_m, [[0.225, -0.475, 0.025], [0.375, -0.275, 0.275]], atol=1e-6)
    assert v.values.tolist() == [255, 200]


def test_voxel_view_caps_and_rejects_bad_grids():
    occ = np.full((10, 10, 10), 255, np.uint8)
    v = voxel_view(_grid(occ), max_voxels=100)
    assert v.total == 1000 and len(v.positions_m) == 100
    # the subset spreads over the whole grid rather than one corner
    assert v.positions_m[:, 0].max() > 0.6
    bad = _grid(occ)
    bad.data = bad.data[:-1]
    with pytest.raises(M.DecodeError):
        voxel_view(bad)
    with pytest.raises(M.DecodeError):
        voxel_view(_grid(occ, voxel_m=0.0))
    assert voxel_view(_grid(np.zeros((2, 2, 2), np.uint8))).positions_m.shape == (0, 3)


def test_cube_mesh_is_closed_unit_cube():
    assert CUBE_VERTICES.shape == (8, 3) and CUBE_FACES.shape == (12, 3)
    np.testing.assert_allclose(np.ptp(CUBE_VERTICES, axis=0), 1.0)
    edges = {}
    for f in CUBE_FACES:  # closed, consistently wound: every directed edge appears once
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            edges[(a, b)] = edges.get((a, b), 0) + 1
    assert all(n == 1 for n in edges.values()) and all((b, a) in edges for a, b in edges)
    # outward normals
    for f in CUBE_FACES:
        a, b, c = CUBE_VERTICES[f]
        assert np.dot(np.cross(b - a, c - a), (a + b + c) / 3) > 0


def test_depth_points_match_the_camera_reference():
    rng = np.random.default_rng(0)
    cam = INDY7.camera
    depth = rng.uniform(0.5, 2.0, (cam.height_px, cam.width_px)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    frame = fill_depth_frame(M.DepthFrame(), depth, cam, seq=1)
    pts = depth_points(frame, stride=1, max_points=10**9)
    decoded = M.depth_image(frame)  # mm quantised, as on the bus
    ref = depth_to_points(decoded, cam)
    np.testing.assert_allclose(pts, ref, atol=1e-4)
    sub = depth_points(frame, stride=4, max_points=10**9)
    mask = decoded[::4, ::4] > 0
    assert len(sub) == mask.sum()
    assert len(depth_points(frame, stride=4, max_points=500)) == 500
    high = depth_points(frame, stride=1, max_points=10**9, min_z_m=0.3)
    assert len(high) == (ref[:, 2] > 0.3).sum() and high[:, 2].min() > 0.3


def test_depth_points_reject_bad_frames():
    frame = fill_depth_frame(M.DepthFrame(), np.ones((240, 424), np.float32), INDY7.camera, seq=1)
    frame.fx = float("nan")
    with pytest.raises(M.DecodeError):
        depth_points(frame)
    frame = fill_depth_frame(M.DepthFrame(), np.ones((240, 424), np.float32), INDY7.camera, seq=1)
    frame.data = frame.data[:10]
    with pytest.raises(M.DecodeError):
        depth_points(frame)


def test_tool_box_pose_on_the_tcp_frame():
    q = np.array(INDY7.q_home_rad)
    T = tcp_pose(q)
    centre, wxyz = tool_box_pose(q, Tool(size=(0.1, 0.1, 0.1), offset=(0.0, 0.0, 0.05)))
    # home pose: tool z points down, so a +5 cm offset along tool z is 5 cm below the TCP
    np.testing.assert_allclose(T[:3, 3], [0.350, -0.1865, 0.5215], atol=1e-4)
    np.testing.assert_allclose(centre, T[:3, 3] + [0, 0, -0.05], atol=1e-6)
    assert abs(np.linalg.norm(wxyz) - 1) < 1e-9


def test_goal_orientation_round_trip():
    for rpy in ([math.pi, 0, 0], [0.1, -0.3, 1.2], [math.pi, 0.2, -0.5]):
        back = goal_rpy(goal_wxyz(rpy))
        from cobotguard.geometry import rpy_to_matrix

        np.testing.assert_allclose(rpy_to_matrix(back), rpy_to_matrix(rpy), atol=1e-9)


def test_obstacles_from_status():
    st = {"obstacles": [{"shape": "box", "size": [0.1, 0.2, 0.3], "position": [0.5, 0, 0.15],
                         "velocity": [0, 0, 0], "yaw": 0.0}]}
    obs = obstacles_from_status(st)
    assert len(obs) == 1 and obs[0].shape == "box"
    assert obstacles_from_status(None) == () and obstacles_from_status({"obstacles": [{"shape": "x"}]}) == ()
    # between status polls a moving obstacle is drawn where it is now: moved on by velocity x age
    st["obstacles"][0]["velocity"] = [0.0, -0.4, 0.0]
    moved = obstacles_from_status(st, age_s=0.25)[0]
    np.testing.assert_allclose(moved.position, [0.5, -0.1, 0.15], atol=1e-12)
    assert moved.velocity == (0.0, -0.4, 0.0) and moved.size == (0.1, 0.2, 0.3)
    assert obstacles_from_status(st, age_s=0.0)[0].position == (0.5, 0.0, 0.15)
    # one moved on past the range an obstacle may have is dropped; the others are still drawn (it raised,
    # and every later frame of the view failed)
    from cobotguard.scenario import OBSTACLE_POSITION_MAX_M

    st["obstacles"].append({"shape": "cylinder", "size": [0.05, 0.3], "position": [0.4, 0.3, 0.15]})
    age_s = (OBSTACLE_POSITION_MAX_M + 0.1) / 0.4
    assert [ob.shape for ob in obstacles_from_status(st, age_s=age_s)] == ["cylinder"]
    # an answer older than max_age_s (the sim stopped answering): nothing is drawn from it
    assert len(obstacles_from_status(st, age_s=2.9, max_age_s=3.0)) == 2
    assert obstacles_from_status(st, age_s=3.1, max_age_s=3.0) == ()


# ------------------------------------------------------------------ latency
class _H:
    def __init__(self, stamp_ns, origin_ns):
        self.stamp_ns, self.origin_stamp_ns, self.seq = stamp_ns, origin_ns, 0


def test_percentiles_by_hand():
    p50, p99 = percentiles_ms([i * 1_000_000 for i in range(1, 101)])  # 1..100 ms
    assert p50 == pytest.approx(50.5) and p99 == pytest.approx(99.01)


def test_latency_stage_and_end_to_end():
    tr = LatencyTracker(window_s=10.0)
    t0 = 1_000_000_000_000
    for i in range(50):  # a joint command computed 2 ms after its joint state, seen 3 ms after that
        origin = t0 + i * 20_000_000
        tr.record("joint_command", _H(origin + 2_000_000, origin), origin + 5_000_000)
        tr.record("joint_state", _H(origin, origin), origin + 1_000_000)
    s = tr.summary(t0 + 49 * 20_000_000 + 5_000_000)
    jc, js = s["joint_command"], s["joint_state"]
    assert jc.stage_p50_ms == pytest.approx(2.0) and jc.e2e_p99_ms == pytest.approx(5.0)
    assert js.stage_p50_ms is None and js.e2e_p50_ms == pytest.approx(1.0)
    assert 45 < jc.rate_hz < 55 and jc.count == 50
    assert "voxels" not in s
    # the window forgets old samples
    assert tr.summary(t0 + 100 * 10**9) == {}
    md = latency_markdown(s)
    assert "joint command (ik)" in md and "2.0 / 2.0" in md and "5.0 / 5.0" in md


def test_latency_origin_zero_falls_back_to_stamp():
    tr = LatencyTracker()
    tr.record("critic", _H(10_000_000, 0), 13_000_000)
    s = tr.summary(13_000_000)["critic"]
    assert s.stage_p50_ms == 0.0 and s.e2e_p50_ms == pytest.approx(3.0)


def test_format_ms():
    assert format_ms(None) == "–" and format_ms(0.042) == "0.04" and format_ms(12.34) == "12.3"
    assert format_ms(250.4) == "250"


# ------------------------------------------------------------------ critic history
def test_critic_threshold_is_the_ik_switch_threshold():
    from cobotguard.control.pipeline import PipelineConfig

    assert CRITIC_THRESHOLD == PipelineConfig().arbiter.critic_threshold == 0.65


def test_critic_history_window_and_threshold():
    h = CriticHistory(window_s=10.0, max_points=5)
    x, body, tool, thr = h.uplot_data(now_s=100.0)
    assert x.tolist() == [-10.0, 0.0] and np.isnan(body).all() and thr.tolist() == [CRITIC_THRESHOLD] * 2
    for i in range(8):
        h.append(90.0 + i, 0.1 * i, 0.05 * i)
    h.append(80.0, 1.0, 1.0)  # out of order: ignored
    assert len(h) == 5 and h.latest() == pytest.approx((0.7, 0.35))
    x, body, tool, thr = h.uplot_data(now_s=100.0)
    assert x.tolist() == [-7.0, -6.0, -5.0, -4.0, -3.0]
    assert body.tolist() == pytest.approx([0.3, 0.4, 0.5, 0.6, 0.7]) and (thr == CRITIC_THRESHOLD).all()
    x, *_ = h.uplot_data(now_s=106.5)  # samples older than the window are dropped
    assert x.tolist() == [-9.5]


# ------------------------------------------------------------------ commands
def test_goal_command_json_and_validation():
    out = C.goal_command([0.5, 0.1 + 0.2, 0.3], [math.pi, -0.0, 0.0])
    assert out.attr == "goal"
    assert out.obj == {"position": [0.5, 0.3, 0.3], "rpy": [3.1416, 0.0, 0.0]}
    with pytest.raises(CommandError, match="outside the workspace"):
        C.goal_command([1.5, 0.0, 0.3], [math.pi, 0, 0])
    with pytest.raises(CommandError, match="non-finite"):
        C.goal_command([0.5, float("nan"), 0.3], [0, 0, 0])


def test_mode_tool_stop_commands():
    assert C.mode_command("Protective").obj == {"mode": "protective"}
    with pytest.raises(CommandError, match="unknown mode"):
        C.mode_command("warp")
    t = C.tool_command([0.08, 0.14, 0.1], [0, 0, 0.05])
    assert t.attr == "tool" and t.obj == {"size": [0.08, 0.14, 0.1], "offset": [0.0, 0.0, 0.05]}
    with pytest.raises(CommandError, match="size"):
        C.tool_command([0.0, 0.1, 0.1], [0, 0, 0])
    with pytest.raises(CommandError, match="trained range"):
        C.tool_command([0.1, 0.14, 0.1], [0, 0, 0.5])
    assert C.stop_command().payload == b"{}" and C.stop_command().attr == "stop"


@pytest.mark.parametrize("name", list_scenarios())
def test_scenario_command_for_every_packaged_scenario(name):
    from cobotguard.scenario import parse_scenario

    out = C.scenario_command(name)
    assert out.attr == "scenario" and parse_scenario(json.loads(out.payload)).name == out.obj["name"]


def test_scenario_and_obstacle_commands():
    with pytest.raises(CommandError, match="no such scenario"):
        C.scenario_command("nope_not_a_scenario")
    current = [{"shape": "cylinder", "size": [0.05, 0.4], "position": [0.5, 0.2, 0.2],
                "velocity": [0, 0, 0], "yaw": 0.0}]
    out = C.add_obstacle_command(current, "box", [0.1, 0.1, 0.3], [0.5, -0.2, 0.15])
    obs = out.obj["obstacles"]
    assert out.attr == "scenario" and len(obs) == 2 and obs[1] == {"shape": "box", "size": [0.1, 0.1, 0.3],
                                                                    "position": [0.5, -0.2, 0.15]}
    cyl = C.add_obstacle_command([], "cylinder", [0.05, 0.4, 99.0], [0.5, 0.0, 0.2])
    assert cyl.obj["obstacles"][0]["size"] == [0.05, 0.4]
    with pytest.raises(CommandError, match="obstacles"):
        C.add_obstacle_command([], "box", [-0.1, 0.1, 0.1], [0.5, 0, 0.1])
    assert C.clear_obstacles_command().obj == {"obstacles": []}


# ------------------------------------------------------------------ panels
def test_event_log_alerts_on_rejections():
    log = EventLog(maxlen=3)
    assert "No rejected" in log.alert_html()
    log.add_event({"service": "ik", "level": "info", "kind": "goal", "message": "goal accepted", "stamp_ns": 1})
    assert log.alert is None
    log.add_event({"service": "ik", "level": "error", "kind": "rejected_command",
                   "message": "goal: unreachable (best error 0.2 m)", "stamp_ns": 2, "key": "x/cmd/goal"})
    assert "REJECTED" in log.alert_html() and "rejected by ik: goal: unreachable" in log.alert_html()
    log.refuse("goal: position x=1.500 m is outside the workspace")
    assert "REJECTED" in log.alert_html() and "not sent: goal: position x=1.500" in log.alert_html()
    # an error that is not a refused command (a stale depth frame) is an ERROR, not a rejection
    log.add_event({"service": "perception", "level": "error", "kind": "stale_depth",
                   "message": "depth frame rejected: 140 ms old", "stamp_ns": 3})
    assert "ERROR" in log.alert_html() and "REJECTED" not in log.alert_html()
    assert "stale_depth by perception" in log.alert_html()
    log.add_event({"service": "ik", "level": "info", "kind": "goal", "message": "goal accepted: {}", "stamp_ns": 4})
    assert log.alert.level == "info"  # an accepted goal replaces a stale rejection
    assert len(log.events()) == 3
    assert "goal accepted" in log.markdown()
    log.add_event("not a dict")  # ignored


def test_health_and_state_markdown():
    md = health_html({"router": True, "sim": True, "ik": False, "recorder": True})
    assert "router: up" in md and "ik: lost" in md and "perception: not started" in md and "recorder: up" in md
    assert "indy7_bridge" not in md and "fake_indy7" not in md  # the sim's system: no real-arm chips
    fake = health_html({"router": True, "fake_indy7": True, "indy7_bridge": True})
    assert "fake_indy7: up" in fake and "sim:" not in fake and "realsense_bridge" not in fake
    real = health_html({"router": True, "indy7_bridge": False})
    assert "indy7_bridge: lost" in real and "realsense_bridge: not started" in real and "sim:" not in real
    log = EventLog()
    log.refuse("<script>")
    assert "<script>" not in log.alert_html()  # event text is escaped, never HTML
    st = state_markdown("policy", {"mode": "protective", "stopped": True, "goal": {"position": [0.5, 0.1, 0.3]},
                                   "tool": {"size": [0.08, 0.14, 0.1]}}, (0.9, 0.2))
    assert "RL policy" in st and "Protective" in st and "STOPPED" in st and "0.500" in st and "8 × 14 × 10" in st
    assert "body 0.90" in st
    assert "no joint command" in state_markdown(None, None, None)


# ------------------------------------------------------------------ service config (no server started)
def test_dashboard_config_defaults_and_validation():
    from cobotguard_services.dashboard.main import DashboardConfig

    cfg = DashboardConfig()
    assert (cfg.host, cfg.port) == ("127.0.0.1", 8080) and 0 < cfg.render_hz <= 15
    for bad in ({"render_hz": 30.0}, {"render_hz": 0.0}, {"port": 0}, {"voxel_threshold": 0}, {"depth_stride": 0}):
        with pytest.raises(ValueError):
            DashboardConfig(**bad)


def test_dashboard_cli_help():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "cobotguard.cli", "dashboard", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and "--render-hz" in out.stdout and "--port" in out.stdout


def test_recorder_controls_and_panel():
    from cobotguard.dashboard.commands import recorder_start_command, recorder_stop_command
    from cobotguard.dashboard.panels import recorder_markdown
    from cobotguard.interface.commands import CommandError

    assert recorder_start_command("run42").obj == {"name": "run42"}
    assert recorder_start_command("  ").payload == b"{}"
    assert recorder_stop_command().attr == "recorder_stop"
    with pytest.raises(CommandError):
        recorder_start_command("../etc/passwd")
    assert "not running" in recorder_markdown(None, False)
    text = recorder_markdown({"ok": True, "recording": True, "path": "/r/run42.mcap", "messages": 12,
                              "bytes": 2_000_000, "started_ns": 1}, True)
    assert "recording" in text and "run42.mcap" in text and "12 messages" in text and "2.0 MB" in text
    assert "refused" in recorder_markdown({"ok": False, "recording": False, "error": "already recording"}, True)


def test_state_panel_names_the_registry_controller():
    from cobotguard.dashboard.panels import state_markdown

    md = state_markdown("ik", {"mode": "engage"}, None, None, "nominal")
    assert "IK (nominal" in md and "**Pipeline:** nominal — differential IK" in md
    assert "Pipeline" not in state_markdown("ik", None, None, None, "not-registered")
    md = state_markdown("policy", {"mode": "protective"}, (0.9, 0.2), None, "ours")
    assert "RL policy" in md and "**Pipeline:** ours — P3O policy + safety critic switch (Eq. 3)" in md
    assert "policy or critic stale" in state_markdown("hold", None, None, None, "ours")


def test_tool_sliders_span_the_trained_range():
    """The default tool lies inside the sliders, and the sliders' corners reach the range's extremes."""
    from cobotguard.interface.commands import Tool, tool_range_error

    size, offset = C.tool_slider_ranges()
    t = Tool()
    assert all(lo <= v <= hi for (lo, hi), v in zip(size, t.size))
    assert all(lo <= v <= hi for (lo, hi), v in zip(offset, t.offset))
    from cobotguard.robot.table import INDY7

    g_lo, g_hi = INDY7.gripper.bounds_m()
    smallest = [lo for lo, _ in size]
    centre = [(a + b) / 2 for a, b in zip(g_lo, g_hi)]
    assert all(lo <= c <= hi for (lo, hi), c in zip(offset, centre))
    assert tool_range_error(smallest, centre) is None  # the gripper's own box is accepted
    assert tool_range_error([hi + 0.01 for _, hi in size], centre) is not None


def test_toasts_for_a_repeated_error_are_throttled_and_counted():
    """A stale-frame rejection per frame pops up once, then at most once per 10 s with the count held back;
    another kind or service pops up at once."""
    t = ToastThrottle(min_interval_s=10.0)
    ev = {"service": "perception", "level": "error", "kind": "stale_depth", "message": "depth frame rejected"}
    assert t.admit(ev, 0.0) == ("Error from perception: stale_depth", "depth frame rejected")
    assert [t.admit(ev, s) for s in (1.0, 2.0, 9.9)] == [None, None, None]
    assert t.admit({**ev, "kind": "bad_frame"}, 3.0) is not None  # another kind
    assert t.admit({**ev, "service": "ik"}, 3.0) == ("Error from ik: stale_depth", "depth frame rejected")
    cmd = {"service": "ik", "level": "error", "kind": "rejected_command", "message": "goal: unreachable"}
    assert t.admit(cmd, 3.0) == ("Rejected by ik", "goal: unreachable")  # a refused command
    title, body = t.admit(ev, 12.0)
    assert body == "depth frame rejected (3 more like it in the last 12 s)"
    assert t.admit(ev, 13.0) is None
    assert t.admit(ev, 22.5)[1] == "depth frame rejected (1 more like it in the last 10 s)"


def test_render_loop_slows_down_while_no_browser_is_connected():
    """At render_hz with a browser connected, at idle_render_hz without one, and back to the full rate as soon
    as one connects (the loop looks every 0.2 s)."""
    import threading
    import time
    from types import SimpleNamespace

    from cobotguard_services.dashboard.main import DashboardConfig
    from cobotguard_services.dashboard.view import DashboardView

    clients: dict = {}
    frames: list[float] = []
    me = SimpleNamespace(cfg=DashboardConfig(render_hz=10.0, idle_render_hz=1.0),
                         server=SimpleNamespace(get_clients=lambda: dict(clients)),
                         render_once=lambda now_ns: frames.append(time.monotonic()))
    stop = threading.Event()
    worker = threading.Thread(target=DashboardView.render_loop, args=(me, stop), daemon=True)
    worker.start()
    time.sleep(2.05)
    idle = len(frames)
    clients[1] = object()  # a browser connects
    t_join = time.monotonic()
    time.sleep(1.5)
    stop.set()
    worker.join(timeout=2)
    assert not worker.is_alive()
    assert 2 <= idle <= 4  # ~1 Hz (a frame at once, then at 1 s and 2 s)
    watched = [t for t in frames if t > t_join]
    assert watched and watched[0] - t_join <= 0.3  # the full rate within 0.2 s of the connection
    assert 12 <= len(watched) <= 17  # ~10 Hz for 1.5 s
    with pytest.raises(ValueError, match="idle_render_hz"):
        DashboardConfig(render_hz=5.0, idle_render_hz=6.0)
