"""Replay: scheduling with a scripted clock, then a 30 s recording of the running sim + ik replayed onto a
remapped prefix, compared with the recording (same joint trajectory, same timing) and fed to a second ik."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from cobotguard.interface import messages as M
from cobotguard.interface.keys import Keys
from cobotguard.record.replay import Remap, play, schedule
from cobotguard.record.writer import has_summary, read_messages
from conftest import put_json, wait_alive, wait_until

K = Keys("indy7")


def test_remap():
    r = Remap.parse("cobotguard/indy7/=cobotguard/replay/")
    assert r("cobotguard/indy7/state/joints") == "cobotguard/replay/state/joints"
    assert r("other/key") == "other/key" and Remap.parse("")("a/b") == "a/b"
    for bad in ("a", "a=b=c", "cobotguard/*/=x/", "=x/"):
        with pytest.raises(ValueError):
            Remap.parse(bad)


def test_schedule_and_play_keep_the_recorded_timing():
    msgs = [(1_000_000_000 + t, "cobotguard/indy7/k", bytes([i])) for i, t in enumerate([0, 20_000_000, 50_000_000])]
    ev = list(schedule(msgs, 2.0, Remap("cobotguard/indy7/", "cobotguard/replay/")))
    assert [round(e[0], 6) for e in ev] == [0.0, 0.01, 0.025] and ev[0][1] == "cobotguard/replay/k"
    now = [100.0]
    sent = []
    report = play(ev, lambda k, p: sent.append((round(now[0] - 100.0, 6), k, p)), clock=lambda: now[0],
                  sleep=lambda dt: now.__setitem__(0, now[0] + dt))
    assert [s[0] for s in sent] == [0.0, 0.01, 0.025] and report["messages"] == 3 and report["late"] == 0
    with pytest.raises(ValueError):
        list(schedule(msgs, 0.0, Remap()))


def test_replay_cli_rate_and_remap(bus, session, tmp_path):
    from cobotguard.record.writer import McapRecorder, RecorderConfig

    rec = McapRecorder(RecorderConfig(out_dir=tmp_path))
    t0 = time.time_ns()
    for i in range(50):  # 1 s at 50 Hz, replayed at --rate 5: 0.2 s
        js = M.JointState()
        js.q_rad.extend([0.01 * i] * 6)
        rec.write(K.joint_state, M.stamp(js, i).SerializeToString(), t0 + i * 20_000_000)
    rec.write(K.goal, b'{"position": [0.5, 0.0, 0.3]}', t0 + 500_000_000)
    path = rec.path
    rec.close()
    got, goals = [], []
    subs = [session.declare_subscriber("cobotguard/r2/state/joints", lambda s: got.append(time.monotonic())),
            session.declare_subscriber("cobotguard/r2/cmd/goal", lambda s: goals.append(s.payload.to_bytes()))]
    out = subprocess.run([sys.executable, "-m", "cobotguard.cli", "replay", str(path), "--rate", "5", "--remap",
                          "cobotguard/indy7/=cobotguard/r2/"], env=bus.env, capture_output=True, text=True,
                         timeout=60)
    time.sleep(0.2)
    for s in subs:
        s.undeclare()
    assert out.returncode == 0, out.stderr
    report = ast.literal_eval([ln for ln in out.stdout.splitlines() if ln.startswith("{")][-1])
    assert report["messages"] == 51 and 0.1 < report["seconds"] < 0.6  # all of them, 0.98 s recorded / 5
    # Joint states go out on a stream publisher (CongestionControl.DROP, by design): on a loaded machine a few of
    # the 250 Hz burst may be dropped (CI saw 42 of 50); the goal is a command (BLOCK) and must arrive.
    assert len(got) >= 35 and goals == [b'{"position": [0.5, 0.0, 0.3]}']
    assert 0.1 < got[-1] - got[0] < 0.6


@pytest.mark.slow
@pytest.mark.serial
def test_30s_sim_recording_replays_to_the_same_trajectory(bus, session, tmp_path):
    out_dir = tmp_path / "sim30"
    bus.start("sim", "--no-camera")  # the camera is not needed here: spare the shared CPUs
    bus.start("ik")
    wait_alive(session, K, ["sim", "ik"])
    bus.start("record", "--key-expr", K.joint_state, "--recorder.out-dir", str(out_dir), "--seconds", "30")
    wait_alive(session, K, ["recorder"])
    goals = [[0.5, 0.25, 0.3], [0.45, -0.3, 0.25], [0.6, 0.0, 0.45]]
    t_end = time.time() + 30
    i = 0
    while time.time() < t_end - 1:
        put_json(session, K.goal, {"position": goals[i % len(goals)]})
        i += 1
        time.sleep(4.0)
    bus.procs["record"].wait(timeout=40)
    bus.stop("sim")
    bus.stop("ik")
    [path] = list(out_dir.glob("*.mcap"))
    assert has_summary(path)
    rec = [(m.log_time, M.decode(M.JointState, m.data)) for _, _, m in read_messages(path)]
    rec_seq = {js.header.seq: (t, np.asarray(js.q_rad)) for t, js in rec}
    q_all = np.stack([q for _, q in rec_seq.values()])
    assert len(rec) > 25 * 40, len(rec)  # 50 Hz nominal for ~30 s
    assert np.ptp(q_all, axis=0).max() > 0.3  # the arm moved between the goals

    # Replay onto cobotguard/replay/ with a second ik there (COBOTGUARD_ROBOT=replay) consuming it.
    got: list[tuple[int, int, np.ndarray]] = []
    cmds = []
    lock = threading.Lock()

    def on_js(s):
        t = time.time_ns()
        js = M.decode(M.JointState, s.payload.to_bytes())
        with lock:
            got.append((t, js.header.seq, np.asarray(js.q_rad)))

    replay_keys = Keys("replay")
    subs = [session.declare_subscriber(replay_keys.joint_state, on_js),
            session.declare_subscriber(replay_keys.joint_command, lambda s: cmds.append(1))]
    bus.start("ik", env={"COBOTGUARD_ROBOT": "replay"})
    wait_alive(session, replay_keys, ["ik"])
    rate = 2.0  # twice as fast: the timing is held to half the recorded offsets (15 s of the suite's time spared)
    out = subprocess.run([sys.executable, "-m", "cobotguard.cli", "replay", str(path), "--remap",
                          "cobotguard/indy7/=cobotguard/replay/", "--rate", str(rate)], env=bus.env,
                         capture_output=True, text=True, timeout=90)
    assert out.returncode == 0, out.stderr
    time.sleep(0.3)
    for s in subs:
        s.undeclare()
    bus.stop("ik")
    assert len(got) >= 0.98 * len(rec), (len(got), len(rec))

    # Same trajectory: every replayed sample is a recorded one, bit for bit, in order ...
    seqs = [s for _, s, _ in got]
    assert seqs == sorted(seqs)
    for _, seq, q in got:
        np.testing.assert_array_equal(q, rec_seq[seq][1])
    # ... at the recorded times (over the rate): arrival offsets vs recorded log_time offsets.
    t0_rep, seq0 = got[0][0], got[0][1]
    t0_rec = rec_seq[seq0][0]
    err_ms = np.array([abs((t - t0_rep) - (rec_seq[s][0] - t0_rec) / rate) / 1e6 for t, s, _ in got])
    print(f"replay timing error: median {np.median(err_ms):.2f} ms, p95 {np.percentile(err_ms, 95):.2f} ms, "
          f"max {err_ms.max():.2f} ms over {len(got)} samples")
    assert np.median(err_ms) < 10 and np.percentile(err_ms, 95) < 40
    # q(t) of the replay vs the recording on a common clock: within what 40 ms of timing error allows.
    t_rec = np.array([rec_seq[s][0] - t0_rec for _, s, _ in got]) / 1e9 / rate
    t_rep = np.array([t - t0_rep for t, _, _ in got]) / 1e9
    q_rep = np.stack([q for _, _, q in got])
    q_rec_at = np.stack([np.interp(t_rep, t_rec, q_rep[:, j]) for j in range(6)], axis=1)
    assert np.percentile(np.abs(q_rec_at - q_rep).max(axis=1), 95) < 0.02
    wait_until(lambda: len(cmds) > 100, 1, what="the replay ik's joint commands")
    assert json.loads(out.stdout.strip().splitlines()[-1].replace("'", '"'))["messages"] == len(rec)
