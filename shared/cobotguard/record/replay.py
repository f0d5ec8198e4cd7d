"""Replay: publish MCAP recordings back onto the Zenoh keys with the original timing (or ``--rate`` faster).

    cobotguard replay runs/record/cobotguard_*.mcap [--rate 2] [--remap cobotguard/indy7/=cobotguard/replay/]
                      [--keys 'cobotguard/indy7/sensor/**'] [--exclude 'cobotguard/indy7/control/**'] [--loop]

Timing comes from each message's ``log_time`` (when the recorder received it), so a replay reproduces the
arrival pattern the consumers saw, jitter and drops included; payloads are the recorded bytes, headers
untouched (so ``origin_stamp_ns`` still names the recorded sensor frame). With ``--remap`` the recording
goes to another robot chunk, e.g. ``cobotguard/replay/``, where a second perception/ik started with
``COBOTGUARD_ROBOT=replay`` consumes it next to the live system. Several files (a rotated recording) are
merged in log-time order.
"""

from __future__ import annotations

import heapq
import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import tyro
from mcap.reader import make_reader

from cobotguard.record.writer import read_messages

log = logging.getLogger("cobotguard.replay")


@dataclass(frozen=True)
class Remap:
    """Key prefix rewrite ``src`` -> ``dst`` (``FROM=TO`` on the command line)."""

    src: str = ""
    dst: str = ""

    @staticmethod
    def parse(text: str) -> Remap:
        if not text:
            return Remap()
        if text.count("=") != 1:
            raise ValueError(f"remap must be FROM=TO (a key prefix each), got {text!r}")
        src, dst = text.split("=")
        if not src or not dst or any(c in src + dst for c in "*$?# "):
            raise ValueError(f"remap prefixes must be plain key prefixes, got {text!r}")
        return Remap(src, dst)

    def __call__(self, key: str) -> str:
        return self.dst + key[len(self.src):] if self.src and key.startswith(self.src) else key


def merged(paths: Iterable[Path], keep: Callable[[str], bool] = lambda key: True) -> Iterator[tuple[int, str, bytes]]:
    """(log_time_ns, key, payload) of every kept message of ``paths``, merged in log-time order."""
    def one(path: Path):
        for _, channel, msg in read_messages(path):
            if keep(channel.topic):
                yield msg.log_time, channel.topic, msg.data

    yield from heapq.merge(*(one(Path(p)) for p in paths), key=lambda m: m[0])


def recorded_keys(paths: Iterable[Path]) -> list[str]:
    """Every key (channel topic) of ``paths``: from the summary, or by a pass over an unfinished file."""
    keys: set[str] = set()
    for path in paths:
        with open(path, "rb") as f:
            try:
                summary = make_reader(f).get_summary()
            except Exception:  # no footer (a killed recorder): the streaming pass below
                summary = None
        if summary is not None:
            keys.update(c.topic for c in summary.channels.values())
        else:
            keys.update(c.topic for _, c, _ in read_messages(path))
    return sorted(keys)


def schedule(messages: Iterable[tuple[int, str, bytes]], rate: float,
             remap: Remap) -> Iterator[tuple[float, str, bytes]]:
    """-> (offset_s from the first message, remapped key, payload): offset = (log_time - t_first) / rate."""
    if rate <= 0:
        raise ValueError(f"rate must be > 0, got {rate}")
    t_first = None
    for t_ns, key, payload in messages:
        if t_first is None:
            t_first = t_ns
        yield (t_ns - t_first) / 1e9 / rate, remap(key), payload


def play(events: Iterable[tuple[float, str, bytes]], publish: Callable[[str, bytes], None],
         stop: threading.Event | None = None, clock: Callable[[], float] = time.monotonic,
         sleep: Callable[[float], None] = time.sleep) -> dict:
    """Publish each event at ``t_start + offset``; never bursts to catch up silently: lateness is reported."""
    stop = stop or threading.Event()
    t_start = clock()
    n, late = 0, []
    for offset, key, payload in events:
        if stop.is_set():
            break
        wait = t_start + offset - clock()
        if wait > 0:
            sleep(wait)
        elif wait < -1e-3:  # more than 1 ms behind schedule
            late.append(-wait)
        publish(key, payload)
        n += 1
    lateness_ms = sorted(x * 1e3 for x in late)
    return {"messages": n, "seconds": round(clock() - t_start, 3), "late": len(late),
            "late_max_ms": round(lateness_ms[-1], 3) if late else 0.0}


@dataclass(frozen=True)
class ReplayArgs:
    paths: tyro.conf.Positional[tuple[Path, ...]]
    """MCAP files (a rotated recording: all its files)"""
    rate: float = 1.0
    """playback speed: 1 = original timing, 2 = twice as fast"""
    remap: str = ""
    """key prefix rewrite FROM=TO, e.g. cobotguard/indy7/=cobotguard/replay/"""
    keys: tuple[str, ...] = ()
    """only keys matching these Zenoh key expressions (recorded names, before remapping); default all"""
    exclude: tuple[str, ...] = ()
    """drop keys matching these key expressions"""
    loop: bool = False
    """start over at the end, until Ctrl-C"""
    start_delay_s: float = 0.5
    """wait this long after declaring the publishers, so that subscribers' routes are in place"""


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(ReplayArgs, args=argv, description=__doc__.splitlines()[0])
    import zenoh

    from cobotguard.bus import BusConfig, command_publisher, stream_publisher
    from cobotguard.node import Node
    from cobotguard.record.channels import table_row

    remap = Remap.parse(args.remap)
    inc = [zenoh.KeyExpr(k) for k in args.keys]
    exc = [zenoh.KeyExpr(k) for k in args.exclude]

    def keep(key: str) -> bool:
        ke = zenoh.KeyExpr(key)
        return (not inc or any(i.intersects(ke) for i in inc)) and not any(e.intersects(ke) for e in exc)

    with Node("replay", BusConfig.from_env(), alive=False) as node:  # a client of the system: no token
        pubs: dict[str, zenoh.Publisher] = {}
        # Declare every publisher up front: the first put on a new publisher is slow.
        for key in recorded_keys(args.paths):
            if not keep(key):
                continue
            k = remap(key)
            if k not in pubs:
                row = table_row(key)
                kind = stream_publisher if row is not None and row[2] == "stream" else command_publisher
                pubs[k] = kind(node.session, k)

        def replay(stop) -> None:  # a supervised worker: when it returns, the node (and the command) ends
            if stop.wait(args.start_delay_s):
                return
            while True:
                report = play(schedule(merged(args.paths, keep), args.rate, remap), lambda k, p: pubs[k].put(p), stop)
                log.info("replayed %s", report)
                print(report, flush=True)
                if not args.loop or stop.is_set():
                    return

        node.worker("play", replay, on_crash="exit")
        return node.run()
