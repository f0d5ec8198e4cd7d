"""Hostile input on every key against the real services (router, sim, ik, recorder) on a real router on loopback
(issue 15): the reported bugs, a seeded and bounded fuzz batch per kind of key with the checks of
``cobotguard.bench.fuzz.Watch`` after each, and the floods. Longer runs and figures: ``bench/fuzz_bus.py``."""

from __future__ import annotations

import json
import time

import pytest
from cobotguard.bench.fuzz import (
    JSON_KEYS,
    QUERY_KEYS,
    STREAM_KEYS,
    Counts,
    TickMonitor,
    Watch,
    flood_goals,
    flood_pools,
    flood_streams,
    rss_kb,
)
from conftest import wait_alive

pytestmark = [pytest.mark.slow, pytest.mark.fuzz, pytest.mark.serial]
DEEP = b"[" * 10000 + b"]" * 10000
HOME_GOAL = (0.45, 0.0, 0.35)
N = 30  # payloads drawn per key and batch (bench/fuzz_bus.py: thousands)


@pytest.fixture(scope="module")
def watch(bus, session):
    procs = {
        "sim": bus.start("sim", "--no-camera"),
        "ik": bus.start("ik"),
        "recorder": bus.start("recorder", "--autostart", "--recorder.out-dir", str(bus.tmp / "rec")),
    }
    wait_alive(session, bus.keys, ["router", "sim", "ik", "recorder"])
    w = Watch(session, bus.keys, {"router": bus.procs["router"].pid, **{n: p.pid for n, p in procs.items()}})
    time.sleep(1.0)  # routes of the new publishers
    w.reach(HOME_GOAL)
    w.settle()
    yield w
    w.close()
    for name in procs:
        assert "Traceback" not in bus.log(name), f"{name} raised:\n{bus.log(name)[-3000:]}"


def _errors(w: Watch, service: str, since: int) -> list[dict]:
    with w._lock:
        return [e for e in w.events[since:] if e.get("service") == service and e.get("level") == "error"]


def test_reported_bugs_over_the_bus(watch, bus):
    """Issue 15: deep nesting on cmd/goal (ik's command thread died) and on sim/scenario (the sim crashed), and
    5000 obstacles (accepted; the sim fell 250-470 ms behind real time); found on the way: deep nesting on
    events ended the recorder (its writer read the event's stamp with json.loads)."""
    sim_pid = bus.procs["sim"].pid
    n = len(watch.events)
    watch.pubs["goal"].put(DEEP)
    watch.pubs["scenario"].put(DEEP)
    watch.pubs["events"].put(DEEP)
    far = {"shape": "box", "size": [0.1, 0.1, 0.1], "position": [2.5, 2.5, 0.05]}
    time.sleep(0.3)
    watch.pubs["scenario"].put(json.dumps({"obstacles": [far] * 5000}))
    time.sleep(1.0)
    ik_err = [e["message"] for e in _errors(watch, "ik", n)]
    sim_err = [e["message"] for e in _errors(watch, "sim", n)]
    assert any("over the limit of 1024 bytes for cmd/goal" in m for m in ik_err), ik_err
    assert any("nested too deeply" in m for m in sim_err), sim_err
    assert any("PAYLOAD_MAX_BYTES" in m or "SCENARIO_MAX_OBSTACLES" in m for m in sim_err[1:]), sim_err
    assert bus.procs["sim"].pid == sim_pid and bus.procs["sim"].poll() is None
    assert bus.procs["recorder"].poll() is None
    assert watch.sim_status()["obstacles"] == []
    failures, _ = watch.check()
    assert not failures, failures
    watch.reach((0.5, 0.15, 0.3))  # the next normal goal is reached (it was 259.8 mm off after 30 s)
    watch.reach(HOME_GOAL)
    watch.settle()


@pytest.mark.parametrize("batch", [JSON_KEYS, STREAM_KEYS, QUERY_KEYS], ids=["json", "streams", "queries"])
def test_fuzz_batch_every_key(watch, batch):
    counts = Counts()
    watch.fuzz(batch, n=N, seed=15, counts=counts)
    failures, figures = watch.check()
    print(f"\nfuzz sent {counts.sent} valid (not sent) {counts.valid_skipped} -> {figures}")
    assert not failures, failures
    assert all(counts.sent[a] >= N // 2 for a in batch), counts.sent  # the strategies do reach the keys


def test_floods_keep_the_control_loop_and_memory(watch, bus):
    """2000 goals in one second, then 500 Hz of garbage on every stream together: ik keeps 50 Hz (its missed
    ticks no more than in a quiet window of the same length just before, plus 10 %: the machine is shared), and no
    service's memory grows from one flood to the next (the first one warms up the code paths); a normal goal
    is reached afterwards."""
    flood_goals(watch, 2000, 1.0)
    watch.reach(HOME_GOAL)
    flood_pools(N, 15)  # drawn before the clock starts
    with TickMonitor(watch) as quiet:
        time.sleep(3.0)
    flood_streams(watch, hz=500, seconds=1.5, seed=15, per_key=N)  # warm-up
    rss0 = {name: rss_kb(pid) for name, pid in watch.procs.items()}
    t0 = time.monotonic()
    with TickMonitor(watch) as mon:
        flood = flood_streams(watch, hz=500, seconds=3.0, seed=15, per_key=N)
    rss1 = {name: rss_kb(pid) for name, pid in watch.procs.items()}
    ik, base, loop = mon.summary(), quiet.summary(), watch.loop_stats(t0, time.monotonic())
    print(f"\nflood {flood}\nik under flood {ik}\nik quiet {base}\ncommands {loop}\nrss kB {rss0} -> {rss1}")
    assert flood["rate_hz_per_key"] > 250, flood  # the flood itself ran (2 cores shared with the services)
    # Loose bounds for a shared 2-core machine (one 0.1 s stall there is 5 missed ticks); a service that spent
    # even 0.5 ms per garbage sample would miss most of them (1500 samples/s reach ik). Figures: bench/fuzz_bus.py.
    assert ik["tick_rate_hz"] > 40 and loop["rate_hz"] > 40, (ik, loop)
    assert ik["missed_ticks"] <= base["missed_ticks"] + 0.1 * ik["ticks"], (ik, base)
    for name in watch.procs:
        assert rss1[name] - rss0[name] < 8 * 1024, f"{name} grew {rss1[name] - rss0[name]} kB in one flood"
    watch.reach(HOME_GOAL)
    watch.settle()
    failures, _ = watch.check()
    assert not failures, failures
