"""The perception service over a real router: sim + ik + perception as processes (``cobotguard <service>``), an
untrained model file in tmp (``save_model(PerceptionNet())``) until the trained one lands in models/.

- the four streams at the control rate, every header tracing back to a depth frame the sim published;
- a missing or corrupt model file: exit 2 with the reason, never alive;
- no depth (the sim without its camera): the critic is unknown and the ik holds instead of following the goal;
  the camera back: the arm moves again."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from cobotguard.bus import query_json
from cobotguard.interface import messages as M
from cobotguard.interface.keys import Keys
from cobotguard.perception import grid
from conftest import put_json, wait_alive, wait_until

torch = pytest.importorskip("torch")
pytest.importorskip("warp")
from cobotguard.learn.perception import PerceptionNet, save_model  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.serial]
STREAMS = ("critic", "latent", "occupancy", "voxels")
GOAL = {"position": [0.5, 0.25, 0.3]}


class Watch:
    """Every perception message (receive time, header, message), the depth frames' stamps, commands, events."""

    def __init__(self, session, keys):
        self.lock = threading.Lock()
        self.got: dict[str, list] = {name: [] for name in STREAMS}
        self.depth_stamps: set[int] = set()
        self.depth_rx: list[float] = []
        self.joint_rx: list[float] = []
        self.commands: list[tuple[float, str, np.ndarray]] = []
        self.events: list[dict] = []
        self.subs = [session.declare_subscriber(getattr(keys, n), self._on(n)) for n in STREAMS]
        self.subs.append(session.declare_subscriber(keys.depth, self._on_depth))
        self.subs.append(session.declare_subscriber(keys.joint_state, lambda s: self.joint_rx.append(time.monotonic())))
        self.subs.append(session.declare_subscriber(keys.joint_command, self._on_command))
        self.subs.append(session.declare_subscriber(keys.events, self._on_event))

    def _on(self, name):
        def cb(sample):
            msg = M.decode_stream(name, sample.payload.to_bytes())
            with self.lock:
                self.got[name].append((time.monotonic(), msg))

        return cb

    def _on_depth(self, sample):
        msg = M.decode(M.DepthFrame, sample.payload.to_bytes())
        with self.lock:
            self.depth_stamps.add(msg.header.origin_stamp_ns)
            self.depth_rx.append(time.monotonic())

    def _on_command(self, sample):
        c = M.decode(M.JointCommand, sample.payload.to_bytes())
        with self.lock:
            self.commands.append((time.monotonic(), c.controller, np.array(c.q_rad)))

    def _on_event(self, sample):
        with self.lock:
            self.events.append(json.loads(sample.payload.to_bytes()))

    def since(self, name: str, t: float) -> list:
        with self.lock:
            return [(r, m) for r, m in self.got[name] if r >= t]

    def close(self):
        for s in self.subs:
            s.undeclare()


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "perception.pt"
    save_model(path, PerceptionNet(), {"camera_stride": 1.5})  # the trainer's stride today: full frames here
    return path


@pytest.fixture(scope="module")
def system(bus, session, model_file):
    bus.start("sim")
    bus.start("ik")
    bus.start("perception", "--model", str(model_file))
    wait_alive(session, bus.keys, ["router", "sim", "ik", "perception"], timeout_s=90)
    w = Watch(session, bus.keys)
    yield w
    w.close()


def _rate(items) -> float:
    t = [r for r, _ in items]
    return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 else 0.0


def test_four_streams_at_the_control_rate_tracing_back_to_depth_frames(bus, session, system):
    wait_until(lambda: len(system.since("voxels", 0)) > 10, 30, what="perception grids")
    t0 = time.monotonic()
    time.sleep(4.0)
    got = {n: system.since(n, t0) for n in STREAMS}
    rates = {n: round(_rate(v), 1) for n, v in got.items()}
    with system.lock:
        joint_hz = _rate([(r, None) for r in system.joint_rx if r >= t0])
        frames = len([r for r in system.depth_rx if r >= t0])
    unknown = sum(m.unknown for _, m in got["critic"]) / max(1, len(got["critic"]))
    print(f"\n[perception service] rates {rates} Hz (joint state {joint_hz:.1f} Hz), {frames / 4:.1f} depth "
          f"frames/s, unknown critic {100 * unknown:.1f} % of ticks")
    # a tick per joint state (50 Hz; a loaded 2-core machine loses some of both)
    assert rates["critic"] >= 30 and rates["critic"] >= 0.7 * joint_hz, (rates, joint_hz)
    for n in ("latent", "occupancy", "voxels"):
        assert rates[n] >= 0.75 * rates["critic"], rates  # all four each tick while the critic is known
    assert unknown < 0.25, unknown
    with system.lock:
        depth = set(system.depth_stamps)
    for n, items in got.items():
        msgs = [m for _, m in items if not (n == "critic" and m.unknown)]
        origins = {m.header.origin_stamp_ns for m in msgs}
        assert origins <= depth, f"{n}: origins that are no depth frame's: {sorted(origins - depth)[:3]}"
        assert all(m.header.stamp_ns >= m.header.origin_stamp_ns for m in msgs)
        seqs = [m.header.seq for _, m in items]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    # a new origin per depth frame (15 Hz) under the 50 Hz of critics: each frame is used, none twice
    distinct = len({m.header.origin_stamp_ns for _, m in got["critic"] if not m.unknown})
    assert 0.7 * frames <= distinct <= frames + 2 and distinct < 0.5 * len(got["critic"]), (distinct, frames)
    cells = grid.decode_grid(got["voxels"][-1][1])
    assert (cells == grid.OCCUPIED).any() and (cells == grid.FREE).any()
    occ = M.voxel_array(got["occupancy"][-1][1])
    assert occ.shape == (12, 20, 12)
    assert len(got["latent"][-1][1].values) == 128
    st = query_json(session, bus.keys.status, timeout_s=3.0)
    assert st["services"].get("perception") is True and st["critic"]["unknown"] is False


def test_malformed_frames_are_rejected_by_the_shell_decoder():
    """Undecodable, truncated or with no rotation: a DecodeError in the subscriber callback (``bad_depth``)."""
    from cobotguard.perception.frame import decode_depth as _depth  # the perception service's depth decoder
    from cobotguard.sim.camera import DepthCamera

    cam = DepthCamera.with_resolution(64, 48)
    msg = cam.to_message(np.full((48, 64), 1.0, np.float32), 0, time.time_ns())
    frame, origin = _depth(msg.SerializeToString())
    assert frame.shape == (48, 64) and origin == msg.header.origin_stamp_ns
    for bad in (b"\xff\x00garbage", msg.SerializeToString()[:-10]):
        with pytest.raises(M.DecodeError):
            _depth(bad)
    msg.q_base_cam_wxyz[:] = [0.0, 0.0, 0.0, 0.0]
    with pytest.raises(M.DecodeError, match="not a rotation"):
        _depth(msg.SerializeToString())


@pytest.mark.parametrize("content", [None, b"not a torch file"], ids=["missing", "corrupt"])
def test_a_bad_model_file_is_an_error_at_start_up_and_never_alive(bus, session, tmp_path, content):
    path = tmp_path / "perception.pt"
    if content is not None:
        path.write_bytes(content)
    keys = Keys("badmodel")  # a robot of its own: the running perception's token is not this one's
    seen = []
    sub = session.liveliness().declare_subscriber(keys.alive_all, lambda s: seen.append(str(s.key_expr)))
    try:
        r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "perception", "--model", str(path)],
                           env=dict(bus.env, COBOTGUARD_ROBOT="badmodel"), capture_output=True, text=True,
                           timeout=180)
    finally:
        sub.undeclare()
    assert r.returncode == 2, r.stderr[-2000:]
    assert f"perception cannot start: {path}" in r.stderr
    assert ("no such checkpoint file" if content is None else "not a readable torch checkpoint") in r.stderr
    assert "perception running" not in r.stderr and not seen


def test_without_depth_the_critic_is_unknown_and_the_ik_holds(bus, session, system):
    keys = bus.keys
    bus.stop("sim")
    bus.start("sim", "--no-camera")  # the camera is gone; joint state goes on
    wait_alive(session, keys, ["sim"], timeout_s=60)
    wait_until(lambda: any(m.unknown for _, m in system.since("critic", time.monotonic() - 0.2)), 20,
               what="an unknown critic")
    t_unknown = time.monotonic()
    put_json(session, keys.goal, GOAL)
    time.sleep(2.5)  # 0.5 s of motion at most would move the TCP ~10 cm if the ik followed the goal
    critics = system.since("critic", t_unknown)
    assert critics and all(m.unknown and (m.body, m.tool) == (1.0, 1.0) for _, m in critics)
    assert not system.since("voxels", t_unknown + 0.1)  # no grid presented as now without depth
    with system.lock:
        cmds = [(c, q) for r, c, q in system.commands if r >= t_unknown + 0.5]
    assert cmds and {c for c, _ in cmds} == {"hold"}, {c for c, _ in cmds}
    assert np.ptp(np.stack([q for _, q in cmds]), axis=0).max() < 1e-9  # not one joint moved
    st = query_json(session, keys.status, timeout_s=3.0)
    assert st["controller"] == "hold" and st["critic"]["unknown"] is True and st["goal"] is not None
    with system.lock:
        kinds = {e.get("kind") for e in system.events}
    assert {"critic_unknown", "critic_unknown_hold"} <= kinds, kinds
    # the camera back: the critic is known, the ik drives on to the goal
    bus.stop("sim")
    bus.start("sim")
    wait_until(lambda: any(not m.unknown for _, m in system.since("critic", time.monotonic() - 0.2)), 60,
               what="a known critic")
    t_known = time.monotonic()

    def moving():
        with system.lock:
            return any(c == "ik" for r, c, _ in system.commands if r >= t_known)

    wait_until(moving, 20, what="the ik driving again")
