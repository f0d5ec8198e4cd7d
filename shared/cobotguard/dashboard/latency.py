"""Per-stage and end-to-end latency from message headers (``docs/interface.md``: seq, stamp_ns, origin_stamp_ns).

For a message received at ``recv_ns`` (the dashboard's ``time.time_ns()`` when Zenoh handed it over):
- *stage* latency = ``stamp_ns - origin_stamp_ns``: the time the producing stage took from the sensor frame
  it derives from (ik: joint state -> command; perception: depth frame -> voxels / critic);
- *end to end* = ``recv_ns - origin_stamp_ns``: sensor frame -> seen here (includes every hop and transport).
Sensor streams (joint state, depth) are their own origin, so only their transport (``recv - stamp``) is shown.
Stamps are wall clocks: across machines the numbers include their clock offset (use NTP/PTP).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

# stream name -> (label, is a derived stage). Order = display order (the data flow).
STREAMS: dict[str, tuple[str, bool]] = {
    "joint_state": ("joint state (sim/bridge)", False),
    "joint_command": ("joint command (ik)", True),
    "depth": ("depth frame (sim/bridge)", False),
    "voxels": ("voxels (perception)", True),
    "occupancy": ("occupancy (perception)", True),
    "critic": ("critic (perception)", True),
    "policy_target": ("policy target (policy)", True),
}


@dataclass(frozen=True)
class Summary:
    """Latency of one stream over the window [ms] and its receive rate [Hz]; stage is None for sensors."""

    stage_p50_ms: float | None
    stage_p99_ms: float | None
    e2e_p50_ms: float
    e2e_p99_ms: float
    rate_hz: float
    count: int


def percentiles_ms(values_ns, qs=(50.0, 99.0)) -> tuple[float, ...]:
    """Percentiles (linear interpolation, numpy's default) of nanosecond values, in milliseconds."""
    a = np.asarray(values_ns, dtype=np.float64) * 1e-6
    return tuple(float(v) for v in np.percentile(a, qs))


class LatencyTracker:
    """Sliding window (``window_s``, at most ``max_samples``) of header latencies per stream.

    ``record`` is called from the render thread with the receive time stashed by the Zenoh callback."""

    def __init__(self, window_s: float = 10.0, max_samples: int = 2000):
        self.window_ns = int(window_s * 1e9)
        self._samples: dict[str, deque] = {name: deque(maxlen=max_samples) for name in STREAMS}

    def record(self, stream: str, header, recv_ns: int) -> None:
        """Add one message's header (``seq``, ``stamp_ns``, ``origin_stamp_ns``) received at ``recv_ns``."""
        origin = header.origin_stamp_ns or header.stamp_ns
        self._samples[stream].append((recv_ns, header.stamp_ns - origin, recv_ns - origin))

    def summary(self, now_ns: int) -> dict[str, Summary]:
        """Streams seen within the window -> :class:`Summary` (streams with no sample are left out)."""
        out = {}
        for name, dq in self._samples.items():
            while dq and dq[0][0] < now_ns - self.window_ns:
                dq.popleft()
            if not dq:
                continue
            a = np.asarray(dq, dtype=np.int64)
            e50, e99 = percentiles_ms(a[:, 2])
            s50, s99 = percentiles_ms(a[:, 1]) if STREAMS[name][1] else (None, None)
            span_s = max((now_ns - a[0, 0]) * 1e-9, 1e-3)
            out[name] = Summary(s50, s99, e50, e99, len(a) / span_s if len(a) > 1 else 0.0, len(a))
        return out


def format_ms(ms: float | None) -> str:
    """``12.34`` -> ``"12.3"``, ``0.042`` -> ``"0.04"``, ``250.4`` -> ``"250"``, None -> ``"–"`` (ms implied)."""
    if ms is None:
        return "–"
    if abs(ms) >= 100:
        return f"{ms:.0f}"
    if abs(ms) >= 1:
        return f"{ms:.1f}"
    return f"{ms:.2f}"


def latency_markdown(summaries: dict[str, Summary], rates_hz: dict[str, float] | None = None) -> str:
    """A markdown table: stream | rate | stage p50/p99 | end-to-end p50/p99 (ms).

    ``rates_hz`` overrides the rates of the summaries (which count only the samples that were recorded:
    the dashboard records at its render rate, while the bus counts every message)."""
    if not summaries:
        return "*no stream received yet*"
    rows = ["| stream | Hz | stage p50 / p99 | sensor→here p50 / p99 |", "|---|---:|---:|---:|"]
    for name, (label, _) in STREAMS.items():
        s = summaries.get(name)
        if s is None:
            continue
        rate = (rates_hz or {}).get(name, s.rate_hz)
        stage = f"{format_ms(s.stage_p50_ms)} / {format_ms(s.stage_p99_ms)}" if s.stage_p50_ms is not None else "–"
        rows.append(f"| {label} | {rate:.0f} | {stage} | {format_ms(s.e2e_p50_ms)} / {format_ms(s.e2e_p99_ms)} |")
    return "\n".join(rows) + "\n\nms; stage = stamp − origin, sensor→here = receive − origin (header stamps)."
