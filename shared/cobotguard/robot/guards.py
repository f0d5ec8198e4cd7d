"""The robot side's own guards on incoming joint targets: the sim's and the Indy7 bridge's (one class for both).

ik's safety filter is the last stage *before* the robot; these guards are the robot's, so that a bug or a
stale publisher upstream cannot make the arm jump. Pure: time is passed in, nothing is published; the
shell reports the :class:`Verdict`.

- **Jump guard**: a target further than ``max_jump_rad`` (any joint) from the target being tracked is
  refused and the last one kept. ik's steps are <= 0.042 rad per tick, and ik re-seeds from the measured
  joints beyond 0.15 rad, so 0.2 rad is never reached by a healthy controller.
- **Joint limits**: a target outside the robot table's position limits (any joint) is refused and the last one
  kept, never clamped: ik's safety filter keeps a margin inside them, so a target beyond them is a bug or a
  hostile publisher, and clamping would forward a pose nobody asked for. Never quiet.
- **Reset grace**: for ``reset_grace_s`` after the robot starts or an episode reset moves it (a scenario
  load), a refused jump is *expected*: the controller still streams targets of the old pose until it
  re-seeds from the new joint state. Such refusals are quiet (logged, no error event).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cobotguard.robot.table import INDY7


@dataclass(frozen=True)
class GuardConfig:
    """Robot-side command guards (``cobotguard sim --guards.max-jump-rad ...``)."""

    max_jump_rad: float = 0.2
    """A joint target further than this from the current target (any joint) is refused [rad]."""
    reset_grace_s: float = 1.0
    """After a start or an episode reset, refused jumps are quiet for this long [s]."""

    def __post_init__(self) -> None:
        if not self.max_jump_rad > 0:
            raise ValueError(f"max_jump_rad must be > 0, got {self.max_jump_rad}")
        if not self.reset_grace_s >= 0:
            raise ValueError(f"reset_grace_s must be >= 0, got {self.reset_grace_s}")


@dataclass(frozen=True)
class Verdict:
    """``accept``: apply the target; else ``reason`` says why not, ``kind`` names the guard (the event kind:
    ``joint_limit`` or ``joint_command_jump``), ``quiet``: within the reset grace (log it, publish no error)."""

    accept: bool
    reason: str = ""
    quiet: bool = False
    kind: str = ""


class CommandGuard:
    """Judges each joint target against the one being tracked. ``reset(now_s)`` at start and after every
    episode reset; ``check(q_target_rad (dof,), q_current_target_rad (dof,), now_s) -> Verdict``."""

    def __init__(self, cfg: GuardConfig, now_s: float):
        self.cfg = cfg
        self.reset_s = now_s

    def reset(self, now_s: float) -> None:
        self.reset_s = now_s

    def check(self, q_target_rad: np.ndarray, q_current_target_rad: np.ndarray, now_s: float) -> Verdict:
        q = np.asarray(q_target_rad, dtype=np.float64)
        lo, hi = INDY7.lower_rad, INDY7.upper_rad
        outside = np.flatnonzero((q < lo) | (q > hi))
        if outside.size:
            j = int(outside[0])
            return Verdict(False, f"rejected joint command, keeping the last target: joint{j} target {q[j]:.4f} rad is "
                                  f"outside its limits [{lo[j]:.4f}, {hi[j]:.4f}] rad", kind="joint_limit")
        jump = float(np.abs(np.asarray(q_target_rad) - np.asarray(q_current_target_rad)).max())
        if jump <= self.cfg.max_jump_rad:
            return Verdict(True)
        reason = (f"rejected joint command, keeping the last target: it jumps {jump:.3f} rad from the "
                  f"current target (limit {self.cfg.max_jump_rad} rad)")
        return Verdict(False, reason, quiet=now_s - self.reset_s < self.cfg.reset_grace_s, kind="joint_command_jump")
