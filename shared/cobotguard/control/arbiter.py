"""The paper's switch (Fig. 2, Eq. 3) between the precise IK and the reactive policy.

V = max(V_body, V_tool), where V_tool counts only in Protective mode (in Engage the tool may touch the
environment). With a fresh policy target and a fresh critic:
- V < threshold (0.65; the paper's 0.8, see ``ArbiterConfig``): the state is safe, the policy's target *seeds*
  the iterative IK (precision);
- V >= threshold: the policy's target is used directly (reactive avoidance), and stays so until V has been under
  the threshold for ``release_ticks`` ticks in a row (5; the paper's switch is memoryless, 0).
Without both (no policy running, or either stream stale), the pipeline's own controller drives the arm.

An *unknown* critic (perception has no fresh depth: ``Critic.unknown``, a reading (V_body, V_tool, True)) counts
as V = 1.0, the most dangerous value: a fresh policy target passes through; without one the arm holds
(``unknown_critic = "hold"``, the default) or, if so configured, the pipeline's controller drives as without
perception (``"controller"``). A critic stream that stops altogether is the staleness rule above.

A controller that *requires the policy* (``ControllerSpec.requires_policy``: ``ours``) never gets the arm without
it: with the policy target or the critic stale or missing the decision is ``NO_POLICY`` and the arm holds, rather
than the nominal law driving blindly or the policy stepping without a critic.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Literal

import numpy as np

from cobotguard.control.observation import NominalCorrection, Observation


@dataclass(frozen=True)
class ArbiterConfig:
    critic_threshold: float = 0.65
    """V >= this passes the policy through. The paper's 0.8 (Section I-B) is its own critic's; ours is discounted
    by 0.99 per 50 Hz tick (training/perception), so V = 0.65 flags a violation ~0.86 s ahead where 0.8 flags it
    0.44 s ahead. 0.65 was chosen for the shipped critic on MuJoCo validation seeds that no reported figure uses
    (docs/benchmarks.md, "Choosing the switch threshold"); 0.8 is one option away."""
    release_ticks: int = 5
    """Once V >= threshold hands the arm to the policy, it keeps it until V has stayed below the threshold this many
    ticks in a row (0: the paper's memoryless switch). Near the threshold the policy's own dodge lowers V, and a
    memoryless switch then hands the arm back to the IK, which drives toward the goal, into the obstacle, before V
    rises again. 5 (0.1 s) was chosen on MuJoCo validation seeds (docs/benchmarks.md, "The switch's release")."""
    policy_stale_ticks: int = 3  # policy target / critic older than this many periods are ignored
    unknown_critic: Literal["hold", "controller"] = "hold"
    """A fresh unknown critic and no policy: ``hold`` the arm, or let the ``controller`` drive."""

    def __post_init__(self) -> None:
        if not 0.0 < self.critic_threshold < 1.0:
            raise ValueError(f"critic_threshold must be in (0, 1), got {self.critic_threshold}")
        if self.policy_stale_ticks < 1:
            raise ValueError("policy_stale_ticks must be >= 1")
        if not 0 <= self.release_ticks <= 250:
            raise ValueError(f"release_ticks must be in [0, 250] (5 s at 50 Hz), got {self.release_ticks}")
        if self.unknown_critic not in ("hold", "controller"):
            raise ValueError(f"unknown_critic must be 'hold' or 'controller', got {self.unknown_critic!r}")


class Decision(Enum):
    CONTROLLER = "controller"  # no usable policy input: the pipeline's controller drives
    REFINE = "refine"  # V < threshold: the policy target seeds the iterative IK
    POLICY = "policy"  # V >= threshold: the policy target passes through
    HOLD = "hold"  # the critic is unknown and no policy runs: hold the arm
    NO_POLICY = "no_policy"  # the controller requires the policy; its target or the critic is stale: hold


def critic_unknown(critic: tuple) -> bool:
    """A critic reading (V_body, V_tool) or (V_body, V_tool, unknown): True if perception says it cannot tell."""
    return len(critic) > 2 and bool(critic[2])


def critic_value(critic: tuple, mode: str) -> float:
    """Eq. 3: V = max(V_body, V_tool); V_tool counts only in Protective mode. Unknown: 1.0."""
    if critic_unknown(critic):
        return 1.0
    body, tool = critic[:2]
    return max(body, tool) if mode == "protective" else body


class Arbiter:
    """``requires_policy``: the pipeline's controller moves only on policy targets (module docstring)."""

    def __init__(self, cfg: ArbiterConfig, dt_s: float, requires_policy: bool = False):
        self.cfg, self.dt_s, self.requires_policy = cfg, dt_s, requires_policy
        self.reset()

    def reset(self) -> None:
        """Forget the switch's state (``release_ticks``): the next tick decides on its V alone."""
        self._policy_on, self._below = False, 0

    @property
    def max_age_s(self) -> float:
        return self.cfg.policy_stale_ticks * self.dt_s + 1e-9

    def stale_inputs(self, obs: Observation) -> list[str]:
        """What of the policy target and the critic is missing or stale, in words (empty: both fresh)."""
        out = []
        for name, s in (("policy target", obs.policy_target), ("critic", obs.critic)):
            if s is None:
                out.append(f"no {name}")
            elif s.age_s(obs.now_s) > self.max_age_s:
                out.append(f"{name} {1e3 * s.age_s(obs.now_s):.0f} ms old (policy_stale_ticks "
                           f"{self.cfg.policy_stale_ticks})")
        return out

    def decide(self, obs: Observation) -> tuple[Decision, np.ndarray | NominalCorrection | None, float | None]:
        """(decision, the policy target ((6,) joints, or a correction the pipeline composes) or None, V or None)."""
        decision, q, v = self._decide(obs)
        if decision is Decision.POLICY:
            self._policy_on, self._below = True, 0
        elif decision is Decision.REFINE and self._policy_on and self._below < self.cfg.release_ticks:
            self._below += 1  # V under the threshold, not yet for release_ticks in a row: the policy keeps the arm
            decision = Decision.POLICY
        else:
            self._policy_on, self._below = False, 0
        return decision, q, v

    def _decide(self, obs: Observation) -> tuple[Decision, np.ndarray | NominalCorrection | None, float | None]:
        max_age = self.max_age_s
        pt, cr = obs.policy_target, obs.critic
        policy_fresh = pt is not None and pt.age_s(obs.now_s) <= max_age
        if self.requires_policy and (not policy_fresh or cr is None or cr.age_s(obs.now_s) > max_age):
            return Decision.NO_POLICY, None, None
        if cr is not None and cr.age_s(obs.now_s) <= max_age and critic_unknown(cr.value) and not policy_fresh:
            return (Decision.HOLD if self.cfg.unknown_critic == "hold" else Decision.CONTROLLER), None, 1.0
        if not policy_fresh or cr is None or cr.age_s(obs.now_s) > max_age:
            return Decision.CONTROLLER, None, None
        v = critic_value(cr.value, obs.command.mode)
        q = pt.value if isinstance(pt.value, NominalCorrection) else np.asarray(pt.value, dtype=float)
        return (Decision.POLICY if v >= self.cfg.critic_threshold else Decision.REFINE), q, v
