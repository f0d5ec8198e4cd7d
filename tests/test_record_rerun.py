"""rerun: the geometry against a second implementation, and the .rrd files loaded back by rerun's own CLI
(``rerun rrd verify`` / ``rerun rrd print``, shipped in rerun-sdk); rerun's MCAP loader on our recording."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from cobotguard.interface import messages as M
from cobotguard.interface.keys import Keys
from cobotguard.record.rerun_log import depth_points, make_logger, mcap_to_rrd, voxel_centres
from cobotguard.record.writer import McapRecorder, RecorderConfig
from cobotguard.robot.table import INDY7
from cobotguard.sim.camera import depth_to_points, fill_depth_frame

K = Keys("indy7")
RERUN = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def _entities(rrd: Path) -> set[str]:
    out = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    out = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return set(re.findall(r" - (/\S+) - ", out.stdout))


def _samples(n: int = 5) -> list[tuple[str, bytes]]:
    cam = INDY7.camera
    depth = np.zeros((cam.height_px, cam.width_px))
    depth[100:140, 200:260] = 1.2
    out = []
    for i in range(n):
        js = M.JointState()
        js.q_rad.extend([0.1 * i, -0.3, 1.2, 0.0, 1.0, 0.0])
        out.append((K.joint_state, M.stamp(js, i).SerializeToString()))
        out.append((K.depth, fill_depth_frame(M.DepthFrame(), depth, cam, i).SerializeToString()))
        g = M.VoxelGrid(voxel_m=0.05, data=bytes([255, 0, 0, 0, 0, 0, 0, 130]))
        g.dims.extend([2, 2, 2])
        g.origin_m.extend([0.3, -0.1, 0.0])
        out.append((K.voxels, M.stamp(g, i).SerializeToString()))
        c = M.Critic(body=0.1 * i, tool=0.05)
        out.append((K.critic, M.stamp(c, i, origin_stamp_ns=time.time_ns() - 3_000_000).SerializeToString()))
    out.append((K.events, json.dumps({"service": "ik", "level": "error", "kind": "x", "message": "m",
                                      "stamp_ns": 1}).encode()))
    return out


def test_depth_points_match_the_sim_reference():
    cam = INDY7.camera
    rng = np.random.default_rng(0)
    depth = np.where(rng.random((cam.height_px, cam.width_px)) < 0.3, 0.0, rng.uniform(0.4, 2.5, (cam.height_px,
                                                                                                    cam.width_px)))
    frame = fill_depth_frame(M.DepthFrame(), depth, cam, 1)
    ours = depth_points(frame, stride=1)
    ref = depth_to_points(M.depth_image(frame), cam)  # the sim's numpy reference on the same quantised depth
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def test_voxel_centres_hand_computed():
    g = M.VoxelGrid(voxel_m=0.1, data=bytes([255, 0, 0, 0, 0, 0, 0, 127]))
    g.dims.extend([2, 2, 2])
    g.origin_m.extend([1.0, 0.0, 0.0])
    np.testing.assert_allclose(voxel_centres(g, 128), [[1.05, 0.05, 0.05]])
    np.testing.assert_allclose(voxel_centres(g, 100), [[1.05, 0.05, 0.05], [1.15, 0.15, 0.15]])


def test_logger_rrd_loads_in_rerun(tmp_path):
    rrd = tmp_path / "live.rrd"
    rec = rr.RecordingStream("cobotguard-test")
    rec.save(str(rrd))
    lg = make_logger(rec)
    t0 = time.time_ns()
    for i, (key, payload) in enumerate(_samples()):
        assert lg.log(key, payload, t0 + i * 1_000_000), key
    assert not lg.log(K.joint_state, b"\xff\xff", t0)  # undecodable: skipped, not raised
    rec.flush()
    rec.disconnect()
    ents = _entities(rrd)
    expected = {"/world/robot/tcp", "/world/robot/link3", "/world/robot/skeleton", "/world/depth", "/world/voxels",
                "/critic/body", "/critic/tool", "/latency/perception/critic/from_origin_ms",
                "/latency/state/joints/transit_ms", "/joints/q/0", "/events"}
    assert expected <= ents, expected - ents


@pytest.fixture()
def recording(tmp_path) -> Path:
    rec = McapRecorder(RecorderConfig(out_dir=tmp_path, chunk_bytes=64 * 1024))
    t0 = time.time_ns()
    for i, (key, payload) in enumerate(_samples(20)):
        rec.write(key, payload, t0 + i * 5_000_000)
    path = rec.path
    rec.close()
    return path


def test_mcap_to_rrd(recording, tmp_path):
    rrd = tmp_path / "conv.rrd"
    assert mcap_to_rrd([recording], rrd) == 81
    assert {"/world/robot/tcp", "/world/depth", "/critic/body"} <= _entities(rrd)


def test_rerun_own_mcap_loader_reads_our_recording(recording, tmp_path):
    rrd = tmp_path / "native.rrd"
    out = subprocess.run([RERUN, "mcap", "convert", str(recording), "-o", str(rrd)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    ents = _entities(rrd)
    # its protobuf decoder turns every channel into an entity named after the key
    assert any(e.startswith("/cobotguard/indy7/state/joints") for e in ents), ents
    assert any(e.startswith("/cobotguard/indy7/perception/critic") for e in ents), ents


def test_rerun_cli_live_to_rrd(bus, session, tmp_path):
    from cobotguard.bus import stream_publisher

    rrd = tmp_path / "cli.rrd"
    pub = stream_publisher(session, K.joint_state)
    stop = threading.Event()
    js = [p for k, p in _samples(10) if k == K.joint_state]

    def publish():  # from before the CLI starts until it is done: its start-up time does not matter
        i = 0
        while not stop.is_set():
            pub.put(js[i % len(js)])
            i += 1
            time.sleep(0.02)

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        out = subprocess.run([sys.executable, "-m", "cobotguard.cli", "rerun", "--rrd", str(rrd), "--seconds", "3"],
                             env=bus.env, capture_output=True, text=True, timeout=60)
    finally:
        stop.set()
        t.join()
        pub.undeclare()
    assert out.returncode == 0, out.stdout + out.stderr
    assert int(out.stdout.split()[0]) > 20, out.stdout
    assert "/world/robot/tcp" in _entities(rrd)
