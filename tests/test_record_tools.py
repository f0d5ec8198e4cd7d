"""hz / echo / list: the pure parts against hand-computed values, the CLIs smoke-run over a real router."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest
from cobotguard.bus import stream_publisher
from cobotguard.interface import messages as M
from cobotguard.interface.keys import Keys
from cobotguard.record.tools import KeyCatalog, RateMeter, decode, format_message, format_stats

K = Keys("indy7")


def _js(i: int) -> bytes:
    js = M.JointState()
    js.q_rad.extend([0.5] * 6)
    return M.stamp(js, i).SerializeToString()


def test_rate_meter_hand_computed():
    m = RateMeter(window_s=10.0)
    for i, t in enumerate([0.0, 0.02, 0.04, 0.07, 0.08]):  # periods 20, 20, 30, 10 ms
        m.add(t, seq=[1, 2, 3, 5, 6][i])
    s = m.stats()
    assert s["rate_hz"] == pytest.approx(4 / 0.08)
    assert s["period_ms"] == pytest.approx(20.0)
    assert s["jitter_ms"] == pytest.approx(((0 + 0 + 100 + 100) / 4) ** 0.5)  # std of (20, 20, 30, 10)
    assert (s["min_ms"], s["max_ms"], s["missed"]) == (pytest.approx(10.0), pytest.approx(30.0), 1)
    m.add(20.0)  # the window drops the old samples
    assert m.stats()["n"] == 1 and "n=" in format_stats("k", m.stats())


def test_decode_protobuf_and_json():
    d = decode(K.joint_state, _js(4))
    assert d["header"]["seq"] == 4 and d["q_rad"] == [0.5] * 6
    f = M.DepthFrame(width=2, height=1, data=b"\x01\x00\x02\x00")
    assert decode(K.depth, f.SerializeToString())["data"] == "<4 bytes>"
    assert decode(K.depth, f.SerializeToString(), full=True)["data"] == "01000200"
    assert decode(K.goal, b'{"position": [1, 2, 3]}') == {"position": [1, 2, 3]}
    assert "undecodable" in format_message(K.joint_state, b"\xff\xff\xff")


def test_key_catalog_types_and_rates():
    cat = KeyCatalog()
    for i in range(11):
        cat.add(K.joint_state, _js(i), i * 0.02)
    cat.add(K.goal, b'{"position": [0.5, 0, 0.3]}', 0.1)
    cat.add("cobotguard/indy7/bench/ping", b"\x00" * 8, 0.1)
    rows = {r["key"]: r for r in cat.rows()}
    assert rows[K.joint_state]["type"] == "JointState" and rows[K.joint_state]["kind"] == "stream"
    assert rows[K.joint_state]["rate_hz"] == pytest.approx(50.0)
    assert (rows[K.goal]["type"], rows[K.goal]["kind"]) == ("json", "command")
    assert rows["cobotguard/indy7/bench/ping"]["type"] == "application/octet-stream"


@pytest.fixture()
def publishing(session):
    """Joint state at ~50 Hz from the test session while a tool runs."""
    stop = threading.Event()
    pub = stream_publisher(session, K.joint_state)

    def loop():
        i = 0
        while not stop.is_set():
            pub.put(_js(i))
            i += 1
            time.sleep(0.02)

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    yield
    stop.set()
    t.join()
    pub.undeclare()


def _cli(bus, *args: str, timeout: float = 30.0) -> str:
    out = subprocess.run([sys.executable, "-m", "cobotguard.cli", *args], env=bus.env, capture_output=True,
                         text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_hz_cli(bus, publishing):
    lines = _cli(bus, "hz", "state/joints", "--seconds", "3", "--window-s", "2").strip().splitlines()
    last = lines[-1]
    assert last.startswith(K.joint_state + ":"), lines
    rate = float(last.split(":")[1].split("Hz")[0])
    assert 15 < rate < 60, last  # 50 Hz nominal; a loaded 2-core machine sleeps longer than asked


def test_echo_cli(bus, publishing):
    lines = _cli(bus, "echo", K.joint_state, "--count", "2", "--seconds", "10").strip().splitlines()
    assert len(lines) == 2
    d = json.loads(lines[0].split(": ", 1)[1])
    assert d["q_rad"] == [0.5] * 6 and d["header"]["seq"] > 0


def test_list_cli(bus, publishing, session):
    session.put(K.goal, json.dumps({"position": [0.5, 0.0, 0.3]}))
    out = json.loads(_cli(bus, "list", "--seconds", "2", "--json"))
    rows = {r["key"]: r for r in out["keys"]}
    assert rows[K.joint_state]["type"] == "JointState" and rows[K.joint_state]["rate_hz"] > 20
    assert K.alive_token("router") in out["tokens"]
    table = _cli(bus, "list", "--seconds", "1")
    assert K.joint_state in table and "JointState" in table


@pytest.mark.parametrize("cmd", ["recorder", "record", "replay", "rerun", "hz", "echo", "list"])
def test_help(cmd):
    out = subprocess.run([sys.executable, "-m", "cobotguard.cli", cmd, "--help"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and "usage" in out.stdout.lower(), out.stderr
