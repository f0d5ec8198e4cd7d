"""The MCAP recorder core: Zenoh samples in, rotated MCAP files out (no Zenoh here; the shell feeds it).

- One channel per key, registered on its first sample with the schema of :mod:`cobotguard.record.channels`.
- Times: ``log_time`` = receive time (``time.time_ns()`` in the subscriber callback), ``publish_time`` =
  ``header.stamp_ns`` of protobuf streams (``stamp_ns`` of JSON events), else the receive time; the MCAP
  ``sequence`` field carries ``header.seq``.
- Crash safety: small chunks (``chunk_bytes``, default 256 KiB) each written to the OS as soon as it is
  full, and a forced chunk at least every ``flush_interval_s``; a SIGKILL then loses at most the chunk in
  progress and leaves a file that ``mcap``'s streaming reader reads up to the last complete chunk
  (:func:`read_messages` does that; :func:`recover` rewrites it with an index).
- Rotation by size and/or duration; each file is finished with the summary (schemas, channels,
  statistics, chunk and message indexes) so it is seekable on its own.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from cobotguard.record.channels import ChannelSpec, header_of, json_stamp_ns, spec_for

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


@dataclass(frozen=True)
class RecorderConfig:
    out_dir: Path = Path("runs/record")
    """directory of the MCAP files (created if missing)"""
    name: str = "cobotguard"
    """file name prefix: ``<name>_<YYYYmmdd-HHMMSS>_<index>.mcap``"""
    max_bytes: int = 512 * 2**20
    """rotate after this many bytes per file (0 = never)"""
    max_seconds: float = 0.0
    """rotate after this many seconds per file (0 = never)"""
    chunk_bytes: int = 256 * 2**10
    """MCAP chunk size: a kill loses at most the chunk in progress"""
    flush_interval_s: float = 1.0
    """force a chunk out at least this often, so low-rate keys are on disk within this time"""
    compression: str = "zstd"
    """chunk compression: zstd | lz4 | none"""

    def __post_init__(self) -> None:
        if self.compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {self.compression!r}")
        if self.max_bytes < 0 or self.max_seconds < 0:
            raise ValueError("max_bytes and max_seconds must be >= 0 (0 = no rotation)")
        if self.chunk_bytes <= 0 or self.flush_interval_s <= 0:
            raise ValueError("chunk_bytes and flush_interval_s must be > 0")


class _FlushingFile:
    """A binary file whose every write reaches the OS at once. The MCAP writer only writes whole records
    (a chunk, its message index, ...), so unbuffered writes cost one syscall per chunk and a SIGKILL can
    only cut the record being written, never leave good chunks in a Python buffer."""

    def __init__(self, path: Path):
        self._f = open(path, "wb", buffering=0)  # noqa: SIM115 (closed by close())
        self.written = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:  # raw writes may be partial
            n = self._f.write(view)
            view = view[n:]
        self.written += len(data)
        return len(data)

    def tell(self) -> int:
        return self.written

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._f.close()


@dataclass
class ChannelStats:
    key: str
    message_encoding: str
    schema: str
    messages: int = 0
    bytes: int = 0


@dataclass
class _File:
    path: Path
    stream: _FlushingFile
    writer: Writer
    started_ns: int
    channel_ids: dict[str, int] = field(default_factory=dict)
    schema_ids: dict[str, int] = field(default_factory=dict)
    messages: int = 0


class McapRecorder:
    """Writes samples to rotated MCAP files. Not thread safe: one thread calls write/tick/close."""

    def __init__(self, cfg: RecorderConfig, metadata: dict[str, str] | None = None):
        self.cfg = cfg
        self.metadata = dict(metadata or {})
        self._specs: dict[str, ChannelSpec | None] = {}
        self._file: _File | None = None
        self._index = 0
        self._last_flush_ns = 0
        self.files: list[Path] = []
        self.channels: dict[str, ChannelStats] = {}
        self.messages = 0
        self.bytes = 0
        self.started_ns = 0

    # ------------------------------------------------------------------ files
    def _open(self, now_ns: int) -> _File:
        self.cfg.out_dir.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now_ns / 1e9))
        path = self.cfg.out_dir / f"{self.cfg.name}_{stamp}_{self._index:03d}.mcap"
        self._index += 1
        stream = _FlushingFile(path)
        w = Writer(stream, chunk_size=self.cfg.chunk_bytes, compression=_COMPRESSION[self.cfg.compression])
        w.start(profile="", library="cobotguard-recorder")
        if self.metadata:
            w.add_metadata("cobotguard", {k: str(v) for k, v in self.metadata.items()})
        self.files.append(path)
        self._last_flush_ns = now_ns
        if not self.started_ns:
            self.started_ns = now_ns
        return _File(path, stream, w, now_ns)

    def _finish(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            f.writer.finish()  # last chunk + summary: schemas, channels, statistics, chunk/message indexes
            f.stream.close()

    def _rotate_due(self, f: _File, now_ns: int) -> bool:
        c = self.cfg
        # Rotate only on a file that already holds a message: never leave an empty file behind.
        if f.messages == 0:
            return False
        if c.max_bytes and f.stream.written + c.chunk_bytes >= c.max_bytes:
            return True
        return bool(c.max_seconds and now_ns - f.started_ns >= c.max_seconds * 1e9)

    @property
    def path(self) -> Path | None:
        return None if self._file is None else self._file.path

    # ------------------------------------------------------------------ samples
    def _channel(self, f: _File, key: str, spec: ChannelSpec) -> int:
        cid = f.channel_ids.get(key)
        if cid is None:
            sid = 0
            if spec.schema_name:
                sid = f.schema_ids.get(spec.schema_name, 0)
                if not sid:
                    sid = f.writer.register_schema(spec.schema_name, spec.schema_encoding, spec.schema_data)
                    f.schema_ids[spec.schema_name] = sid
            cid = f.writer.register_channel(key, spec.message_encoding, sid, {"kind": spec.message or "unknown"})
            f.channel_ids[key] = cid
        return cid

    def write(self, key: str, payload: bytes, log_time_ns: int) -> bool:
        """Record one sample received at ``log_time_ns``; False if the key is not recorded (a token)."""
        if key not in self._specs:
            self._specs[key] = spec_for(key, payload)
        spec = self._specs[key]
        if spec is None:
            return False
        f = self._file
        if f is not None and self._rotate_due(f, log_time_ns):
            self._finish()
            f = None
        if f is None:
            f = self._file = self._open(log_time_ns)
        publish_ns, seq = log_time_ns, 0
        if spec.message_encoding == "protobuf":
            h = header_of(payload)
            if h is not None and h[1] > 0:
                seq, publish_ns = h[0], h[1]
        elif spec.message_encoding == "json" and spec.message == "events":
            publish_ns = json_stamp_ns(payload) or log_time_ns
        cid = self._channel(f, key, spec)
        f.writer.add_message(cid, log_time_ns, payload, publish_ns, sequence=seq & 0xFFFFFFFF)
        f.messages += 1
        st = self.channels.get(key)
        if st is None:
            st = self.channels[key] = ChannelStats(key, spec.message_encoding, spec.schema_name)
        st.messages += 1
        st.bytes += len(payload)
        self.messages += 1
        self.bytes += len(payload)
        self.tick(log_time_ns)
        return True

    def tick(self, now_ns: int) -> None:
        """Force the chunk in progress to disk if ``flush_interval_s`` passed (call it also when idle)."""
        f = self._file
        if f is not None and now_ns - self._last_flush_ns >= self.cfg.flush_interval_s * 1e9:
            f.writer.flush()
            self._last_flush_ns = now_ns

    def close(self) -> None:
        self._finish()

    def status(self) -> dict:
        return {
            "path": None if self.path is None else str(self.path),
            "files": [str(p) for p in self.files],
            "messages": self.messages,
            "bytes": self.bytes,
            "started_ns": self.started_ns,
            "channels": {k: {"messages": s.messages, "bytes": s.bytes, "encoding": s.message_encoding,
                             "schema": s.schema} for k, s in sorted(self.channels.items())},
        }


# ---------------------------------------------------------------------- reading back
def has_summary(path: Path) -> bool:
    """True iff the file ends with a footer and a summary (a finished recording)."""
    with open(path, "rb") as f:
        try:
            return make_reader(f).get_summary() is not None
        except (McapError, ValueError, EOFError):
            return False


def read_messages(path: Path, topics: list[str] | None = None) -> Iterator[tuple]:
    """(schema, channel, message) of every message in log-time order; for an unfinished file (killed
    recorder) the records up to the last complete one, in file order, with ``mcap``'s streaming reader."""
    path = Path(path)
    if has_summary(path):
        with open(path, "rb") as f:
            yield from make_reader(f).iter_messages(topics=topics, log_time_order=True)
        return
    with open(path, "rb") as f:
        it = NonSeekingReader(f).iter_messages(topics=topics, log_time_order=False)
        while True:
            try:
                yield next(it)
            except StopIteration:
                return
            except (McapError, EOFError, ValueError, OSError, struct.error):
                return  # the record the kill cut: everything before it was yielded


def recover(src: Path, dst: Path) -> int:
    """Rewrite a killed recording ``src`` as a finished, indexed file ``dst``; returns the message count."""
    n = 0
    tmp = Path(dst).with_suffix(".partial")
    with open(tmp, "wb") as out:
        w = Writer(out, chunk_size=1 << 20)
        w.start(profile="", library="cobotguard-recorder (recovered)")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for schema, channel, msg in read_messages(src):
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                sid = schema_ids.get(schema.id, 0) if schema is not None else 0
                channel_ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid,
                                                             dict(channel.metadata))
            w.add_message(channel_ids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
            n += 1
        w.finish()
    os.replace(tmp, dst)  # dst appears only once complete
    return n


def recover_main(argv: list[str] | None = None) -> int:
    """``cobotguard recover SRC [DST]``: rewrite a killed recording as a finished, indexed MCAP file."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="cobotguard recover", description=recover_main.__doc__.split(": ", 1)[1])
    ap.add_argument("src", type=Path, help="the recording left by a killed recorder")
    ap.add_argument("dst", type=Path, nargs="?", help="output file (default: SRC with .recovered.mcap)")
    a = ap.parse_args(argv)
    if not a.src.is_file():
        print(f"cobotguard recover: no such file {a.src}", file=sys.stderr)
        return 2
    dst = a.dst or a.src.with_suffix(".recovered.mcap")
    n = recover(a.src, dst)
    print(f"recovered {n} messages into {dst}")
    return 0
