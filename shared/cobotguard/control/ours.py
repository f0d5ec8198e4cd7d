"""Registry entry ``ours``: the paper's deployed controller (Fig. 2). The P3O policy runs in its own service
(``services/policy``: latent + proprioception + command -> ``policy/target``), perception gives the safety critic,
and the pipeline's arbiter switches between them (Eq. 3): V below the threshold (0.65, ``ArbiterConfig``), the
policy target seeds the IK refinement; at or above it, it passes through; the safety filter follows either way.

The controller proposes nothing of its own: it *requires the policy* (``requires_policy``), so with the policy
target or the critic stale or missing the pipeline holds the arm. It never falls back to driving the nominal law
blindly (it cannot see the obstacles) and never takes a policy step without a critic.
"""

from __future__ import annotations

import numpy as np

from cobotguard.control.observation import Observation


class PolicySwitchController:
    name = "ours"
    active = "hold"  # it never drives itself: the arbiter reports "ik" (refine) or "policy"
    needs: frozenset[str] = frozenset({"latent", "critic"})  # the latent reaches the policy service, the critic ik
    requires_policy = True

    def reset(self) -> None:
        pass

    def act(self, obs: Observation, q_ref_rad: np.ndarray) -> np.ndarray | None:
        return None  # reached only if an arbiter ignored requires_policy: hold, never a blind step
