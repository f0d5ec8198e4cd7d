"""MCAP recorder: the core without Zenoh, then the service over a real router; files read back with the
third-party ``mcap`` reader and ``mcap_protobuf.decoder`` (protobuf) / ``json`` (the rest)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from cobotguard.interface import messages as M
from cobotguard.interface.commands import CommandError
from cobotguard.interface.keys import Keys
from cobotguard.record.channels import header_of, spec_for
from cobotguard.record.control import Session, parse_start
from cobotguard.record.writer import McapRecorder, RecorderConfig, has_summary, read_messages, recover
from conftest import put_json, wait_alive, wait_until
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

K = Keys("indy7")

def joint_state(i: int, t_ns: int | None = None) -> bytes:
    js = M.JointState(sim_time_s=0.02 * i)
    js.q_rad.extend([0.01 * i + j for j in range(6)])
    js.qd_rad_s.extend([0.0] * 6)
    return M.stamp(js, i, now_ns=t_ns).SerializeToString()

def depth_frame(i: int) -> bytes:
    f = M.DepthFrame(width=8, height=4, fx=5.0, fy=5.0, cx=4.0, cy=2.0, depth_scale_m=0.001)
    f.p_base_cam_m.extend([1.0, 0.0, 1.0])
    f.q_base_cam_wxyz.extend([1.0, 0.0, 0.0, 0.0])
    f.data = (np.full(32, 1000 + i, dtype="<u2")).tobytes()
    return M.stamp(f, i).SerializeToString()

def read_decoded(path: Path) -> dict[str, list]:
    """topic -> decoded messages, protobuf through mcap_protobuf's decoder, JSON through json."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        proto_topics = set()
        for schema, channel, msg in reader.iter_messages():
            if channel.message_encoding == "protobuf":
                proto_topics.add(channel.topic)
                continue
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            json.loads(schema.data)
            out.setdefault(channel.topic, []).append((msg, json.loads(msg.data)))
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, msg, decoded in reader.iter_decoded_messages(topics=sorted(proto_topics)):
            assert schema.encoding == "protobuf" and schema.name == type(decoded).DESCRIPTOR.full_name
            out.setdefault(channel.topic, []).append((msg, decoded))
    return out

# ---------------------------------------------------------------------------------------------- core
def test_specs_follow_the_interface_table():
    s = spec_for(K.joint_state)
    assert (s.message_encoding, s.schema_name, s.schema_encoding) == ("protobuf", "cobotguard.v1.JointState",
                                                                      "protobuf")
    assert s.schema_data == M.file_descriptor_set()
    g = spec_for(K.goal)
    assert (g.message_encoding, g.schema_encoding) == ("json", "jsonschema")
    assert json.loads(g.schema_data)["properties"]["position"]["minItems"] == 3
    assert spec_for("cobotguard/replay/sensor/depth").schema_name == "cobotguard.v1.DepthFrame"  # any robot chunk
    assert spec_for(K.alive_token("ik")) is None
    assert spec_for("cobotguard/indy7/bench/ping", b"\x00\x01").schema_name == ""  # unknown binary: schemaless
    assert spec_for("cobotguard/indy7/other", b'{"a": 1}').message_encoding == "json"

def test_header_of_reads_only_field_one():
    payload = joint_state(7, t_ns=123_456)
    assert header_of(payload) == (7, 123_456, 123_456)
    assert header_of(depth_frame(3))[0] == 3
    assert header_of(b"") is None and header_of(b"\x0a\xff") is None and header_of(b"junk") is None

def test_recorder_writes_schemas_stamps_and_summary(tmp_path):
    rec = McapRecorder(RecorderConfig(out_dir=tmp_path, chunk_bytes=2048), {"robot": "indy7"})
    t0 = time.time_ns()
    for i in range(200):
        rec.write(K.joint_state, joint_state(i, t_ns=t0 + i * 20_000_000), t0 + i * 20_000_000 + 500_000)
        if i % 20 == 0:
            rec.write(K.depth, depth_frame(i), t0 + i * 20_000_000 + 700_000)
            rec.write(K.goal, json.dumps({"position": [0.5, 0.1, 0.3]}).encode(), t0 + i * 20_000_000)
    rec.write(K.events, b'{"service": "ik", "level": "info", "kind": "goal", "message": "x", "stamp_ns": 42}', t0)
    assert rec.write(K.alive_token("ik"), b"", t0) is False
    path = rec.path
    rec.close()
    assert has_summary(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == 200 + 10 + 10 + 1
    assert len(summary.chunk_indexes) > 1 and summary.statistics.chunk_count == len(summary.chunk_indexes)
    assert {c.topic for c in summary.channels.values()} == {K.joint_state, K.depth, K.goal, K.events}
    got = read_decoded(path)
    js = got[K.joint_state]
    assert [d.header.seq for _, d in js] == list(range(200))
    msg, d = js[10]
    assert msg.publish_time == d.header.stamp_ns == t0 + 10 * 20_000_000  # publish_time = header stamp
    assert msg.log_time == d.header.stamp_ns + 500_000  # log_time = receive time
    assert msg.sequence == 10
    assert list(d.q_rad) == pytest.approx([0.1 + j for j in range(6)])
    assert M.depth_image(got[K.depth][1][1])[0, 0] == pytest.approx(1.02)
    assert got[K.goal][0][1] == {"position": [0.5, 0.1, 0.3]}
    assert got[K.events][0][0].publish_time == 42

def test_rotation_by_size_and_time(tmp_path):
    rec = McapRecorder(RecorderConfig(out_dir=tmp_path, max_bytes=64 * 1024, chunk_bytes=8 * 1024,
                                      compression="none"))
    for i in range(3000):
        rec.write(K.joint_state, joint_state(i), time.time_ns())
    rec.close()
    assert len(rec.files) >= 3 and all(has_summary(p) for p in rec.files)
    assert all(p.stat().st_size < 64 * 1024 + 16 * 1024 for p in rec.files)
    assert sum(1 for p in rec.files for _ in read_messages(p)) == 3000
    rec = McapRecorder(RecorderConfig(out_dir=tmp_path / "t", max_seconds=1.0, name="timed"))
    for i in range(50):  # 5 s of samples, 10 Hz
        rec.write(K.joint_state, joint_state(i), 1_000_000_000 * 10_000 + i * 100_000_000)
    rec.close()
    assert len(rec.files) == 5

def test_cut_file_reads_up_to_last_chunk_and_recovers(tmp_path):
    rec = McapRecorder(RecorderConfig(out_dir=tmp_path, chunk_bytes=1024))
    for i in range(500):
        rec.write(K.joint_state, joint_state(i), time.time_ns())
    path = rec.path
    data = path.read_bytes()  # what a SIGKILL would leave: chunks on disk, no summary, maybe a torn record
    rec.close()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 37])
    assert not has_summary(cut)
    seqs = [header_of(m.data)[0] for _, _, m in read_messages(cut)]
    assert len(seqs) > 300 and seqs == list(range(len(seqs)))
    fixed = tmp_path / "fixed.mcap"
    assert recover(cut, fixed) == len(seqs) and has_summary(fixed)

def test_start_requests_are_validated(tmp_path):
    assert parse_start(b"", "cobotguard/indy7/**") == ("cobotguard/indy7/**", {})
    assert parse_start(b'{"name": "run-1", "max_seconds": 60}', "x/**") == ("x/**", {"name": "run-1",
                                                                                   "max_seconds": 60.0})
    for bad in (b"{", b"[]", b'{"out_dir": "/etc"}', b'{"name": "../x"}', b'{"max_bytes": -1}', b'{"key_expr": ""}'):
        with pytest.raises(CommandError):
            parse_start(bad, "x/**")
    subs = []
    s = Session(RecorderConfig(out_dir=tmp_path), "cobotguard/indy7/**", {}, subs.append, lambda: subs.append(None))
    assert s.status()["recording"] is False
    assert s.start(b'{"name": "a"}')["ok"] and subs == ["cobotguard/indy7/**"]
    assert s.start()["ok"] is False  # one recording at a time
    s.write(K.joint_state, joint_state(1), time.time_ns())
    st = s.status()
    assert st["recording"] and st["messages"] == 1 and st["path"].endswith(".mcap") and "/a_" in st["path"]
    out = s.stop()
    assert out["ok"] and not out["recording"] and out["last"]["messages"] == 1 and subs[-1] is None
    assert s.stop()["ok"] is False and s.start(b"{bad")["ok"] is False

# ---------------------------------------------------------------------------------------------- service
def _query(session, key: str, payload: dict | None = None) -> dict:
    kw = {} if payload is None else {"payload": json.dumps(payload)}
    for r in session.get(key, timeout=5.0, **kw):
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes())
    raise AssertionError(f"no reply on {key}")

PROBE = "cobotguard/indy7/test/probe"


def _wait_recording(session) -> None:
    """Until the recorder's subscription is routed: probes on a spare key show up in its status."""
    def seen():
        put_json(session, PROBE, {"probe": True})
        return PROBE in _query(session, K.recorder_status).get("channels", {})

    wait_until(seen, 20, 0.2, "the recorder's subscription")


def _publish_some(session, n: int, start: int = 0) -> None:
    from cobotguard.bus import stream_publisher

    pub_js, pub_depth = stream_publisher(session, K.joint_state), stream_publisher(session, K.depth)
    for i in range(start, start + n):
        pub_js.put(joint_state(i))
        if i % 5 == 0:
            pub_depth.put(depth_frame(i))
        time.sleep(0.01)
    pub_js.undeclare()
    pub_depth.undeclare()

def test_service_start_stop_status_by_queryables(bus, session, tmp_path):

    out_dir = tmp_path / "rec"
    bus.start("recorder", "--recorder.out-dir", str(out_dir), "--recorder.flush-interval-s", "0.2")
    wait_alive(session, bus.keys, ["recorder"])
    assert _query(session, K.recorder_status)["recording"] is False
    started = _query(session, K.recorder_start, {"name": "svc"})
    assert started["ok"] and started["recording"], started
    _wait_recording(session)
    _publish_some(session, 100)
    put_json(session, K.goal, {"position": [0.5, 0.0, 0.3]})
    wait_until(lambda: _query(session, K.recorder_status).get("messages", 0) >= 110, 10, 0.2, "samples recorded")
    st = _query(session, K.recorder_status)
    assert st["channels"][K.joint_state]["encoding"] == "protobuf"
    assert st["channels"][K.goal]["schema"] == "cobotguard.json.cmd.goal"
    stopped = _query(session, K.recorder_stop)
    assert stopped["ok"] and not stopped["recording"]
    [path] = [Path(p) for p in stopped["last"]["files"]]
    assert path.parent == out_dir and has_summary(path)
    got = read_decoded(path)
    assert len(got[K.joint_state]) >= 95 and len(got[K.depth]) >= 18  # DROP congestion control may drop a few
    assert got[K.goal][0][1] == {"position": [0.5, 0.0, 0.3]}
    bus.stop("recorder")

def test_killed_recorder_leaves_a_readable_file(bus, session, tmp_path):

    out_dir = tmp_path / "killed"
    bus.start("record", "--recorder.out-dir", str(out_dir), "--recorder.chunk-bytes", "4096",
              "--recorder.flush-interval-s", "0.2")
    wait_alive(session, bus.keys, ["recorder"])
    _wait_recording(session)
    _publish_some(session, 150)
    time.sleep(0.6)  # > flush interval: everything up to here is in complete chunks
    bus.kill("record")  # SIGKILL: no finish(), no summary
    [path] = list(out_dir.glob("*.mcap"))
    assert not has_summary(path)
    seqs = [header_of(m.data)[0] for _, c, m in read_messages(path) if c.topic == K.joint_state]
    assert len(seqs) >= 140 and seqs == sorted(seqs)
    fixed = tmp_path / "fixed.mcap"
    recover(path, fixed)
    assert len(read_decoded(fixed)[K.joint_state]) == len(seqs)
    # the same through the CLI, as a user would after a crash
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "cobotguard.cli", "recover", str(path)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0 and "recovered" in out.stdout, out.stderr
    cli_fixed = path.with_suffix(".recovered.mcap")
    assert has_summary(cli_fixed) and len(read_decoded(cli_fixed)[K.joint_state]) == len(seqs)
