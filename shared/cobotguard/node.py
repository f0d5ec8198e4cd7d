"""One service lifecycle: session, liveliness, signal-driven stop, validated latest samples, supervised loops.

Every service shell (``services/*/main.py``) and the bus tools (replay, rerun) are a :class:`Node`::

    def run(cfg, bus, stop=None) -> int:
        with Node("sim", bus, stop=stop) as node:
            joints = node.latest(node.keys.joint_state, decode_joint_state, "bad_joint_state")
            node.worker("commands", svc.command_worker)                      # restarted if it raises
            node.loop("physics", 1 / 250, svc.step, on_crash="exit", deadline_s=1.0)
            return node.run()                                                # until SIGINT / SIGTERM

Supervision (issue 15: no thread dies silently). Every worker runs in its own thread under the node's
:class:`Supervisor`. An exception that escapes a worker is logged with its traceback and published as an
``error`` event of kind ``worker_crashed``; then, by the worker's ``on_crash``:

- ``"restart"``: the worker is called again after a back-off (0.1 s doubling up to 5 s). For workers whose
  state is rebuilt by calling them again (command validation, a camera, a UI poller). More than
  ``max_restarts`` crashes in ``restart_window_s`` escalate to ``"exit"``: a crash loop is not recovery.
- ``"exit"``: the node stops and :meth:`Node.run` returns :data:`EXIT_CRASHED`, so that ``cobotguard
  launch`` or compose (``restart: unless-stopped``) starts a fresh process. For workers that own state an
  exception may have left half-updated (the physics world, the control core, an open MCAP file).

A worker that returns while the node runs has finished the service's job: the node stops with exit 0
(replay at the end of its file).

Liveliness means *working*, not *process exists*: a worker with a ``deadline_s`` must show a heartbeat at
least that often. The :class:`Heartbeat` it receives stands in for the stop event (``is_set()``, ``wait()``),
and every call of either counts as a beat, so an existing ``while not stop.is_set(): ...`` loop is watched
unchanged; a loop that blocks elsewhere calls ``beat()``. When any watched worker is past its deadline the
node withdraws its token ``alive/<service>`` (an ``error`` event ``stalled`` names the worker and how
late it is); ``cobotguard status``, ``cobotguard health`` (compose's healthcheck) and the dashboard's health
view, which all read liveliness (:class:`cobotguard.bus.Health`), then show the service as lost. It
declares the token again, with an ``info`` event ``recovered``, once every watched worker beats in time.
The watch runs in the main thread; a stall that holds the GIL (a long C call that does not release it)
also delays the watch, so it is seen when the call returns (the token of a dead process goes with Zenoh's
session lease, as before).
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, Literal, TypeVar

log = logging.getLogger("cobotguard.node")

EXIT_CRASHED = 70  # sysexits' EX_SOFTWARE: a supervised worker crashed and its policy is "exit"
OnCrash = Literal["restart", "exit"]
T = TypeVar("T")


def describe(exc: BaseException, limit: int = 300) -> str:
    """A one-line reason for an event: our validation errors (ValueError subclasses such as DecodeError or
    CommandError) carry a readable message; anything else (RecursionError, MemoryError...) is named by
    its type. Truncated: a hostile payload must not make the event as large as itself."""
    text = str(exc) if isinstance(exc, ValueError) and str(exc) else f"{type(exc).__name__}: {exc}"
    return text if len(text) <= limit else text[:limit] + "..."


# ---------------------------------------------------------------------------------------------- latest samples
class Latest(Generic[T]):
    """Latest *valid* sample of one stream, with its local receive time and its origin stamp.

    ``decode(payload) -> (value, origin_stamp_ns)`` runs in the subscriber callback (microseconds for our
    messages), so every bad sample is reported (``report(kind, reason)``, e.g. ``Events.error``) and none is
    hidden by a newer good one; a bad sample never replaces the last valid value. Any exception of
    ``decode`` counts as a bad sample. ``value``, ``stamp_s`` (monotonic [s], staleness is judged from
    the arrival) and ``origin_ns`` are read together under ``lock`` (:meth:`get`, or ``with latest.lock``
    when several holders share one lock for a consistent snapshot of all of them).
    """

    def __init__(self, decode: Callable[[bytes], tuple[T, int]], kind: str, report: Callable[[str, str], None],
                 arrived: threading.Event | None = None, lock: threading.Lock | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.decode, self.kind, self.report, self.arrived, self.clock = decode, kind, report, arrived, clock
        self.lock = lock or threading.Lock()
        self.value: T | None = None
        self.stamp_s: float | None = None
        self.origin_ns = 0
        self.received = self.rejected = 0

    def offer(self, payload: bytes, now_s: float | None = None) -> bool:
        """Decode and keep ``payload`` if valid; report it otherwise. True iff it was kept."""
        t_arrival = self.clock() if now_s is None else now_s
        try:
            value, origin_ns = self.decode(payload)
        except Exception as exc:  # hostile input may raise anything (issue 15); never escape the callback
            self.rejected += 1
            self.report(self.kind, describe(exc))
            return False
        with self.lock:
            self.value, self.stamp_s, self.origin_ns = value, t_arrival, origin_ns
            self.received += 1
        if self.arrived is not None:
            self.arrived.set()
        return True

    def __call__(self, sample) -> None:
        """Zenoh subscriber callback."""
        self.offer(sample.payload.to_bytes())

    def get(self) -> tuple[T | None, float | None, int]:
        """(value, receive time [s, monotonic], origin stamp [ns]) of the last valid sample."""
        with self.lock:
            return self.value, self.stamp_s, self.origin_ns


# ---------------------------------------------------------------------------------------------- pacing
class Pacer:
    """Deadline pacing of a periodic loop: tick k is due at ``t0 + k * period_s``.

    Never bursts to catch up: when the loop is more than ``max_lag_s`` behind its schedule (an overloaded
    machine, a VM stall), the schedule restarts from now and the dropped ticks are counted in ``skipped``.
    ``max_lag_s = 0``: a late tick is just late (a camera), any lag resyncs."""

    def __init__(self, period_s: float, now_s: float, max_lag_s: float = 0.0):
        if period_s <= 0 or max_lag_s < 0:
            raise ValueError(f"need period_s > 0 and max_lag_s >= 0, got {period_s}, {max_lag_s}")
        self.period_s, self.max_lag_s = period_s, max_lag_s
        self.due_s = now_s
        self.ticks = self.skipped = self.resyncs = 0

    def advance(self, now_s: float) -> float:
        """After a tick finished at ``now_s``: the seconds to wait before the next one (>= 0)."""
        self.ticks += 1
        self.due_s += self.period_s
        lag = now_s - self.due_s
        if lag > self.max_lag_s:
            self.skipped += math.ceil(lag / self.period_s - 1e-9)  # the due times in [due, now)
            self.resyncs += 1
            self.due_s = now_s
        return max(0.0, self.due_s - now_s)


def triggered_ticks(hb, arrived: threading.Event, period_s: float, step: Callable[[float], None]) -> None:
    """Until ``hb`` (a :class:`Heartbeat` or event) is set: ``step(now_s)`` as soon as ``arrived`` is set, but never
    sooner than 0.9 periods after the last tick (arrivals in between make one tick), and after 1.5 periods
    without an arrival. For a node that ticks on joint state (lowest latency: compute as soon as the state is
    there) and must still tick without it, to report that it is stale."""
    last = time.monotonic() - period_s
    while not hb.is_set():
        got = arrived.wait(timeout=max(0.0, last + 1.5 * period_s - time.monotonic()))
        now = time.monotonic()
        if got and now - last < 0.9 * period_s:
            hb.wait(last + 0.9 * period_s - now)
            now = time.monotonic()
        elif not got and now - last < 1.5 * period_s:
            continue
        arrived.clear()
        last = now
        step(now)


def await_newer(slots: tuple[Latest, ...], since_s: float, until_s: float, arrived: threading.Event,
                live_s: float, clock: Callable[[], float] = time.monotonic) -> bool:
    """Wait until every holder in ``slots`` holds a sample received after ``since_s`` (monotonic [s]), or until
    ``until_s``; ``arrived`` is an event the holders set (``Latest(arrived=...)``). No wait at all when any of
    them has received nothing for ``live_s`` (a dead or paused stream must not cost every tick the whole wait).
    True iff all are newer. For a node whose tick should use outputs computed from the very sample that
    triggered it (the ik waiting for the policy target of this joint state, instead of taking last tick's)."""

    def newest() -> tuple[bool, bool]:
        stamps = [s.stamp_s for s in slots]
        now = clock()
        if any(t is None or now - t > live_s for t in stamps):
            return False, False
        return all(t > since_s for t in stamps), True

    while True:
        arrived.clear()  # clear, then look: a sample landing in between sets it again, none is missed
        fresh, live = newest()
        if fresh or not live:
            return fresh
        left = until_s - clock()
        if left <= 0 or not arrived.wait(left):
            return newest()[0]


# ---------------------------------------------------------------------------------------------- supervision
class Heartbeat:
    """What a supervised worker runs on: the node's stop event, whose ``is_set()`` and ``wait()`` also
    mark the worker alive (see the module docstring); ``beat()`` for loops that block elsewhere."""

    def __init__(self, stop: threading.Event, clock: Callable[[], float] = time.monotonic):
        self._stop, self._clock = stop, clock
        self.last_s = clock()

    def beat(self) -> None:
        self.last_s = self._clock()

    def is_set(self) -> bool:
        self.beat()
        return self._stop.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        self.beat()
        stopped = self._stop.wait(timeout)
        self.beat()
        return stopped

    def set(self) -> None:
        self._stop.set()


@dataclass
class _Worker:
    name: str
    target: Callable[[Heartbeat], None]
    on_crash: OnCrash
    deadline_s: float | None
    heartbeat: Heartbeat
    setup: Callable[[], None] | None = None
    thread: threading.Thread | None = None
    crashes: list[float] = field(default_factory=list)  # monotonic times of its crashes
    restarts: int = 0
    state: str = "new"  # new | running | backoff | done | failed


class Supervisor:
    """Runs workers in threads, restarts or escalates their crashes and tells which are stalled.

    No Zenoh: ``report(level, kind, message)`` is where its events go (the node publishes them); time comes
    from ``clock``, so stall detection is tested with a scripted clock."""

    def __init__(self, stop: threading.Event, report: Callable[[str, str, str], None],
                 clock: Callable[[], float] = time.monotonic, backoff_s: tuple[float, float] = (0.1, 5.0),
                 max_restarts: int = 5, restart_window_s: float = 60.0, service: str = ""):
        self.stop, self.report, self.clock = stop, report, clock
        self.backoff_s, self.max_restarts, self.restart_window_s = backoff_s, max_restarts, restart_window_s
        self.service = service
        self.exit_code = 0
        self.workers: dict[str, _Worker] = {}
        self._stalled: dict[str, float] = {}  # worker -> seconds since its last beat, as last reported
        self._lock = threading.Lock()

    def add(self, name: str, target: Callable[[Heartbeat], None], on_crash: OnCrash = "restart",
            deadline_s: float | None = None, setup: Callable[[], None] | None = None) -> Heartbeat:
        """Register ``target(heartbeat)``; it runs from :meth:`start` (or at once if already started).
        ``setup()`` runs in the worker's own thread before ``target``, and again before each restart (a crash in it
        is the worker's crash): per-thread settings, such as a nice value or torch's thread count."""
        if name in self.workers:
            raise ValueError(f"worker {name!r} is already registered")
        if on_crash not in ("restart", "exit"):
            raise ValueError(f"on_crash must be 'restart' or 'exit', got {on_crash!r}")
        if deadline_s is not None and deadline_s <= 0:
            raise ValueError(f"deadline_s must be > 0, got {deadline_s}")
        w = _Worker(name, target, on_crash, deadline_s, Heartbeat(self.stop, self.clock), setup)
        self.workers[name] = w
        return w.heartbeat

    def start(self) -> None:
        for w in self.workers.values():
            if w.thread is None:
                w.heartbeat.beat()  # the deadline counts from the start
                w.thread = threading.Thread(target=self._run, args=(w,), name=f"{self.service}-{w.name}",
                                            daemon=True)
                w.state = "running"
                w.thread.start()

    def _run(self, w: _Worker) -> None:
        while not self.stop.is_set():
            try:
                if w.setup is not None:
                    w.setup()
                w.target(w.heartbeat)
            except Exception as exc:
                log.exception("%s: worker %s crashed", self.service, w.name)
                delay = self._crashed(w, exc)
                if delay is None:
                    return
                w.state = "backoff"
                if self.stop.wait(delay):
                    break
                w.restarts += 1
                w.state = "running"
                w.heartbeat.beat()
                continue
            except SystemExit as exc:  # a worker may end the process on purpose, with its own code
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
                if code:
                    self._fail(w, code, f"worker {w.name!r} exited with {code}: {exc.code}")
                    return
            if not self.stop.is_set():
                log.info("%s: worker %s finished: stopping", self.service, w.name)
                self.stop.set()
            break
        w.state = "done"

    def _crashed(self, w: _Worker, exc: Exception) -> float | None:
        """Report a crash; the back-off before the restart [s], or None if the node must end."""
        now = self.clock()
        w.crashes = [t for t in w.crashes if now - t < self.restart_window_s] + [now]
        reason = f"worker {w.name!r} crashed: {describe(exc)}"
        if w.on_crash == "exit" or len(w.crashes) > self.max_restarts:
            why = "" if w.on_crash == "exit" else f" ({len(w.crashes)} crashes in {self.restart_window_s:g} s)"
            self._fail(w, EXIT_CRASHED, f"{reason}{why}; ending the process (exit {EXIT_CRASHED}) so that it is "
                                        "restarted")
            return None
        delay = min(self.backoff_s[1], self.backoff_s[0] * 2 ** (len(w.crashes) - 1))
        self.report("error", "worker_crashed", f"{reason}; restarting it in {delay:.1f} s "
                                               f"(restart {w.restarts + 1})")
        return delay

    def _fail(self, w: _Worker, code: int, message: str) -> None:
        w.state = "failed"
        with self._lock:
            if self.exit_code == 0:
                self.exit_code = code
        self.report("error", "worker_crashed", message)
        self.stop.set()

    def stalled(self, now_s: float | None = None) -> dict[str, float]:
        """Watched, running workers past their deadline -> seconds since their last beat."""
        now = self.clock() if now_s is None else now_s
        return {w.name: now - w.heartbeat.last_s for w in self.workers.values()
                if w.deadline_s is not None and w.state in ("running", "backoff")
                and now - w.heartbeat.last_s > w.deadline_s}

    def watch(self, now_s: float | None = None) -> bool | None:
        """Check the deadlines; report a change. True: all working again; False: now stalled; None: no change."""
        stalled = self.stalled(now_s)
        was = bool(self._stalled)
        if stalled and not was:
            self._stalled = stalled
            what = ", ".join(f"{n!r} {age:.2f} s since its last heartbeat (deadline "
                             f"{self.workers[n].deadline_s:g} s)" for n, age in sorted(stalled.items()))
            self.report("error", "stalled", f"{what}; liveliness withdrawn until it recovers")
            return False
        if was and not stalled:
            names = ", ".join(repr(n) for n in sorted(self._stalled))
            self._stalled = {}
            self.report("info", "recovered", f"{names} beating in time again; liveliness restored")
            return True
        if stalled:
            self._stalled = stalled
        return None

    @property
    def working(self) -> bool:
        return not self._stalled

    def join(self, timeout_s: float = 2.0) -> None:
        deadline = time.monotonic() + timeout_s
        for w in self.workers.values():
            if w.thread is not None and w.thread is not threading.current_thread():
                w.thread.join(timeout=max(0.0, deadline - time.monotonic()))
                if w.thread.is_alive():
                    log.warning("%s: worker %s did not stop in time", self.service, w.name)

    def snapshot(self) -> dict[str, dict]:
        """Per worker: state, restarts, seconds since the last beat, deadline (for status queryables)."""
        now = self.clock()
        return {w.name: {"state": w.state, "restarts": w.restarts, "beat_age_s": round(now - w.heartbeat.last_s, 3),
                         "deadline_s": w.deadline_s, "on_crash": w.on_crash} for w in self.workers.values()}


# ---------------------------------------------------------------------------------------------- the node
class Node:
    """One process on the bus: opens the Zenoh session (``cobotguard.bus.BusConfig``), publishes events
    (``bus.Events``, one ``bus.EventBudget``), declares ``alive/<name>`` while its workers work, stops on
    SIGINT / SIGTERM or ``stop``, and supervises its workers (module docstring).

    ``alive=False`` for tools that are clients of the system rather than services (replay, rerun).
    ``session``: use this session instead of opening one (tests; it is not closed by the node).
    ``join_timeout_s``: how long stopping waits for the workers (the recorder's writer finishes its file)."""

    def __init__(self, name: str, bus, *, mode: str = "peer", alive: bool = True, stop: threading.Event | None = None,
                 session=None, budget=None, watch_period_s: float = 0.1, join_timeout_s: float = 2.0,
                 supervisor: Supervisor | None = None):
        from cobotguard.bus import Events, open_session

        self.name, self.bus, self.mode, self.alive = name, bus, mode, alive
        self.keys = bus.keys
        self.stop = stop or threading.Event()
        self._own_session = session is None
        self.session = open_session(bus, mode) if session is None else session
        self.events = Events(self.session, self.keys, name, budget)
        self.supervisor = supervisor or Supervisor(self.stop, self.events.publish, service=name)
        self.watch_period_s, self.join_timeout_s = watch_period_s, join_timeout_s
        self.token = None
        self._declared: list = []

    # ---------------------------------------------------------------- context
    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop, join the workers, withdraw the token, undeclare, close the session (idempotent)."""
        self.stop.set()
        self._set_token(False)
        self.supervisor.join(self.join_timeout_s)
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:  # already gone with a closing session
                pass
        self._declared.clear()
        if self._own_session and self.session is not None:
            self.session.close()
            self.session = None

    # ---------------------------------------------------------------- inputs
    def latest(self, key: str, decode: Callable[[bytes], tuple[T, int]], kind: str,
               arrived: threading.Event | None = None, lock: threading.Lock | None = None) -> Latest[T]:
        """Subscribe ``key`` into a :class:`Latest` holder (bad samples: ``error`` events of ``kind``)."""
        holder: Latest[T] = Latest(decode, kind, self.events.error, arrived, lock)
        self._declared.append(self.session.declare_subscriber(key, holder))
        return holder

    def subscribe(self, key: str, callback: Callable, kind: str = "callback_error"):
        """Subscribe with ``callback(sample)``; an exception it raises becomes an ``error`` event of ``kind``
        instead of a line in Zenoh's log that nobody reads."""
        sub = self.session.declare_subscriber(key, self.guard(callback, kind))
        self._declared.append(sub)
        return sub

    def queryable(self, key: str, answer: Callable[[bytes | None], dict], kind: str = "query_error"):
        """Answer queries on ``key`` with ``answer(payload or None) -> JSON dict``; if it raises, the reply
        is ``{"ok": false, "error": ...}`` and an ``error`` event of ``kind`` is published."""
        from cobotguard.bus import reply_json

        def cb(query) -> None:
            payload = None if query.payload is None else query.payload.to_bytes()
            try:
                out = answer(payload)
            except Exception as exc:
                log.exception("%s: query %s failed", self.name, key)
                self.events.error(kind, f"query {key} failed: {describe(exc)}")
                out = {"ok": False, "error": describe(exc)}
            reply_json(query, out)

        q = self.session.declare_queryable(key, cb)
        self._declared.append(q)
        return q

    def guard(self, callback: Callable, kind: str) -> Callable:
        def cb(*args) -> None:
            try:
                callback(*args)
            except Exception as exc:
                self.events.error(kind, describe(exc))

        return cb

    # ---------------------------------------------------------------- workers
    def worker(self, name: str, target: Callable[[Heartbeat], None], *, on_crash: OnCrash = "restart",
               deadline_s: float | None = None, setup: Callable[[], None] | None = None) -> Heartbeat:
        """Run ``target(heartbeat)`` in a supervised thread (from :meth:`run`). ``heartbeat`` stands in for
        the stop event; ``deadline_s``: the longest it may go without a beat before the node is stalled;
        ``setup()``: per-thread settings, in that thread before ``target`` (:meth:`Supervisor.add`)."""
        return self.supervisor.add(name, target, on_crash, deadline_s, setup)

    def loop(self, name: str, period_s: float, step: Callable[[float], None], *, on_crash: OnCrash = "restart",
             deadline_s: float | None = None, max_lag_s: float = 0.0,
             setup: Callable[[], None] | None = None) -> Heartbeat:
        """A deadline-paced worker: ``step(now_s)`` every ``period_s`` (:class:`Pacer` with ``max_lag_s``),
        one beat per tick; ``deadline_s`` defaults to 10 periods, at least 0.5 s; ``setup`` as in :meth:`worker`."""
        deadline = max(10 * period_s, 0.5) if deadline_s is None else deadline_s

        def run(hb: Heartbeat) -> None:
            pacer = Pacer(period_s, time.monotonic(), max_lag_s)
            while not hb.is_set():
                step(time.monotonic())
                now = time.monotonic()
                resyncs = pacer.resyncs
                wait = pacer.advance(now)
                if pacer.resyncs != resyncs and max_lag_s > 0:
                    log.warning("%s: %s loop more than %.0f ms behind its schedule; resyncing (%d ticks skipped "
                                "so far)", self.name, name, 1e3 * max_lag_s, pacer.skipped)
                hb.wait(wait)

        return self.supervisor.add(name, run, on_crash, deadline, setup)

    # ---------------------------------------------------------------- running
    def _set_token(self, up: bool) -> None:
        if up and self.token is None and self.alive and self.session is not None:
            from cobotguard.bus import declare_alive

            self.token = declare_alive(self.session, self.keys, self.name)
        elif not up and self.token is not None:
            token, self.token = self.token, None
            try:
                token.undeclare()
            except Exception as exc:  # the session may be closing
                log.debug("token undeclare: %s", exc)

    def run(self, handle_signals: bool = True) -> int:
        """Start the workers, declare liveliness, watch the deadlines until stopped; then tear down.
        Returns the process exit code: 0, or :data:`EXIT_CRASHED` after a fatal worker crash."""
        if handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.stop.set())
        self.supervisor.start()
        self._set_token(True)
        try:
            while not self.stop.wait(self.watch_period_s):
                change = self.supervisor.watch()
                if change is not None:
                    self._set_token(change)
        finally:
            self.close()
        return self.supervisor.exit_code
