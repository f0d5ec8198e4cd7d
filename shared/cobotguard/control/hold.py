"""When the arm must hold: stale or lost joint state, a controlled stop, no goal. And re-seeding the
command stream from the measurement after a large tracking error (e.g. a sim or robot restart).

Holding a position-controlled arm = repeating the last safe command. Before the first joint state there
is no command at all. Events are returned as data: (level, kind, message).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Event = tuple[str, str, str]


@dataclass(frozen=True)
class HoldConfig:
    stale_ticks: int = 2  # hold when no joint state for more than this many periods
    lost_after_s: float = 1.0  # then report the joint state as lost (an error) after this long
    resync_error_rad: float = 0.15  # re-seed from the measurement if the arm is this far from the command

    def __post_init__(self) -> None:
        if self.stale_ticks < 1 or self.lost_after_s <= 0 or self.resync_error_rad <= 0:
            raise ValueError("stale_ticks must be >= 1, lost_after_s and resync_error_rad > 0")


class Hold:
    def __init__(self, cfg: HoldConfig, dt_s: float):
        self.cfg, self.dt_s = cfg, dt_s
        self._stale = True
        self._stale_since: float | None = None

    def fresh(self, now_s: float, stamp_s: float | None, have_command: bool, events: list[Event]) -> bool:
        """Is the joint state (received at ``stamp_s``) fresh? Appends the stale / lost / fresh events."""
        cfg = self.cfg
        fresh = stamp_s is not None and now_s - stamp_s <= cfg.stale_ticks * self.dt_s + 1e-6
        if not fresh:
            if not self._stale and have_command:
                events.append(("warn", "stale_joint_state",
                               f"no joint state for > {cfg.stale_ticks} ticks: holding"))
                self._stale_since = now_s
            elif self._stale and self._stale_since is not None and now_s - self._stale_since > cfg.lost_after_s:
                events.append(("error", "joint_state_lost", f"no joint state for > {cfg.lost_after_s:.0f} s: "
                               "holding (is the sim / robot bridge running?)"))
                self._stale_since = None
            self._stale = True
            return False
        if self._stale:
            self._stale = False
            events.append(("info", "joint_state_fresh", "joint state fresh: control active"))
        return True

    def reseed(self, q_cmd: np.ndarray | None, q_meas: np.ndarray, events: list[Event]) -> np.ndarray:
        """The command stream to continue from: the measurement when far from the command (or no command)."""
        if q_cmd is None or float(np.abs(q_meas - q_cmd).max()) > self.cfg.resync_error_rad:
            if q_cmd is not None:
                events.append(("warn", "resync", "command re-seeded from the measured joints"))
            return np.array(q_meas, dtype=float)
        return q_cmd
