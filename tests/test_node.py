"""The service lifecycle (``cobotguard.node``): scripted without Zenoh, then over a real router on loopback."""

from __future__ import annotations

import json
import threading
import time

import pytest
from cobotguard.node import EXIT_CRASHED, Heartbeat, Latest, Node, Pacer, Supervisor, await_newer, describe
from conftest import wait_until


class Reports:
    """Collects ``report(level, kind, message)`` calls (what the node publishes as events)."""

    def __init__(self):
        self.items: list[tuple[str, str, str]] = []
        self._lock = threading.Lock()

    def __call__(self, level: str, kind: str, message: str) -> None:
        with self._lock:
            self.items.append((level, kind, message))

    def kinds(self) -> list[str]:
        with self._lock:
            return [k for _, k, _ in self.items]


def _decode_pair(payload: bytes) -> tuple[int, int]:
    obj = json.loads(payload)
    if not isinstance(obj, list) or len(obj) != 2:
        raise ValueError(f"expected [value, origin], got {obj!r}")
    return int(obj[0]), int(obj[1])


# ------------------------------------------------------------------------------------------ scripted
def test_latest_keeps_the_last_valid_sample_and_reports_each_bad_one():
    errors: list[tuple[str, str]] = []
    arrived = threading.Event()
    holder = Latest(_decode_pair, "bad_pair", lambda k, m: errors.append((k, m)), arrived=arrived)
    assert holder.get() == (None, None, 0)
    assert holder.offer(b"[7, 123]", now_s=10.0) and arrived.is_set()
    arrived.clear()
    hostile = b"[" * 100_000 + b"]" * 100_000  # RecursionError inside json.loads
    for bad in (b"[1]", b"\xff not json", hostile):
        assert not holder.offer(bad, now_s=11.0)
    assert holder.get() == (7, 10.0, 123)  # never replaced by a bad sample; receive time and origin kept
    assert not arrived.is_set() and holder.rejected == 3 and holder.received == 1
    assert [k for k, _ in errors] == ["bad_pair"] * 3
    assert "expected [value, origin]" in errors[0][1]
    assert errors[2][1].startswith("RecursionError") and len(errors[2][1]) < 400


def _two_streams():
    arrived = threading.Event()
    return arrived, [Latest(lambda b: (b, 0), "bad", lambda k, r: None, arrived) for _ in range(2)]


def test_await_newer_returns_when_every_stream_has_a_newer_sample():
    """The ik's wait for the policy target and critic of its tick's joint state: it ends as soon as both came
    after ``since`` (not at the deadline), and not before both."""
    arrived, (a, b) = _two_streams()
    a.offer(b"old"), b.offer(b"old")
    since = time.monotonic()

    def later():
        time.sleep(0.01)
        a.offer(b"new")
        time.sleep(0.01)
        b.offer(b"new")

    t = threading.Thread(target=later)
    t.start()
    t0 = time.monotonic()
    assert await_newer((a, b), since, since + 2.0, arrived, live_s=1.0)
    waited = time.monotonic() - t0
    t.join()
    assert a.value == b.value == b"new" and 0.015 < waited < 1.0


def test_await_newer_gives_up_at_the_deadline_and_skips_silent_streams():
    arrived, (a, b) = _two_streams()
    a.offer(b"x"), b.offer(b"x")
    since = time.monotonic()
    time.sleep(0.002)
    a.offer(b"y")  # only one of the two is newer
    t0 = time.monotonic()
    assert not await_newer((a, b), since, since + 0.05, arrived, live_s=1.0)
    assert 0.04 < time.monotonic() - t0 < 0.5
    # a stream silent for longer than live_s (dead, paused) costs no wait at all
    t0 = time.monotonic()
    assert not await_newer((a, b), time.monotonic(), time.monotonic() + 1.0, arrived, live_s=0.0)
    assert time.monotonic() - t0 < 0.05
    _, (c, d) = _two_streams()  # never received
    assert not await_newer((c, d), 0.0, time.monotonic() + 1.0, threading.Event(), live_s=10.0)


def test_describe_names_foreign_exceptions_and_truncates():
    assert describe(ValueError("bad goal")) == "bad goal"
    assert describe(KeyError("x")) == "KeyError: 'x'"
    assert describe(ValueError("y" * 1000)).endswith("...") and len(describe(ValueError("y" * 1000))) == 303


def test_pacer_keeps_the_schedule_and_resyncs_instead_of_bursting():
    p = Pacer(0.1, now_s=0.0, max_lag_s=0.25)
    assert p.advance(0.02) == pytest.approx(0.08)  # tick 1 due at 0.1
    assert p.advance(0.15) == pytest.approx(0.05)  # a late tick still aims at the schedule (0.2)
    assert p.advance(0.9) == 0.0 and p.resyncs == 1  # 0.6 s behind: restart from now, no burst
    assert p.skipped == 6 and p.due_s == pytest.approx(0.9)
    assert p.advance(0.91) == pytest.approx(0.09)
    camera = Pacer(0.1, now_s=0.0)  # max_lag_s 0: a late frame is just late
    assert camera.advance(0.13) == 0.0 and camera.due_s == pytest.approx(0.13)
    with pytest.raises(ValueError):
        Pacer(0.0, 0.0)


def test_heartbeat_counts_stop_checks_as_beats():
    t = [0.0]
    stop = threading.Event()
    hb = Heartbeat(stop, clock=lambda: t[0])
    t[0] = 3.0
    assert not hb.is_set() and hb.last_s == 3.0
    t[0] = 4.0
    assert not hb.wait(0.0) and hb.last_s == 4.0
    hb.set()
    assert stop.is_set()


def test_a_worker_that_raises_is_restarted_with_an_error_event():
    stop, rep = threading.Event(), Reports()
    sup = Supervisor(stop, rep, backoff_s=(0.01, 0.05), service="t")
    calls = []

    def flaky(hb):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("boom")
        while not hb.wait(0.01):
            pass

    sup.add("flaky", flaky)
    sup.start()
    wait_until(lambda: len(calls) == 2, 5, what="restart")
    assert rep.items[0][:2] == ("error", "worker_crashed")
    assert "'flaky' crashed: RuntimeError: boom; restarting it in 0.0 s (restart 1)" in rep.items[0][2]
    assert sup.snapshot()["flaky"]["restarts"] == 1 and sup.snapshot()["flaky"]["state"] == "running"
    stop.set()
    sup.join()
    assert sup.exit_code == 0 and sup.snapshot()["flaky"]["state"] == "done"


def test_setup_runs_in_the_worker_thread_before_each_start():
    """``setup`` (per-thread settings: a nice value, torch's thread count) runs in the worker's own thread, before
    its target, and again before a restart; a crash in it is the worker's crash."""
    stop, rep = threading.Event(), Reports()
    sup = Supervisor(stop, rep, backoff_s=(0.01, 0.05), service="t")
    log = []

    def setup():
        log.append(("setup", threading.get_ident()))
        if len(log) == 1:
            raise RuntimeError("setup boom")

    def target(hb):
        log.append(("target", threading.get_ident()))
        while not hb.wait(0.01):
            pass

    sup.add("w", target, setup=setup)
    sup.start()
    wait_until(lambda: len(log) == 3, 5, what="setup, crash, setup again, target")
    assert [k for k, _ in log] == ["setup", "setup", "target"]
    assert {t for _, t in log} == {sup.workers["w"].thread.ident} != {threading.get_ident()}
    assert "'w' crashed: RuntimeError: setup boom" in rep.items[0][2]
    stop.set()
    sup.join()


def test_an_exit_worker_ends_the_node_with_a_nonzero_code():
    stop, rep = threading.Event(), Reports()
    sup = Supervisor(stop, rep, service="t")
    sup.add("core", lambda hb: 1 / 0, on_crash="exit")
    sup.add("other", lambda hb: hb.wait())
    sup.start()
    assert stop.wait(5)
    sup.join()
    assert sup.exit_code == EXIT_CRASHED
    assert rep.items == [("error", "worker_crashed", rep.items[0][2])]
    assert "ZeroDivisionError" in rep.items[0][2] and f"exit {EXIT_CRASHED}" in rep.items[0][2]


def test_a_crash_loop_escalates_to_exit():
    stop, rep = threading.Event(), Reports()
    sup = Supervisor(stop, rep, backoff_s=(0.001, 0.001), max_restarts=2, service="t")
    sup.add("loop", lambda hb: [][0])
    sup.start()
    assert stop.wait(5)
    sup.join()
    assert sup.exit_code == EXIT_CRASHED and rep.kinds() == ["worker_crashed"] * 3
    assert "3 crashes in 60 s" in rep.items[-1][2]


def test_a_finished_worker_stops_the_node_with_exit_0():
    stop, rep = threading.Event(), Reports()
    sup = Supervisor(stop, rep)
    sup.add("job", lambda hb: None)
    sup.start()
    assert stop.wait(5)
    sup.join()
    assert sup.exit_code == 0 and rep.items == [] and sup.snapshot()["job"]["state"] == "done"


@pytest.mark.parametrize("code, expected", [(0, 0), (None, 0), (3, 3), ("bad config", 1)])
def test_system_exit_in_a_worker_ends_the_node_with_its_code(code, expected):
    stop, rep = threading.Event(), Reports()
    sup = Supervisor(stop, rep)

    def job(hb):
        raise SystemExit(code)

    sup.add("job", job)
    sup.start()
    assert stop.wait(5)
    sup.join()
    assert sup.exit_code == expected and (rep.kinds() == ["worker_crashed"]) == bool(expected)


def test_a_stalled_worker_is_reported_and_its_recovery_too():
    t = [0.0]
    stop, rep, block = threading.Event(), Reports(), threading.Event()
    sup = Supervisor(stop, rep, clock=lambda: t[0])
    hb = sup.add("loop", lambda hb: block.wait(), deadline_s=1.0)
    sup.add("unwatched", lambda hb: block.wait())
    sup.start()
    t[0] = 0.9
    assert sup.watch() is None and sup.working
    t[0] = 1.5
    assert sup.watch() is False and not sup.working
    assert rep.items[-1][:2] == ("error", "stalled") and "'loop' 1.50 s since its last heartbeat" in rep.items[-1][2]
    t[0] = 2.0
    assert sup.watch() is None  # still stalled: reported once
    hb.beat()
    t[0] = 2.1
    assert sup.watch() is True and sup.working and rep.items[-1][:2] == ("info", "recovered")
    assert rep.kinds() == ["stalled", "recovered"]
    block.set()
    stop.set()
    sup.join()


def test_supervisor_rejects_bad_registrations():
    sup = Supervisor(threading.Event(), Reports())
    sup.add("a", lambda hb: None)
    with pytest.raises(ValueError, match="already"):
        sup.add("a", lambda hb: None)
    with pytest.raises(ValueError, match="on_crash"):
        sup.add("b", lambda hb: None, on_crash="ignore")
    with pytest.raises(ValueError, match="deadline_s"):
        sup.add("c", lambda hb: None, deadline_s=0)


# ------------------------------------------------------------------------------------------ over the bus
class EventWatch:
    def __init__(self, session, key):
        self.items: list[dict] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.items.append(json.loads(sample.payload.to_bytes()))

    def of(self, service: str, kind: str) -> list[dict]:
        with self._lock:
            return [e for e in self.items if e["service"] == service and e["kind"] == kind]


def _run_in_thread(node: Node) -> tuple[threading.Thread, list[int]]:
    code: list[int] = []
    th = threading.Thread(target=lambda: code.append(node.run()), daemon=True)
    th.start()
    return th, code


@pytest.fixture(scope="module")
def watch(bus, session):
    from cobotguard.bus import Health

    health = Health(bus.keys).attach(session)
    changes: list[tuple[str, bool]] = []
    health.on_change = lambda name, up: changes.append((name, up))
    ev = EventWatch(session, bus.keys.events)
    time.sleep(0.3)  # the subscriptions reach the router
    return health, changes, ev


def test_bus_worker_crash_is_published_and_the_worker_restarted(bus, watch):
    health, _, ev = watch
    calls = []

    def flaky(hb):
        calls.append(1)
        if len(calls) == 1:
            # crash once the node is on the bus (its token seen here): an event put in the session's first
            # moments, before the router has the subscription's interest, can be lost under load
            deadline = time.monotonic() + 20
            while not health.snapshot().get("flaky_node") and time.monotonic() < deadline:
                hb.wait(0.05)
            raise RuntimeError("injected fault")
        while not hb.wait(0.05):
            pass

    node = Node("flaky_node", bus.config())
    node.worker("commands", flaky, deadline_s=2.0)
    th, code = _run_in_thread(node)
    wait_until(lambda: ev.of("flaky_node", "worker_crashed"), 30, what="worker_crashed event on the bus")
    assert "injected fault" in ev.of("flaky_node", "worker_crashed")[0]["message"]
    assert ev.of("flaky_node", "worker_crashed")[0]["level"] == "error"
    wait_until(lambda: len(calls) == 2 and health.snapshot().get("flaky_node"), 10, what="restarted and alive")
    node.stop.set()
    th.join(10)
    assert code == [0]
    wait_until(lambda: health.snapshot().get("flaky_node") is False, 10, what="token gone after stop")


def test_bus_stalled_loop_drops_the_token_and_it_comes_back(bus, session, watch):
    """A loop stuck past its deadline withdraws the node's token (as `cobotguard status` shows, through ik's
    status queryable) and declares it again once it ticks."""
    from cobotguard.bus import query_json

    health, changes, ev = watch
    bus.start("ik")  # answers `status`, whose "services" is read from liveliness
    stall = threading.Event()
    ticks = []

    def step(now: float) -> None:
        ticks.append(now)
        if stall.is_set():
            stall.clear()
            time.sleep(3.0)  # a stuck step: far past the 0.4 s deadline

    def services() -> dict:
        st = query_json(session, bus.keys.status, timeout_s=2.0)
        return {} if st is None else st["services"]

    node = Node("stall_node", bus.config())
    node.loop("control", 0.02, step, deadline_s=0.4)
    th, code = _run_in_thread(node)
    try:
        wait_until(lambda: services().get("stall_node") is True, 30, what="stall_node alive in ik's status")
        stall.set()
        wait_until(lambda: ("stall_node", False) in changes, 5, what="token withdrawn while stalled")
        wait_until(lambda: services().get("stall_node") is False, 3, what="status shows the stalled node")
        wait_until(lambda: changes.count(("stall_node", True)) >= 2, 5, what="token back after the stall")
        assert ev.of("stall_node", "stalled") and "'control'" in ev.of("stall_node", "stalled")[0]["message"]
        wait_until(lambda: ev.of("stall_node", "recovered"), 5, what="recovered event")
        wait_until(lambda: services().get("stall_node") is True, 5, what="status shows it back")
        n = len(ticks)
        wait_until(lambda: len(ticks) > n + 10, 5, what="the loop ticking on after the stall")
    finally:
        node.stop.set()
        th.join(10)
        bus.stop("ik")
    assert code == [0]


def test_bus_fatal_worker_ends_run_with_exit_crashed(bus, watch):
    health, _, ev = watch
    def physics(hb):
        hb.wait(0.3)
        raise RuntimeError("nan state")

    node = Node("fatal_node", bus.config())
    node.worker("physics", physics, on_crash="exit")
    th, code = _run_in_thread(node)
    th.join(15)
    assert code == [EXIT_CRASHED]
    wait_until(lambda: ev.of("fatal_node", "worker_crashed"), 5, what="fatal crash event")
    assert "ending the process" in ev.of("fatal_node", "worker_crashed")[0]["message"]
    wait_until(lambda: not health.snapshot().get("fatal_node"), 10, what="no token after the crash")
