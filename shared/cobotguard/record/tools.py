"""Bus tools users of bus-based robotics expect: ``hz`` (rate and jitter), ``echo`` (decode and print),
``list`` (keys seen, with their types and rates).

    cobotguard hz state/joints [--window-s 5] [--seconds 10]
    cobotguard echo control/joint_command [--count 3] [--full]
    cobotguard list [--seconds 3] [--json]

A KEY not starting with ``cobotguard/`` is relative to ``cobotguard/<robot>/`` (``COBOTGUARD_ROBOT``).
Decoding follows the interface table (``keys.TABLE``): protobuf streams print as JSON (bytes fields as
``<N bytes>`` unless ``--full``), JSON keys as they are. Pure parts (:class:`RateMeter`, :func:`format_message`,
:class:`KeyCatalog`) have no Zenoh; the ``*_main`` shells subscribe and print.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import tyro

from cobotguard.interface import messages as M
from cobotguard.interface.keys import attr_of
from cobotguard.interface.payload import load_json
from cobotguard.record.channels import OCTET_STREAM, header_of, spec_for, table_row


class RateMeter:
    """Arrival times (s, monotonic) of one key over a sliding window -> rate and jitter."""

    def __init__(self, window_s: float = 5.0):
        self.window_s = window_s
        self.t: deque[float] = deque()
        self.seq: deque[int] = deque()
        self.total = 0

    def add(self, t_s: float, seq: int | None = None) -> None:
        self.t.append(t_s)
        if seq is not None:
            self.seq.append(seq)
        self.total += 1
        while self.t and self.t[0] < t_s - self.window_s:
            self.t.popleft()
        while len(self.seq) > len(self.t):
            self.seq.popleft()

    def stats(self) -> dict:
        """``rate_hz`` = (n - 1) / span; ``jitter_ms`` = std of the inter-arrival periods; ``missed`` = seq gaps."""
        n = len(self.t)
        if n < 2:
            return {"n": n, "rate_hz": 0.0}
        t = np.asarray(self.t)
        dt = np.diff(t)
        out = {"n": n, "rate_hz": (n - 1) / float(t[-1] - t[0]), "period_ms": float(dt.mean() * 1e3),
               "jitter_ms": float(dt.std() * 1e3), "min_ms": float(dt.min() * 1e3), "max_ms": float(dt.max() * 1e3)}
        if len(self.seq) >= 2:
            s = np.asarray(self.seq, dtype=np.int64)
            out["missed"] = int(np.clip(np.diff(s) - 1, 0, None).sum())
        return out


def format_stats(key: str, s: dict) -> str:
    if s.get("n", 0) < 2:
        return f"{key}: no messages (n={s.get('n', 0)})"
    line = (f"{key}: {s['rate_hz']:.2f} Hz  period {s['period_ms']:.2f} ms  jitter {s['jitter_ms']:.2f} ms  "
            f"min {s['min_ms']:.2f} max {s['max_ms']:.2f} ms  n={s['n']}")
    return line + (f"  missed {s['missed']}" if "missed" in s else "")


def _bytes_to_summary(obj, full: bool):
    if isinstance(obj, dict):
        return {k: _bytes_to_summary(v, full) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_bytes_to_summary(v, full) for v in obj]
    if isinstance(obj, (bytes, bytearray)):
        return obj.hex() if full else f"<{len(obj)} bytes>"
    return obj


def decode(key: str, payload: bytes, full: bool = False):
    """Payload of ``key`` -> a JSON-able object (protobuf via the TABLE mapping, JSON as is)."""
    spec = spec_for(key, payload)
    if spec is None:
        return None
    if spec.message_encoding == "protobuf":
        msg = M.decode(M.message_class(spec.message), payload)
        out = {}
        for fd, value in msg.ListFields():
            if fd.is_repeated:
                value = list(value)
            elif fd.message_type is not None:  # the header
                value = {f.name: v for f, v in value.ListFields()}
            out[fd.name] = value
        return _bytes_to_summary(out, full)
    if spec.message_encoding == "json":
        return load_json(payload, attr_of(key) or "events", ValueError)  # ValueError, never RecursionError
    return _bytes_to_summary(payload, full)


def format_message(key: str, payload: bytes, full: bool = False) -> str:
    try:
        return f"{key}: {json.dumps(decode(key, payload, full))}"
    except (M.DecodeError, ValueError) as exc:
        return f"{key}: <undecodable {len(payload)} bytes: {exc}>"


@dataclass
class KeyStats:
    key: str
    type: str
    kind: str
    meter: RateMeter = field(default_factory=lambda: RateMeter(1e9))
    bytes: int = 0


class KeyCatalog:
    """Keys seen on the bus: type (from the interface table or the payload), count, rate, size."""

    def __init__(self):
        self.keys: dict[str, KeyStats] = {}
        self._lock = threading.Lock()

    def add(self, key: str, payload: bytes, t_s: float) -> None:
        with self._lock:
            st = self.keys.get(key)
            if st is None:
                row, spec = table_row(key), spec_for(key, payload)
                if spec is None:
                    typ = "-"
                elif spec.message_encoding == "protobuf":
                    typ = spec.message
                else:
                    typ = "json" if spec.message_encoding == "json" else OCTET_STREAM
                st = self.keys[key] = KeyStats(key, typ, row[2] if row else "-")
            h = header_of(payload) if st.type in M.SCHEMAS else None
            st.meter.add(t_s, None if h is None else h[0])
            st.bytes += len(payload)

    def rows(self) -> list[dict]:
        with self._lock:
            out = []
            for k in sorted(self.keys):
                st = self.keys[k]
                s = st.meter.stats()
                out.append({"key": k, "type": st.type, "kind": st.kind, "count": st.meter.total,
                            "rate_hz": round(s["rate_hz"], 2), "bytes_per_msg": st.bytes // max(1, st.meter.total)})
            return out


def format_rows(rows: list[dict], tokens: list[str]) -> str:
    lines = [f"{'key':<48} {'type':<14} {'kind':<8} {'count':>7} {'rate Hz':>9} {'bytes':>8}"]
    for r in rows:
        lines.append(f"{r['key']:<48} {r['type']:<14} {r['kind']:<8} {r['count']:>7} {r['rate_hz']:>9.2f} "
                     f"{r['bytes_per_msg']:>8}")
    lines += [f"{t:<48} {'-':<14} {'token':<8}" for t in tokens]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- shells
def _full_key(key: str, robot: str) -> str:
    return key if key.startswith("cobotguard/") else f"cobotguard/{robot}/{key.lstrip('/')}"


def _session():
    from cobotguard.bus import BusConfig, open_session

    cfg = BusConfig.from_env()
    return cfg, open_session(cfg)


def _run_for(seconds: float, stop: threading.Event, tick_s: float, on_tick) -> None:
    t_end = time.monotonic() + seconds if seconds > 0 else float("inf")
    try:
        while not stop.is_set() and time.monotonic() < t_end:
            stop.wait(min(tick_s, max(0.0, t_end - time.monotonic())))
            on_tick()
    except KeyboardInterrupt:
        pass


@dataclass(frozen=True)
class HzArgs:
    key: tyro.conf.Positional[str]
    """key or key expression (relative to cobotguard/<robot>/ unless it starts with cobotguard/)"""
    window_s: float = 5.0
    """sliding window of the statistics [s]"""
    seconds: float = 0.0
    """exit after this long (0 = until Ctrl-C)"""
    print_every_s: float = 1.0


def hz_main(argv: list[str] | None = None) -> int:
    args = tyro.cli(HzArgs, args=argv, description="rate and jitter of a key")
    cfg, session = _session()
    key = _full_key(args.key, cfg.robot)
    meters: dict[str, RateMeter] = {}
    lock = threading.Lock()

    def on_sample(s) -> None:
        now, k, payload = time.monotonic(), str(s.key_expr), s.payload.to_bytes()
        h = header_of(payload)
        with lock:
            meters.setdefault(k, RateMeter(args.window_s)).add(now, None if h is None else h[0])

    def report() -> None:
        with lock:
            lines = [format_stats(k, m.stats()) for k, m in sorted(meters.items())] or [f"{key}: no messages"]
        print("\n".join(lines), flush=True)

    sub = session.declare_subscriber(key, on_sample)
    _run_for(args.seconds, threading.Event(), args.print_every_s, report)
    sub.undeclare()
    session.close()
    return 0


@dataclass(frozen=True)
class EchoArgs:
    key: tyro.conf.Positional[str]
    """key or key expression (relative to cobotguard/<robot>/ unless it starts with cobotguard/)"""
    count: int = 0
    """exit after this many messages (0 = no limit)"""
    seconds: float = 0.0
    """exit after this long (0 = until Ctrl-C or --count)"""
    full: bool = False
    """print bytes fields (images, voxels) as hex instead of their size"""


def echo_main(argv: list[str] | None = None) -> int:
    args = tyro.cli(EchoArgs, args=argv, description="decode and print the messages of a key")
    cfg, session = _session()
    key = _full_key(args.key, cfg.robot)
    done, n = threading.Event(), [0]
    lock = threading.Lock()

    def on_sample(s) -> None:
        with lock:
            if done.is_set():
                return
            print(format_message(str(s.key_expr), s.payload.to_bytes(), args.full), flush=True)
            n[0] += 1
            if args.count and n[0] >= args.count:
                done.set()

    sub = session.declare_subscriber(key, on_sample)
    _run_for(args.seconds, done, 0.1, lambda: None)
    sub.undeclare()
    session.close()
    return 0 if n[0] or not args.count else 1


@dataclass(frozen=True)
class ListArgs:
    seconds: float = 3.0
    """listen this long [s]"""
    key_expr: str = ""
    """what to watch; default cobotguard/<robot>/**"""
    json: bool = False
    """print JSON instead of a table"""


def list_main(argv: list[str] | None = None) -> int:
    args = tyro.cli(ListArgs, args=argv, description="keys seen on the bus with their types and rates")
    cfg, session = _session()
    cat = KeyCatalog()
    expr = args.key_expr or cfg.keys.everything
    sub = session.declare_subscriber(expr, lambda s: cat.add(str(s.key_expr), s.payload.to_bytes(),
                                                             time.monotonic()))
    _run_for(args.seconds, threading.Event(), 0.2, lambda: None)
    sub.undeclare()
    tokens = sorted(str(r.ok.key_expr) for r in session.liveliness().get(cfg.keys.alive_all, timeout=1.0)
                    if r.ok is not None)
    session.close()
    rows = cat.rows()
    print(json.dumps({"keys": rows, "tokens": tokens}, indent=2) if args.json else format_rows(rows, tokens))
    sys.stdout.flush()
    return 0
