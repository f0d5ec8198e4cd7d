"""The one controller registry: ``cobotguard ik --controller``, ``cobotguard eval --controller`` and the
dashboard's display all read it. A name is registered only when a real controller stands behind it.

Each entry declares the perception inputs its controller reads (``needs``, see
:data:`cobotguard.control.observation.PERCEPTION_INPUTS`), so a result row can say which perception it
used, and ground truth reaches only a controller that declares it. Factories import lazily: the registry
itself stays light (the dashboard imports it; torch-backed controllers must not load there).

Perception variants (:data:`VARIANTS`): the same controller on another perception input, chosen by name
(``cobotguard eval --controller apf --perception hull``); each is a spec of its own with the same ``name``, so a
row names the perception it read. A controller's own entry is its default variant, named by its inputs
(:func:`default_perception`: ``ground_truth`` for ``apf``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from cobotguard.control.observation import Observation, check_needs

if TYPE_CHECKING:  # the nominal IK loads Pinocchio; the dashboard reads this registry without it
    from cobotguard.control.nominal import NominalIk


class Controller(Protocol):
    """Takes an observation, returns a (6,) joint target (absolute, rad), or None to hold this tick.

    ``q_ref_rad`` is the previous safe command (what the arm tracks); the safety filter follows."""

    name: str
    active: str  # reported as the active controller while it drives the arm
    needs: frozenset[str]
    requires_policy: bool  # moves only on policy targets: ControllerSpec.requires_policy

    def reset(self) -> None: ...

    def act(self, obs: Observation, q_ref_rad: np.ndarray) -> np.ndarray | None: ...


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    description: str
    needs: frozenset[str]
    factory: Callable[[NominalIk], Controller]  # gets the pipeline's nominal IK (the refiner)
    requires_policy: bool = False
    """The arm moves only on the policy's targets (through the arbiter's switch): while the policy target or the
    critic is stale or missing the pipeline holds, and this controller's ``act`` is never asked."""


def _nominal(nominal: NominalIk) -> Controller:
    from cobotguard.control.nominal import NominalController

    return NominalController(nominal)


def _apf(nominal: NominalIk) -> Controller:
    from cobotguard.control.apf import ApfController

    return ApfController(nominal)


def _mppi(nominal: NominalIk) -> Controller:
    from cobotguard.control.mppi import MppiController  # torch: only where mppi is chosen

    return MppiController(nominal)


def _apf_hull(nominal: NominalIk) -> Controller:
    from cobotguard.control.apf import ApfController

    return ApfController(nominal, perception="hull")


def _mppi_hull(nominal: NominalIk) -> Controller:
    from cobotguard.control.mppi import MppiController

    return MppiController(nominal, perception="hull")


def _mppi_sdf(nominal: NominalIk) -> Controller:
    from cobotguard.control.mppi import MppiController

    return MppiController(nominal, perception="sdf")


def _apf_sdf(nominal: NominalIk) -> Controller:
    from cobotguard.control.apf import ApfController

    return ApfController(nominal, perception="sdf")


def _ours(nominal: NominalIk) -> Controller:
    from cobotguard.control.ours import PolicySwitchController

    return PolicySwitchController()


CONTROLLERS: dict[str, ControllerSpec] = {
    spec.name: spec
    for spec in (
        ControllerSpec("nominal", "differential IK with iterative refinement (no perception)", frozenset(), _nominal),
        ControllerSpec("apf", "artificial potential field (Khatib 1986) on ground-truth obstacles (privileged)",
                       frozenset({"ground_truth"}), _apf),
        ControllerSpec("mppi", "sampling MPC in the style of STORM (4000 samples, 0.5 s) on ground-truth obstacles "
                       "(privileged)", frozenset({"ground_truth"}), _mppi),
        ControllerSpec("ours", "P3O policy + safety critic switch (Eq. 3) + IK refinement",
                       frozenset({"latent", "critic"}), _ours, requires_policy=True),
    )
}

_HULL = ("tracked convex hulls of the depth frames (Euclidean clusters, scipy ConvexHull, constant-velocity Kalman "
         "filter on the centroids; docs/baselines.md)")
_SDF = ("learned signed distance fields (ReDSDF, models/sdf.pt) of the depth frames' clusters, Kalman-tracked "
        "(docs/baselines.md)")
VARIANTS: dict[str, dict[str, ControllerSpec]] = {
    "apf": {"hull": ControllerSpec("apf", f"artificial potential field (Khatib 1986) on {_HULL}", frozenset({"hull"}),
                                   _apf_hull),
            "sdf": ControllerSpec("apf", f"artificial potential field (Khatib 1986) on {_SDF}", frozenset({"sdf"}),
                                  _apf_sdf)},
    "mppi": {"hull": ControllerSpec("mppi", f"sampling MPC in the style of STORM on {_HULL}", frozenset({"hull"}),
                                    _mppi_hull),
             "sdf": ControllerSpec("mppi", f"sampling MPC in the style of STORM on {_SDF}, each baked on a 3 cm grid",
                                   frozenset({"sdf"}), _mppi_sdf)},
}

# Labels of the active-controller names the pipeline reports (JointCommand.controller, status).
ACTIVE_LABELS: dict[str, str] = {
    "ik": "IK (nominal, or refining the policy target)",
    "apf": "APF (potential field)",
    "mppi": "MPPI (sampling MPC)",
    "policy": "RL policy (critic ≥ threshold)",
    "hold": "hold (stopped / no state / no goal / policy or critic stale)",
}


def names() -> list[str]:
    return sorted(CONTROLLERS)


def default_perception(s: ControllerSpec) -> str:
    """The name of a controller's own entry as a perception variant: its inputs joined by ``+`` (``none``)."""
    return "+".join(sorted(s.needs)) or "none"


def perceptions(name: str) -> list[str]:
    """The perception variants of controller ``name``, its default first."""
    return [default_perception(spec(name)), *sorted(VARIANTS.get(name, {}))]


def spec(name: str, perception: str | None = None) -> ControllerSpec:
    """The entry of controller ``name`` (its variant ``perception``; None: the default)."""
    try:
        base = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; known: {names()}") from None
    if perception is None or perception == default_perception(base):
        return base
    try:
        return VARIANTS.get(name, {})[perception]
    except KeyError:
        raise ValueError(f"controller {name!r} has no perception {perception!r}; known: {perceptions(name)}") from None


def build(name: str, nominal: NominalIk, perception: str | None = None) -> Controller:
    s = spec(name, perception)
    controller = s.factory(nominal)
    if check_needs(controller.needs) != s.needs:
        raise RuntimeError(f"controller {name!r} declares {sorted(controller.needs)}, registry says {sorted(s.needs)}")
    if requires_policy(controller) != s.requires_policy:
        raise RuntimeError(f"controller {name!r} and the registry disagree on requires_policy")
    return controller


def requires_policy(controller) -> bool:
    """Whether ``controller`` moves the arm only on policy targets (``ControllerSpec.requires_policy``)."""
    return bool(getattr(controller, "requires_policy", False))
