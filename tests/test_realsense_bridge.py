"""The RealSense bridge: its core with scripted frames (conversion, refusals, timeouts, restarts), the camera
extrinsics file, the frame sources (files, pacing, pyrealsense2 without a camera), and the service over a real
router: recorded frames published on sensor/depth, voxelized by perception's frame code as the sim's own are."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from cobotguard.hardware.depth_sources import (
    RecordedSource,
    SyntheticSource,
    load_frames,
    save_npz,
    sim_frames,
    synthetic_frames,
)
from cobotguard.hardware.extrinsics import CameraExtrinsics, ExtrinsicsError
from cobotguard.hardware.realsense import DepthBridge, RealSenseConfig, SourceError
from cobotguard.interface import messages
from cobotguard.robot.table import INDY7
from conftest import wait_alive, wait_until

CALIBRATED = CameraExtrinsics((0.6, -1.1, 0.8), (0.5, -0.8, -0.2, 0.1) / np.linalg.norm([0.5, -0.8, -0.2, 0.1]),
                              "calibrate-camera", 0.0021, "2025-05-01T12:00:00+00:00")


# ------------------------------------------------------------------ the core, scripted frames
class Scripted:
    """A FrameSource that answers each read with the next scripted item (a RawDepth, None, or an exception)."""

    def __init__(self, reads=(), start_failures: int = 0):
        self.reads, self.start_failures = list(reads), start_failures
        self.calls: list[str] = []

    def describe(self) -> str:
        return "scripted"

    def start(self):
        self.calls.append("start")
        if self.start_failures:
            self.start_failures -= 1
            raise SourceError("no RealSense camera attached")

    def read(self, timeout_s):
        item = self.reads.pop(0) if self.reads else None
        if isinstance(item, Exception):
            raise item
        return item

    def stop(self):
        self.calls.append("stop")


def _bridge(reads=(), start_failures=0, **cfg):
    cfg = RealSenseConfig(**{"extrinsics_from_table": True, **cfg})
    src = Scripted(reads, start_failures)
    return DepthBridge(cfg, src, CALIBRATED, now_s=0.0), src


def _errors(out, level="error"):
    return [k for lv, k, _ in out.events if lv == level]


FRAMES, DEPTHS_M = synthetic_frames(424, 240, n=4)


def test_a_frame_becomes_a_depth_frame_exactly_with_its_intrinsics_and_the_calibrated_pose():
    from cobotguard.perception.frame import CameraFrame
    from cobotguard.perception.reference import points

    core, _ = _bridge([replace(f, timestamp_ms=1000.0 + i, timestamp_domain="global_time")
                       for i, f in enumerate(FRAMES)])
    for i, (raw, depth_m) in enumerate(zip(FRAMES, DEPTHS_M)):
        now_ns = int(1.0002e9) + i * 1_000_000  # 0.2 ms after each capture
        out = core.tick(0.1 * i, now_ns=now_ns)
        assert out.frame is not None and out.events == ()
        msg = messages.decode_stream("depth", out.frame.SerializeToString())  # what every consumer runs
        assert msg.header.seq == i + 1 and msg.header.stamp_ns == now_ns
        assert msg.header.origin_stamp_ns == int((1000.0 + i) * 1e6)  # the capture time, host clock
        img = messages.depth_image(msg)
        assert np.array_equal(img, raw.image.astype(np.float32) * np.float32(0.001))  # no re-quantisation
        assert np.abs(img - depth_m).max() < 1e-6
        assert (msg.width, msg.height, msg.fx, msg.fy, msg.cx, msg.cy) == (424, 240, raw.fx, raw.fy, raw.ppx,
                                                                           raw.ppy)
        assert (msg.depth_scale_m, msg.min_range_m, msg.max_range_m) == (0.001, 0.3, 3.0)
        assert list(msg.p_base_cam_m) == list(CALIBRATED.p_base_cam_m)
        assert list(msg.q_base_cam_wxyz) == list(CALIBRATED.q_base_cam_wxyz)
    # perception's frame code path on it: the points are the calibrated pose applied to the pinhole rays
    frame = CameraFrame.from_message(msg)
    v, u = np.nonzero(DEPTHS_M[-1] > 0)
    z = DEPTHS_M[-1][v, u]
    p_cam = np.stack([(u - raw.ppx) / raw.fx * z, (v - raw.ppy) / raw.fy * z, z], axis=1)
    expected = p_cam @ CALIBRATED.R_base_cam().T + np.asarray(CALIBRATED.p_base_cam_m)
    assert np.abs(points(frame) - expected).max() < 1e-5
    assert core.status(1.0)["frames"] == 4 and core.status(1.0)["dropped"] == 0


BAD = [
    ("wrong size", dict(image=np.zeros((480, 640), np.uint16)), "depth_size"),
    ("disparity format", dict(format="disparity16"), "depth_format"),
    ("float image", dict(image=np.zeros((240, 424), np.float32)), "depth_format"),
    ("zero scale", dict(depth_scale_m=0.0), "depth_scale"),
    ("NaN scale", dict(depth_scale_m=float("nan")), "depth_scale"),
    ("negative scale", dict(depth_scale_m=-0.001), "depth_scale"),
    ("NaN fx", dict(fx=float("nan")), "depth_intrinsics"),
    ("infinite ppy", dict(ppy=float("inf")), "depth_intrinsics"),
    ("zero fy", dict(fy=0.0), "depth_intrinsics"),
    ("principal point outside", dict(ppx=500.0), "depth_intrinsics"),
    ("distortion", dict(coeffs=(0.1, 0.0, 0.0, 0.0, 0.0)), "depth_intrinsics"),
    ("NaN distortion", dict(coeffs=(float("nan"),) * 5), "depth_intrinsics"),
    ("fisheye model", dict(model="kannala_brandt4"), "depth_intrinsics"),
    ("stale capture", dict(timestamp_ms=0.5e3, timestamp_domain="system_time"), "depth_stale"),
]


@pytest.mark.parametrize("change,kind", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_a_bad_frame_is_refused_with_one_event_and_never_published(change, kind):
    good = FRAMES[0]
    bad = replace(good, **change)
    core, _ = _bridge([bad, replace(bad, frame_number=2), replace(good, frame_number=3),
                       replace(bad, frame_number=4)])
    now_ns = int(2e9)  # 1.5 s after the stale capture
    out = core.tick(0.0, now_ns=now_ns)
    assert out.frame is None and _errors(out) == [kind]
    assert "not published" in out.events[0][2]
    out = core.tick(0.1, now_ns=now_ns)
    assert out.frame is None and out.events == ()  # the same fault again: counted, not re-reported
    assert core.tick(0.2, now_ns=now_ns).frame is not None
    out = core.tick(0.3, now_ns=now_ns)  # after a good frame, a bad one is reported again
    assert out.frame is None and _errors(out) == [kind]
    st = core.status(0.3)
    assert st["dropped"] == 3 and st["frames"] == 1 and st["last_error"]


def test_a_repeated_frame_is_never_published_twice():
    core, _ = _bridge([FRAMES[0], FRAMES[0], replace(FRAMES[1], frame_number=1), FRAMES[1]])
    assert core.tick(0.0).frame is not None
    out = core.tick(0.1)
    assert out.frame is None and _errors(out) == ["depth_stale"] and "repeated" in out.events[0][2]
    assert core.tick(0.2).frame is None
    assert core.tick(0.3).frame is not None and core.seq == 2


def test_no_frame_is_one_timeout_event_then_a_restart_then_recovery():
    core, src = _bridge([FRAMES[0]] + [None] * 8 + [FRAMES[1]])
    assert core.tick(0.0).frame is not None and src.calls == ["start"]
    seen = []
    for t in (0.5, 1.0, 1.2, 1.5, 2.0, 2.9):  # frame_timeout_s 1.0: one event, whatever the ticks
        out = core.tick(t)
        assert out.frame is None
        seen += _errors(out)
    assert seen == ["camera_timeout"] and core.state == "waiting"
    out = core.tick(3.1)  # restart_after_s 3.0: the pipeline is restarted
    assert _errors(out) == ["camera_lost"] and src.calls == ["start", "stop"] and core.state == "restarting"
    out = core.tick(3.2)  # back-off 0.5 s: not yet
    assert src.calls == ["start", "stop"] and 0 < out.idle_s <= 0.1 and out.events == ()
    out = core.tick(3.7)
    assert src.calls == ["start", "stop", "start"] and out.frame is None and out.events == ()
    out = core.tick(3.8)
    assert out.frame is not None and _errors(out, "info") == ["camera_recovered"] and core.state == "streaming"
    st = core.status(3.8)
    assert (st["timeouts"], st["lost"], st["restarts"], st["frames"]) == (1, 1, 1, 2)


def test_a_lost_device_is_restarted_with_back_off_and_reported_once():
    core, src = _bridge([FRAMES[0], SourceError("device disconnected"), FRAMES[1]], start_failures=0)
    assert core.tick(0.0).frame is not None
    out = core.tick(0.1)
    assert _errors(out) == ["camera_lost"] and "device disconnected" in out.events[0][2]
    src.start_failures = 3  # unplugged: every start fails for a while
    starts, errors, out = [], [], None
    for k in range(1, 400):
        t = 0.1 + 0.025 * k
        n = len(src.calls)
        out = core.tick(t)
        errors += _errors(out)
        if len(src.calls) > n:
            starts.append(t)
        if out.frame is not None:
            break
    # back-off 0.5 s after the loss, doubling per failed start (cap 5 s); the 4th start works
    assert np.allclose(starts, [0.6, 1.6, 3.6, 7.6], atol=0.03) and src.calls.count("start") == 5
    assert errors == ["camera_timeout"] and _errors(out, "info") == ["camera_recovered"]  # not one per retry
    assert core.counts["start_failures"] == 3 and core.backoff_s == core.cfg.restart_backoff_s


def test_a_start_failure_is_reported_once_and_retried():
    core, src = _bridge([FRAMES[0]], start_failures=2)
    out = core.tick(0.0)
    assert _errors(out) == ["camera_lost"] and "no RealSense camera attached" in out.events[0][2]
    assert core.tick(0.6).events == () and core.tick(1.7).frame is not None
    assert src.calls == ["start", "start", "start"]


def test_another_camera_on_the_bus_blocks_publishing():
    core, _ = _bridge(FRAMES)
    out = core.tick(0.0, other_camera="sim")
    assert out.frame is None and _errors(out) == ["other_camera"] and core.state == "blocked"
    assert core.tick(0.1, other_camera="sim").events == ()
    out = core.tick(0.2)
    assert out.frame is not None and _errors(out, "info") == ["other_camera"]


def test_config_is_validated():
    RealSenseConfig(width_px=1280, height_px=720, fps=30)
    with pytest.raises(ValueError, match="no 60 fps at 1280x720: it offers 6, 15, 30"):
        RealSenseConfig(width_px=1280, height_px=720, fps=60)
    with pytest.raises(ValueError, match="848x480 is not one of the D435 modes"):
        RealSenseConfig(width_px=848, height_px=480)
    for bad in (dict(fps=25), dict(min_range_m=3.0), dict(min_range_m=-0.1), dict(read_timeout_s=0),
                dict(frame_timeout_s=0.05), dict(restart_after_s=0.5), dict(restart_backoff_s=10.0),
                dict(max_frame_age_s=0)):
        with pytest.raises(ValueError):
            RealSenseConfig(**bad)
    assert RealSenseConfig().mode == "424x240@15"


def test_without_a_calibration_file_the_bridge_refuses_unless_told_to_use_the_table(tmp_path):
    with pytest.raises(ExtrinsicsError, match="calibrate-camera.*--extrinsics-from-table"):
        RealSenseConfig(extrinsics=tmp_path / "none.yaml").load_extrinsics()
    table = RealSenseConfig(extrinsics=tmp_path / "none.yaml", extrinsics_from_table=True).load_extrinsics()
    assert table.source == "table" and table.p_base_cam_m == INDY7.camera.position_m
    assert np.abs(table.R_base_cam() - INDY7.camera.R_base_cam()).max() < 1e-12


# ------------------------------------------------------------------ the extrinsics file
def test_extrinsics_round_trip_bit_for_bit(tmp_path):
    for name in ("cam.yaml", "cam.json"):
        path = CALIBRATED.save(tmp_path / name)
        assert CameraExtrinsics.load(path) == CALIBRATED
    text = (tmp_path / "cam.yaml").read_text()
    assert text.startswith("# cobotguard camera extrinsics") and "format: \"cobotguard/camera-extrinsics\"" in text
    T = CALIBRATED.T_base_cam()
    back = CameraExtrinsics.from_matrix(T, "manual", None, "")
    assert np.allclose(back.T_base_cam(), T, atol=1e-12) and back.source == "manual"
    assert CameraExtrinsics.from_matrix(T).created  # now, by default


def test_extrinsics_are_validated(tmp_path):
    good = CALIBRATED.to_dict()
    cases = {
        "unit quaternion": dict(good, q_base_cam_wxyz=[1, 1, 0, 0]),
        "non-finite": dict(good, p_base_cam_m=[0.1, float("nan"), 0.2]),
        "expected 3 numbers": dict(good, p_base_cam_m=[0.1, 0.2]),
        "expected 4 numbers": dict(good, q_base_cam_wxyz="identity"),
        "unknown field": dict(good, p_cam=[0, 0, 0]),
        "missing field": {k: v for k, v in good.items() if k != "q_base_cam_wxyz"},
        "format": dict(good, format="ros/tf"),
        "version": dict(good, version=2),
        "rms_m": dict(good, rms_m=-1.0),
        "source": dict(good, source=""),
    }
    for match, obj in cases.items():
        path = tmp_path / "bad.json"
        path.write_text(json.dumps(obj))
        with pytest.raises(ExtrinsicsError, match=match):
            CameraExtrinsics.load(path)
    (tmp_path / "bad.yaml").write_text("p_base_cam_m: [0, 0\n")
    with pytest.raises(ExtrinsicsError, match="bad.yaml: not valid YAML"):
        CameraExtrinsics.load(tmp_path / "bad.yaml")
    with pytest.raises(ExtrinsicsError, match="cannot read"):
        CameraExtrinsics.load(tmp_path / "missing.yaml")
    with pytest.raises(ExtrinsicsError, match="proper rotation"):
        CameraExtrinsics.from_matrix(np.diag([1.0, 1.0, -1.0, 1.0]))
    # by hand: four decimals, an unquoted timestamp (YAML reads a datetime), rms unknown
    (tmp_path / "hand.yaml").write_text("p_base_cam_m: [0.55, -1.15, 0.75]\nq_base_cam_wxyz: [0.5332, -0.8457, "
                                        "-0.0184, 0.0116]\nsource: manual\nrms_m: null\ncreated: 2025-05-01 12:00:00\n")
    hand = CameraExtrinsics.load(tmp_path / "hand.yaml")
    assert abs(np.linalg.norm(hand.q_base_cam_wxyz) - 1) < 1e-12 and hand.created.startswith("2025-05-01")


# ------------------------------------------------------------------ sources
def test_file_sources_round_trip_and_pace_without_bursts(tmp_path):
    path = save_npz(tmp_path / "f.npz", FRAMES)
    back = load_frames(path)
    assert len(back) == 4 and all(np.array_equal(a.image, b.image) for a, b in zip(FRAMES, back))
    assert (back[0].fx, back[0].ppy, back[0].depth_scale_m) == (FRAMES[0].fx, FRAMES[0].ppy, 0.001)
    clock = [0.0]
    src = RecordedSource(path, fps=10, loop=False, clock=lambda: clock[0],
                         sleep=lambda s: clock.__setitem__(0, clock[0] + s))
    src.start()
    got = [src.read(0.2) for _ in range(5)]
    assert [f.frame_number for f in got[:4]] == [1, 2, 3, 4] and got[4] is None
    assert clock[0] == pytest.approx(0.3 + 0.2)  # 10 Hz, then the end of the file
    with pytest.raises(SourceError, match="no such frame file"):
        load_frames(tmp_path / "nope.npz")
    with pytest.raises(SourceError, match="not '.png'"):
        (tmp_path / "x.png").write_bytes(b"")
        load_frames(tmp_path / "x.png")


def test_realsense_source_without_a_camera_says_so():
    pytest.importorskip("pyrealsense2")
    from cobotguard.hardware.depth_sources import RealSenseSource

    src = RealSenseSource(RealSenseConfig(extrinsics_from_table=True))
    with pytest.raises(SourceError, match="no RealSense camera attached"):
        src.start()
    src.stop()  # never raises
    with pytest.raises(SourceError, match="read before start"):
        src.read(0.1)


def _recording(tmp_path, n=3):
    """An MCAP of our recorder with the sim camera's own DepthFrames (table pose), and those messages."""
    from cobotguard.record.writer import McapRecorder, RecorderConfig
    from cobotguard.sim.camera import DepthCamera

    cam = DepthCamera.with_resolution(424, 240)
    raws = sim_frames(424, 240, n=n)
    msgs = [cam.to_message(r.image.astype(np.float64) * 0.001, i + 1) for i, r in enumerate(raws)]
    rec = McapRecorder(RecorderConfig(out_dir=tmp_path, name="depth"))
    for i, m in enumerate(msgs):
        rec.write("cobotguard/indy7/sensor/depth", m.SerializeToString(), time.time_ns() + i)
    rec.close()
    return rec.files[0], msgs


# ------------------------------------------------------------------ the service over a real router
def _events(session, keys):
    got: list[dict] = []
    sub = session.declare_subscriber(keys.events, lambda s: got.append(json.loads(s.payload.to_bytes())))
    return got, sub


def test_the_service_publishes_recorded_frames_that_perception_voxelizes_as_the_sims(bus, session, tmp_path):
    from cobotguard.bus import query_json
    from cobotguard.perception.frame import CameraFrame
    from cobotguard.perception.reference import voxelize

    path, sim_msgs = _recording(tmp_path)
    CameraExtrinsics.from_camera(INDY7.camera).save(tmp_path / "cam.yaml")
    frames: list = []
    sub = session.declare_subscriber(bus.keys.depth, lambda s: frames.append(s.payload.to_bytes()))
    bus.start("realsense_bridge", "--source-file", str(path), "--extrinsics", str(tmp_path / "cam.yaml"))
    try:
        wait_alive(session, bus.keys, ["realsense_bridge"])
        wait_until(lambda: len(frames) >= 12, 20, what="depth frames")
        t0, n0 = time.monotonic(), len(frames)
        time.sleep(1.0)
        rate = (len(frames) - n0) / (time.monotonic() - t0)
        msgs = [messages.decode_stream("depth", p) for p in frames]
        seqs = [m.header.seq for m in msgs]
        assert seqs == sorted(set(seqs)) and 8 <= rate <= 20  # 15 Hz, never a frame twice
        # what perception's intake keys on: origin stamps (the capture) strictly increasing, fresh at publishing
        origins = [m.header.origin_stamp_ns for m in msgs]
        assert all(b > a for a, b in zip(origins, origins[1:]))
        assert all(0 <= m.header.stamp_ns - m.header.origin_stamp_ns < 50e6 for m in msgs)
        for m in msgs[:3]:  # the recording's frames in turn, voxelized exactly as the sim's own messages
            sim = sim_msgs[(m.header.seq - 1) % len(sim_msgs)]
            assert m.data == sim.data
            assert np.array_equal(voxelize(CameraFrame.from_message(m)), voxelize(CameraFrame.from_message(sim)))
        st = query_json(session, bus.keys.camera_status)
        assert st["service"] == "realsense_bridge" and st["state"] == "streaming" and st["frames"] >= 12
        assert st["extrinsics"]["source"] == "table" and "not a live camera" in st["source"]
        # sent as the node starts, maybe before its route to this subscriber exists: its log line is certain
        assert "not_a_camera" in bus.log("realsense_bridge")
    finally:
        bus.stop("realsense_bridge")
        sub.undeclare()


class Stalling(SyntheticSource):
    """Synthetic frames at 15 Hz; none while ``stalled`` is set."""

    def __init__(self):
        super().__init__(FRAMES, 15)
        self.stalled = threading.Event()

    def read(self, timeout_s):
        if self.stalled.is_set():
            time.sleep(timeout_s)
            return None
        return super().read(timeout_s)


def test_the_service_reports_a_stall_once_publishes_nothing_meanwhile_and_yields_to_a_sim(bus, session):
    from cobotguard.bus import open_session
    from cobotguard_services.realsense_bridge.main import run

    cfg = RealSenseConfig(extrinsics_from_table=True, frame_timeout_s=0.5, restart_after_s=30.0)
    source, stop = Stalling(), threading.Event()
    frames: list = []
    sub = session.declare_subscriber(bus.keys.depth, lambda s: frames.append((time.monotonic(),
                                                                              s.payload.to_bytes())))
    events, esub = _events(session, bus.keys)
    t = threading.Thread(target=run, args=(cfg, bus.config(), stop, source), daemon=True)
    t.start()
    try:
        wait_until(lambda: len(frames) >= 5, 20, what="depth frames")
        source.stalled.set()
        t_stall = time.monotonic()
        wait_until(lambda: any(e["kind"] == "camera_timeout" for e in events), 5, what="camera_timeout")
        time.sleep(1.0)
        source.stalled.clear()
        t_back = time.monotonic()
        wait_until(lambda: any(e["kind"] == "camera_recovered" for e in events), 5, what="camera_recovered")
        mine = [e for e in events if e["service"] == "realsense_bridge"]
        assert [e["kind"] for e in mine if e["level"] == "error"] == ["camera_timeout"]
        assert not [f for f in frames if t_stall + 0.3 < f[0] < t_back]  # nothing while stalled
        sim = open_session(bus.config())  # a sim on the bus: its camera publishes sensor/depth too
        token = sim.liveliness().declare_token(bus.keys.alive_token("sim"))
        wait_until(lambda: any(e["kind"] == "other_camera" for e in events), 5, what="other_camera")
        n = len(frames)
        time.sleep(0.5)
        assert len(frames) <= n + 1  # at most one in flight
        token.undeclare()
        sim.close()
        wait_until(lambda: len(frames) > n + 3, 5, what="frames again once the sim is gone")
        seqs = [messages.decode_stream("depth", p).header.seq for _, p in frames]
        assert seqs == sorted(set(seqs))
    finally:
        stop.set()
        t.join(10)
        sub.undeclare()
        esub.undeclare()


def test_the_cli_refuses_to_start_without_extrinsics_and_validates_the_mode(tmp_path):
    run = [sys.executable, "-m", "cobotguard.cli", "realsense_bridge"]
    r = subprocess.run([*run, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "--extrinsics-from-table" in r.stdout and "--width-px" in r.stdout
    r = subprocess.run([*run, "--extrinsics", str(tmp_path / "none.yaml")], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path)
    assert r.returncode == 2 and "no camera extrinsics file" in r.stderr and "calibrate-camera" in r.stderr
    r = subprocess.run([*run, "--width-px", "1280", "--height-px", "720", "--fps", "90"], capture_output=True,
                       text=True, timeout=60)
    text = " ".join(r.stderr.replace("│", " ").split())  # tyro's box wraps the message
    assert r.returncode != 0 and "no 90 fps at 1280x720: it offers 6, 15, 30 fps" in text
    r = subprocess.run([sys.executable, "-m", "cobotguard.hardware.depth_sources", str(tmp_path / "sim.npz"),
                        "--frames", "1", "--width", "640", "--height", "480"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    (frame,) = load_frames(tmp_path / "sim.npz")
    assert frame.image.shape == (480, 640) and frame.image.max() > 0 and frame.depth_scale_m == 0.001


def test_the_bridge_runs_with_the_real_arm_only_and_its_compose_block_reaches_the_camera():
    import yaml
    from cobotguard import graph
    from cobotguard.launch import nodes_to_start

    assert "realsense_bridge" in [n.name for n in nodes_to_start(arm="real")[0]]
    assert "realsense_bridge" not in [n.name for n in nodes_to_start(arm="sim")[0]]
    s = yaml.safe_load(graph.compose_yaml())["services"]["realsense_bridge"]
    assert s["profiles"] == ["real"] and s["image"] == "cobotguard:bridge"
    assert "/dev/bus/usb:/dev/bus/usb" in s["volumes"] and s["device_cgroup_rules"] == ["c 189:* rmw"]
    assert "./calibration:/var/lib/cobotguard/calibration:ro" in s["volumes"]
