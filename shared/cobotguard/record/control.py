"""Start / stop / status of a recording, as JSON in and out (the recorder's queryables), without Zenoh.

``cobotguard/<robot>/recorder/start`` payload (every field optional; an empty payload = all defaults)::

    {"key_expr": "cobotguard/indy7/**", "name": "run42", "max_bytes": 536870912, "max_seconds": 0}

``.../stop`` takes no payload; ``.../status`` neither. Every reply is a JSON object with ``ok`` (bool),
``recording`` (bool), ``error`` (on refusal) and the recorder's figures (:meth:`Session.status`).
A client chooses the file *name* prefix, never the directory: the service's ``--recorder.out-dir`` is the
only place it writes to.
"""

from __future__ import annotations

import dataclasses
import re
import threading
import time

from cobotguard.interface.commands import CommandError
from cobotguard.interface.payload import guarded, json_object
from cobotguard.record.writer import McapRecorder, RecorderConfig

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
START_FIELDS = ("key_expr", "name", "max_bytes", "max_seconds")


@guarded("recorder/start", CommandError)
def parse_start(payload: bytes | str | None, default_key_expr: str) -> tuple[str, dict]:
    """Start request -> (key expression, RecorderConfig overrides); :class:`CommandError` if malformed."""
    if payload in (None, b"", ""):
        return default_key_expr, {}
    obj = json_object(payload, "recorder_start", CommandError)
    unknown = set(obj) - set(START_FIELDS)
    if unknown:
        raise CommandError(f"recorder/start: unknown field(s) {sorted(unknown)}; known: {list(START_FIELDS)}")
    key_expr = obj.get("key_expr", default_key_expr)
    if not isinstance(key_expr, str) or not key_expr or key_expr.startswith("/") or key_expr.endswith("/"):
        raise CommandError(f"recorder/start: bad key_expr {key_expr!r}")
    over: dict = {}
    if "name" in obj:
        if not isinstance(obj["name"], str) or not _NAME.match(obj["name"]):
            raise CommandError("recorder/start: name must be 1-64 of [A-Za-z0-9_.-], starting alphanumeric")
        over["name"] = obj["name"]
    for f in ("max_bytes", "max_seconds"):
        if f in obj:
            v = obj[f]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise CommandError(f"recorder/start: {f} must be a number >= 0 (0 = no rotation)")
            over[f] = int(v) if f == "max_bytes" else float(v)
    return key_expr, over


class Session:
    """One recorder's state: at most one recording at a time. Thread safe (queryables and the writer
    thread share it); ``subscribe(key_expr)`` / ``unsubscribe()`` are the shell's Zenoh hooks."""

    def __init__(self, defaults: RecorderConfig, default_key_expr: str, metadata: dict[str, str],
                 subscribe=None, unsubscribe=None):
        self.defaults, self.default_key_expr, self.metadata = defaults, default_key_expr, metadata
        self._subscribe = subscribe or (lambda key_expr: None)
        self._unsubscribe = unsubscribe or (lambda: None)
        self.lock = threading.Lock()
        self.recorder: McapRecorder | None = None
        self.key_expr = ""
        self.last: dict | None = None  # status of the last finished recording
        self.dropped = 0

    def start(self, payload: bytes | str | None = None) -> dict:
        try:
            key_expr, over = parse_start(payload, self.default_key_expr)
        except CommandError as exc:
            return self.status(ok=False, error=str(exc))
        with self.lock:
            if self.recorder is not None:
                return self._status_locked(ok=False, error=f"already recording to {self.recorder.path}")
            cfg = dataclasses.replace(self.defaults, **over)
            self.recorder = McapRecorder(cfg, dict(self.metadata, key_expr=key_expr))
            self.key_expr = key_expr
            self.dropped = 0
        try:
            self._subscribe(key_expr)
        except Exception as exc:  # e.g. an invalid key expression for Zenoh
            with self.lock:
                self.recorder = None
            return self.status(ok=False, error=f"recorder/start: cannot subscribe to {key_expr!r}: {exc}")
        return self.status(ok=True)

    def stop(self) -> dict:
        self._unsubscribe()
        with self.lock:
            rec, self.recorder = self.recorder, None
            if rec is None:
                return self._status_locked(ok=False, error="not recording")
            rec.close()
            self.last = dict(rec.status(), key_expr=self.key_expr, dropped=self.dropped)
            return self._status_locked(ok=True)

    def write(self, key: str, payload: bytes, log_time_ns: int) -> None:
        with self.lock:
            if self.recorder is not None:
                self.recorder.write(key, payload, log_time_ns)

    def tick(self) -> None:
        with self.lock:
            if self.recorder is not None:
                self.recorder.tick(time.time_ns())

    def status(self, **extra) -> dict:
        with self.lock:
            return self._status_locked(**extra)

    def _status_locked(self, **extra) -> dict:
        out: dict = {"ok": True, "recording": self.recorder is not None}
        if self.recorder is not None:
            out.update(self.recorder.status(), key_expr=self.key_expr, dropped=self.dropped)
        out["last"] = self.last
        out.update(extra)
        return out
