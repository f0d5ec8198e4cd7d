"""Zenoh plumbing shared by every service shell: session config, stream publishers, events, health.

Topology (docs/libraries.md): one router (our ``cobotguard router`` service, a Python Zenoh session in router
mode); every service is a *peer* that connects to it, multicast scouting off, gossip through the router.

Environment (read by :meth:`BusConfig.from_env`, never at import time):
- ``COBOTGUARD_ROBOT`` (default ``indy7``): the ``<robot>`` key chunk;
- ``COBOTGUARD_ZENOH_CONNECT`` (default ``tcp/127.0.0.1:7447``): comma-separated router endpoints;
- ``COBOTGUARD_ZENOH_LISTEN`` (peers: default ``tcp/127.0.0.1:0``; router: ``tcp/127.0.0.1:7447``).
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from cobotguard.interface.commands import event
from cobotguard.interface.keys import DEFAULT_ROBOT, Keys, attr_of
from cobotguard.interface.payload import load_json

log = logging.getLogger("cobotguard.bus")

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


def _split(value: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in value.split(",") if v.strip())


@dataclass(frozen=True)
class BusConfig:
    robot: str = DEFAULT_ROBOT
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)

    @staticmethod
    def from_env(router: bool = False) -> BusConfig:
        env = os.environ
        default_listen = DEFAULT_ROUTER if router else "tcp/127.0.0.1:0"
        return BusConfig(
            robot=env.get("COBOTGUARD_ROBOT", DEFAULT_ROBOT),
            connect=() if router else _split(env.get("COBOTGUARD_ZENOH_CONNECT", DEFAULT_ROUTER)),
            listen=_split(env.get("COBOTGUARD_ZENOH_LISTEN", default_listen)),
        )

    @property
    def keys(self) -> Keys:
        return Keys(self.robot)

    def zenoh_config(self, mode: str = "peer") -> zenoh.Config:
        # A config replaces Zenoh's defaults rather than merging: restate everything we rely on.
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if mode != "router":
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
            # Keep retrying the router forever: services may start before it, or outlive a restart.
            conf.insert_json5("connect/timeout_ms", "-1")
            conf.insert_json5("connect/exit_on_failure", "false")
        conf.insert_json5("scouting/multicast/enabled", "false")
        return conf


def open_session(cfg: BusConfig, mode: str = "peer") -> zenoh.Session:
    return zenoh.open(cfg.zenoh_config(mode))


def stream_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for a high-rate stream: drop rather than block, real-time priority, no batching."""
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME, express=True
    )


def command_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """Publisher for low-rate commands and events: reliable delivery (BLOCK), default priority."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


class EventBudget:
    """At most ``burst`` events of one kind per ``window_s``: a rogue publisher flooding bad samples must not
    flood ``events`` and the log at its own rate. Pure; thread-safe."""

    def __init__(self, burst: int = 10, window_s: float = 1.0):
        self.burst, self.window_s = burst, window_s
        self._windows: dict[str, list] = {}  # kind -> [window start, sent, suppressed]
        self._lock = threading.Lock()

    def admit(self, kind: str, now_s: float) -> tuple[bool, int, bool]:
        """(send this event?, events of this kind suppressed in its previous window, first suppressed one?)"""
        with self._lock:
            w = self._windows.get(kind)
            closed = 0
            if w is None or now_s - w[0] >= self.window_s:
                closed = 0 if w is None else w[2]
                w = self._windows[kind] = [now_s, 0, 0]
            if w[1] < self.burst:
                w[1] += 1
                return True, closed, False
            w[2] += 1
            return False, closed, w[2] == 1


class Events:
    """Publishes JSON events on ``<prefix>/events`` and logs them; keeps the last error. Each kind is
    limited to ``budget.burst`` events per second; the excess is counted and reported, not sent."""

    def __init__(self, session: zenoh.Session, keys: Keys, service: str, budget: EventBudget | None = None):
        self._pub = command_publisher(session, keys.events)
        self.service = service
        self.last_error: str | None = None
        self.budget = budget or EventBudget()
        self._log = logging.getLogger(f"cobotguard.{service}")

    def publish(self, level: str, kind: str, message: str, **extra) -> None:
        if level == "error":
            self.last_error = message
        send, suppressed_before, first_suppressed = self.budget.admit(kind, time.monotonic())
        if not send:
            if first_suppressed:
                self._put("warn", "events_suppressed", f"more than {self.budget.burst} {kind!r} events in "
                          f"{self.budget.window_s:g} s: further ones are counted, not sent, until the window ends")
            return
        if suppressed_before:
            extra["suppressed_before"] = suppressed_before
            message = f"{message} ({suppressed_before} more {kind!r} events suppressed before this one)"
        self._put(level, kind, message, **extra)

    def _put(self, level: str, kind: str, message: str, **extra) -> None:
        getattr(self._log, {"error": "error", "warn": "warning"}.get(level, "info"))("%s: %s", kind, message)
        try:
            self._pub.put(event(self.service, level, kind, message, **extra))
        except zenoh.ZError as exc:  # the bus may be going down; the log line above stays
            log.warning("could not publish event: %s", exc)

    def error(self, kind: str, message: str, **extra) -> None:
        self.publish("error", kind, message, **extra)

    def info(self, kind: str, message: str, **extra) -> None:
        self.publish("info", kind, message, **extra)


@dataclass
class Health:
    """Which services are alive, from liveliness tokens (PUT = alive, DELETE = gone or crashed)."""

    keys: Keys
    alive: dict[str, bool] = field(default_factory=dict)
    on_change: Callable[[str, bool], None] | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _sub: object = None

    def attach(self, session: zenoh.Session) -> Health:
        self._sub = session.liveliness().declare_subscriber(self.keys.alive_all, self._on_sample, history=True)
        return self

    def _on_sample(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        up = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self.alive[name] = up
        if self.on_change is not None:
            self.on_change(name, up)

    def snapshot(self) -> dict[str, bool]:
        with self._lock:
            return dict(self.alive)


def declare_alive(session: zenoh.Session, keys: Keys, service: str) -> zenoh.LivelinessToken:
    return session.liveliness().declare_token(keys.alive_token(service))


def query_json(session: zenoh.Session, key: str, timeout_s: float = 2.0, payload: bytes | None = None) -> dict | None:
    """Ask a JSON queryable (optionally with a payload); first good reply as a dict, or None if nobody
    answered in ``timeout_s``. A get that finds no queryable returns at once (e.g. from a session that
    has just opened and has not yet learnt the routes), so it is asked again until the deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        remaining = deadline - time.monotonic()
        for reply in session.get(key, timeout=max(remaining, 0.01), payload=payload or None):
            if reply.ok is not None:
                try:
                    return load_json(reply.ok.payload.to_bytes(), attr_of(key) or "status", ValueError)
                except ValueError:  # malformed, too deep or over the limit: a hostile queryable
                    continue
        if deadline - time.monotonic() < 0.05:
            return None
        time.sleep(0.05)


def wait_matching(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Wait until some subscriber matches ``publisher`` (the routes are known): a put sent before that,
    e.g. right after a session opens, may reach nobody."""
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)
    return True


def reply_json(query: zenoh.Query, obj: dict) -> None:
    query.reply(query.key_expr, json.dumps(obj).encode())
