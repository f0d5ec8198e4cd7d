"""What a controller sees each tick: :class:`Observation`, built by one :class:`ObservationBuilder` for the
bus (ik service) and for headless evaluation alike, so eval runs exactly what the service runs.

An observation carries proprioception (q, qd with their receive stamp), the accepted user command
(goal, mode, tool, stopped), the policy slot of the paper's switch (policy target and critic, Fig. 2), and
**only the perception inputs the controller declares** (:data:`PERCEPTION_INPUTS`). Privileged ground
truth is one of them: a controller that does not declare ``ground_truth`` cannot read it, and its result
rows can say which perception they used. Undeclared inputs are not even computed (the builder takes
callables).

Times are seconds on one monotonic clock (the service's ``time.monotonic()``, or sim time in eval).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cobotguard.interface.commands import Goal, Tool

# Perception inputs a controller may declare (``Controller.needs``):
# - voxels: the measured occupancy grid (perception/voxels);
# - occupancy: the predicted collidable occupancy (perception/occupancy);
# - latent: the encoder latent (perception/latent);
# - critic: the safety critic (V_body, V_tool) (perception/critic);
# - ground_truth: the sim's obstacle poses and shapes (privileged: eval and sim only, never a real robot);
# - hull: convex hulls clustered from the depth frames, Kalman-tracked (perception.tracking.HullScene);
# - sdf: learned signed distance fields of the same clusters, Kalman-tracked (perception.sdf.SdfScene).
PERCEPTION_INPUTS = ("voxels", "occupancy", "latent", "critic", "ground_truth", "hull", "sdf")


class UndeclaredInput(LookupError):
    """A controller asked for a perception input it did not declare in ``needs``."""


@dataclass(frozen=True)
class Stamped:
    """A value with the time it was received (or produced, in eval) [s]."""

    value: Any
    stamp_s: float

    def age_s(self, now_s: float) -> float:
        return now_s - self.stamp_s


@dataclass(frozen=True)
class NominalCorrection:
    """A policy target given as a correction on the nominal law's step (``PolicyTarget.correction_rad``: a policy
    trained on that step, ``train distill --on-nominal``, as its teacher was, ``train policy --nominal-prior``).
    The ik composes it with the law's target of the same tick (:meth:`joints`), as training did:
    ``q + L clip(clip((q_nominal - q) / L) + correction / L)``, which is the training sim's
    ``q + residual(actor_units(q_nominal - q) + u)`` with ``L = action_scale_rad * action_clip`` and
    ``correction = action_scale_rad * u``."""

    correction_rad: np.ndarray  # (6,) [rad]
    step_limit_rad: float  # L [rad]

    def joints(self, q_rad: np.ndarray, q_nominal_rad: np.ndarray) -> np.ndarray:
        """(6,) joint target from the measured joints ``q_rad`` and the nominal law's target ``q_nominal_rad``."""
        L = self.step_limit_rad
        q = np.asarray(q_rad, dtype=float)
        step = np.clip(np.asarray(q_nominal_rad, dtype=float) - q, -L, L)
        return q + np.clip(step + np.asarray(self.correction_rad, dtype=float), -L, L)


@dataclass(frozen=True)
class CommandState:
    """The accepted user command: goal pose, interaction mode, tool box, controlled stop."""

    goal: Goal | None = None
    mode: str = "engage"
    tool: Tool = field(default_factory=Tool)
    stopped: bool = False

    def to_json(self) -> dict:
        return {"goal": None if self.goal is None else self.goal.to_json(), "mode": self.mode,
                "tool": self.tool.to_json(), "stopped": self.stopped}


@dataclass(frozen=True)
class Observation:
    now_s: float
    command: CommandState
    joints: Stamped | None = None  # value: (q_rad (6,), qd_rad_s (6,) or None)
    policy_target: Stamped | None = None  # value: (6,) joint target of the policy [rad], or a NominalCorrection
    critic: Stamped | None = None  # value: (V_body, V_tool[, unknown]), each V in [0, 1] (arbiter.critic_unknown)
    declared: frozenset[str] = frozenset()
    _inputs: Mapping[str, Stamped | None] = field(default_factory=dict, repr=False)

    @property
    def q_rad(self) -> np.ndarray | None:
        return None if self.joints is None else self.joints.value[0]

    @property
    def qd_rad_s(self) -> np.ndarray | None:
        return None if self.joints is None else self.joints.value[1]

    def input(self, name: str) -> Stamped | None:
        """A declared perception input (None if it has not arrived); undeclared -> :class:`UndeclaredInput`."""
        if name not in self.declared:
            raise UndeclaredInput(f"perception input {name!r} was not declared (declared: {sorted(self.declared)})")
        return self._inputs.get(name)


def command_from_state(cs: dict | None) -> CommandState:
    """``commands.command_state_json(...)`` of ``state/command`` (None before the first) -> CommandState; an
    absent mode is Engage and an absent tool the default one, as the ik starts (the tool's offset, when a command
    omitted it, was defaulted by ``commands.parse_tool``). Read by perception and the policy alike."""
    if cs is None:
        return CommandState()
    goal = cs.get("goal")
    tool = cs.get("tool")
    return CommandState(
        goal=None if goal is None else Goal(tuple(goal["position"]), tuple(goal["rpy"])),  # type: ignore[arg-type]
        mode=cs.get("mode") or "engage",
        tool=Tool() if tool is None else Tool(tuple(tool["size"]), tuple(tool["offset"])),  # type: ignore[arg-type]
        stopped=bool(cs.get("stopped", False)))


def check_needs(needs: frozenset[str] | set[str] | tuple[str, ...]) -> frozenset[str]:
    unknown = set(needs) - set(PERCEPTION_INPUTS)
    if unknown:
        raise ValueError(f"unknown perception input(s) {sorted(unknown)}; known: {list(PERCEPTION_INPUTS)}")
    return frozenset(needs)


class ObservationBuilder:
    """Builds observations holding only the declared perception inputs (``needs``)."""

    def __init__(self, needs: frozenset[str] | set[str] | tuple[str, ...] = frozenset()):
        self.needs = check_needs(needs)

    def build(self, now_s: float, command: CommandState, joints: Stamped | None = None,
              policy_target: Stamped | None = None, critic: Stamped | None = None,
              sources: Mapping[str, Callable[[], Stamped | None]] | None = None) -> Observation:
        """``sources``: perception input name -> callable returning its latest value; only the declared
        ones are called. A declared input with no source is None (not arrived)."""
        sources = sources or {}
        inputs = {name: (sources[name]() if name in sources else None) for name in self.needs}
        if "critic" in self.needs and inputs["critic"] is None:
            inputs["critic"] = critic
        return Observation(now_s, command, joints, policy_target, critic, self.needs, inputs)
