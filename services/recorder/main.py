"""Recorder service: Zenoh samples of a key expression -> rotated MCAP files (``services/recorder/README.md``).

Thin shell over :class:`cobotguard.record.control.Session` / :class:`cobotguard.record.writer.McapRecorder`,
run by a :class:`cobotguard.node.Node`. Threads: the Zenoh subscriber callback only stamps the receive time
and enqueues the bytes; one supervised ``writer`` worker owns the MCAP files (serialisation, compression,
disk); queryables answer start/stop/status. An exception in the writer ends the process (exit 70): the open
file's state is unknown, launch / compose restart the recorder, and ``cobotguard recover`` rewrites the file.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import tyro
import zenoh
from cobotguard.bus import BusConfig
from cobotguard.node import Node
from cobotguard.record.control import Session
from cobotguard.record.inbox import ByteBoundedInbox
from cobotguard.record.writer import RecorderConfig

log = logging.getLogger("cobotguard.recorder")
SERVICE = "recorder"


@dataclass(frozen=True)
class RecorderServiceConfig:
    recorder: RecorderConfig = RecorderConfig()
    key_expr: str = ""
    """what to record; default ``cobotguard/<robot>/**``"""
    autostart: bool = False
    """start recording at once (``cobotguard record`` sets it), else wait for ``recorder/start``"""
    seconds: float = 0.0
    """stop and exit after this long (0 = until SIGINT / SIGTERM)"""
    queue_max: int = 8192
    """samples buffered between the Zenoh callback and the writer thread; beyond it samples are dropped"""
    queue_max_bytes: int = 512 * 1024 * 1024
    """bytes buffered there (the payloads'); beyond it samples are dropped too (8192 depth frames of 1280 x 720
    would be 15 GB)"""
    writer_deadline_s: float = 5.0
    """the writer must come round at least this often [s], or the recorder withdraws its liveliness token"""


class RecorderService:
    def __init__(self, node: Node, bus: BusConfig, cfg: RecorderServiceConfig):
        self.session, self.keys, self.cfg = node.session, bus.keys, cfg
        self.events = node.events
        self.inbox = ByteBoundedInbox(cfg.queue_max, cfg.queue_max_bytes)
        self._sub: zenoh.Subscriber | None = None
        meta = {"robot": bus.robot, "service": SERVICE}
        self.rec = Session(cfg.recorder, cfg.key_expr or self.keys.everything, meta, self._subscribe,
                           self._unsubscribe)
        node.queryable(self.keys.recorder_start, self._start)
        node.queryable(self.keys.recorder_stop, self._stop)
        node.queryable(self.keys.recorder_status, lambda _: self.rec.status())

    # ---------------------------------------------------------------- Zenoh side (callbacks: tiny)
    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        if not self.inbox.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())):
            self.rec.dropped += 1

    def _subscribe(self, key_expr: str) -> None:
        self._sub = self.session.declare_subscriber(zenoh.KeyExpr(key_expr), self._on_sample)

    def _unsubscribe(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            sub.undeclare()
        self._drain()  # what arrived before the stop still goes into the file

    def _start(self, payload) -> dict:
        out = self.rec.start(payload)
        if out.get("ok"):
            self.events.info("recording_started", f"recording {self.rec.key_expr} to {out.get('path') or '-'}")
        return out

    def _stop(self, _payload) -> dict:
        out = self.rec.stop()
        if out.get("ok"):
            last = out["last"]
            self.events.info("recording_stopped", f"{last['messages']} messages in {', '.join(last['files'])}")
        return out

    # ---------------------------------------------------------------- writer thread
    def _drain(self) -> None:
        while (item := self.inbox.get_nowait()) is not None:
            self.rec.write(*item)

    def run(self, stop) -> None:
        """The writer worker (``stop``: the node's :class:`~cobotguard.node.Heartbeat`)."""
        while not stop.is_set():
            item = self.inbox.get(timeout_s=0.1)
            if item is not None:
                self.rec.write(*item)
            self.rec.tick()  # force a chunk out every flush_interval_s even when idle
        if self.rec.recorder is not None:
            self._stop(None)


def run(cfg: RecorderServiceConfig, bus: BusConfig, stop: threading.Event | None = None) -> int:
    # Stopping waits for the writer to finish the file (index, summary), however long that takes.
    with Node(SERVICE, bus, stop=stop, join_timeout_s=60.0) as node:
        svc = RecorderService(node, bus, cfg)
        if cfg.autostart:
            out = svc._start(None)
            if not out.get("ok"):
                log.error("recorder: %s", out.get("error"))
                return 1
        if cfg.seconds > 0:
            timer = threading.Timer(cfg.seconds, node.stop.set)
            timer.daemon = True  # a SIGTERM before it fires must not wait for it
            timer.start()
        node.worker("writer", svc.run, on_crash="exit", deadline_s=cfg.writer_deadline_s)
        log.info("recorder on %s (%s)", bus.keys.prefix, "recording" if cfg.autostart else "idle until start")
        return node.run()


def _serve(argv: list[str] | None, default: RecorderServiceConfig, description: str) -> int:
    cfg = tyro.cli(RecorderServiceConfig, args=argv, default=default, description=description)
    return run(cfg, BusConfig.from_env())


def main(argv: list[str] | None = None) -> int:
    """``cobotguard recorder``: the service, idle until ``recorder/start`` (or ``--autostart``)."""
    return _serve(argv, RecorderServiceConfig(), "cobotguard recorder service (MCAP)")


def record_main(argv: list[str] | None = None) -> int:
    """``cobotguard record``: record now, until Ctrl-C or ``--seconds``."""
    return _serve(argv, RecorderServiceConfig(autostart=True), "record the cobotguard bus to MCAP")
