"""Scrolling history of the safety critic (body, tool) for the dashboard's uPlot, with the switch threshold.

The ik switches to the RL policy when V = max(V_body, V_tool) >= its threshold (0.65, the paper's 0.8; V_tool in
Protective mode only; paper Eq. 3, Sections I-B and IV-B, Fig. 4E), so the plot draws that line too: the
arbiter's default threshold.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from cobotguard.control.arbiter import ArbiterConfig

CRITIC_THRESHOLD = ArbiterConfig().critic_threshold


class CriticHistory:
    """Last ``window_s`` seconds of critic values (at most ``max_points``), by local receive time [s]."""

    def __init__(self, window_s: float = 20.0, max_points: int = 600, threshold: float = CRITIC_THRESHOLD):
        self.window_s, self.threshold = window_s, threshold
        self._buf: deque[tuple[float, float, float]] = deque(maxlen=max_points)

    def append(self, t_s: float, body: float, tool: float) -> None:
        if self._buf and t_s < self._buf[-1][0]:  # uPlot needs increasing x: ignore out-of-order samples
            return
        self._buf.append((t_s, float(body), float(tool)))

    def __len__(self) -> int:
        return len(self._buf)

    def latest(self) -> tuple[float, float] | None:
        return (self._buf[-1][1], self._buf[-1][2]) if self._buf else None

    def uplot_data(self, now_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, body, tool, threshold), each (N,) float64; x = t - now in [-window_s, 0] seconds.

        With no sample in the window the plot still shows the axis and the threshold line (two points)."""
        while self._buf and self._buf[0][0] < now_s - self.window_s:
            self._buf.popleft()
        if not self._buf:
            x = np.array([-self.window_s, 0.0])
            nan = np.full(2, np.nan)
            return x, nan, nan.copy(), np.full(2, self.threshold)
        a = np.asarray(self._buf, dtype=np.float64)
        return a[:, 0] - now_s, a[:, 1], a[:, 2], np.full(len(a), self.threshold)
