"""Ground-truth clearance features of the robot's collision geometry and tool box (training only).

Per collision link (the smallest sphere clearance) and per tool-box corner: the clearance to the scene (the
scene SDF minus the sphere radius, clipped to ``CLEARANCE_CLIP_M``), the SDF gradient there (central
differences, ``GRAD_STEP_M``) and the clearance's change over the last tick. The privileged policy teacher reads
them as its observation (docs/policy.md); the perception model learns to predict them from its latent (an
auxiliary head, docs/perception.md), so that the latent carries what the teacher acts on.
"""

from __future__ import annotations

import math

import torch
from cobotguard.learn.clearance import (  # noqa: F401  (re-exported: training's names for them)
    CLEARANCE_CLIP_M,
    GRAD_STEP_M,
    N_CORNERS,
    OCCUPANCY_CUBE_HALF_M,
    ClearanceWindow,
    OccupancySDF,
    feature_dim,
    features,
    seen_cells,
    self_cells,
)

from .env import BatchedSim, State
from .kinematics import TorchKinematics
from .scene import scene_sdf


def privileged_feature_dim(kin: TorchKinematics | None = None) -> int:
    """Size of :func:`privileged_features` (``cobotguard.learn.clearance.feature_dim``)."""
    return feature_dim(kin)


def split_clearance(clearance: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`privileged_features`' clearance (E, links + 8) -> (per collision link (E, links), per tool-box
    corner (E, 8))."""
    return clearance[:, :-N_CORNERS], clearance[:, -N_CORNERS:]


def privileged_features(sim: BatchedSim, st: State, prev_clearance: torch.Tensor | None,
                        fresh: torch.Tensor | None = None, occupied: torch.Tensor | None = None,
                        cube_half_m: float = OCCUPANCY_CUBE_HALF_M, window: ClearanceWindow | None = None):
    """The privileged teacher's view of the scene, from ground truth (``cobotguard.learn.clearance.features``):
    for each collision link the smallest sphere clearance (scene SDF minus radius) with the SDF gradient at that
    sphere, and for each tool-box corner its clearance and gradient; each clearance's change since
    ``prev_clearance`` (zero when None, and for the envs where ``fresh`` (E,) bool: an episode just started).
    Clearances clipped to ``CLEARANCE_CLIP_M``. Returns (features (E, privileged_feature_dim), clearance
    (E, links + 8) for the next tick).
    ``occupied`` (E, X, Y, Z) bool: the same features of the world as that occupancy grid sees it (a perception
    model's decoded occupancy: the occupied cells less the robot's own, ``OccupancySDF``), as the policy service
    computes them (``cobotguard.learn.clearance.OccupancyFeatures``), its cells cubes of half side ``cube_half_m``.
    ``window``: the change over a ``ClearanceWindow`` (which keeps the clearances; ``prev_clearance`` unused)."""
    kin = sim.kin
    T = kin.link_transforms(st.q)
    if occupied is None:
        def sdf(p):
            return scene_sdf(st.scene, p)
    else:
        sdf = OccupancySDF(seen_cells(kin, occupied, st.q, st.tool_size, st.tool_offset, sim.centres, T_links=T),
                           sim.centres, cube_half_m)
    return features(kin, sdf, st.q, st.tool_corners, prev_clearance, fresh, T_links=T, window=window)


def oracle_critic(clearance: torch.Tensor, margin_m: float) -> torch.Tensor:
    """The switch's perfect critic from :func:`privileged_features`' clearance (E, links + 8): (V_body, V_tool)
    (E, 2) = 1.0 where a collision link, or a tool-box corner, is within ``margin_m`` of the collidable world,
    else 0.0. Link 1 is left out: it turns in place on the mount, 0.04 m over the table whatever q."""
    links, corners = split_clearance(clearance < margin_m)
    return torch.stack([links[:, 1:].any(-1), corners.any(-1)], -1).float()


FEATURE_SCALES_M = (0.05, 1.0, 0.01)
"""typical size of each feature group (clearance [m], SDF gradient [1], change per tick [m]; 0.5 m/s is 0.01 m a
tick): features divided by these are of order one, the perception model's clearance head regresses those."""


def feature_scale(n_entities: int, device=None) -> torch.Tensor:
    """(5 * n_entities,) divisors of :func:`privileged_features`' columns (clearance, gradient, change)."""
    c, g, d = FEATURE_SCALES_M
    return torch.cat([torch.full((n_entities,), c), torch.full((3 * n_entities,), g),
                      torch.full((n_entities,), d)]).to(device)


def entity_columns(values: torch.Tensor) -> torch.Tensor:
    """Per-entity values (..., n) -> the same value on each of that entity's 5 feature columns (..., 5 n), in
    :func:`privileged_features`' layout."""
    return torch.cat([values, values.repeat_interleave(3, -1), values], -1)


class CameraRateFeatures:
    """What a camera-bound policy could know of :func:`privileged_features`: refreshed only on the ticks a depth
    frame arrives (every ``period_ticks``, a float: 50 / 15 for a 15 Hz camera at 50 Hz, 3 for the training
    sim's), each ``delay_ticks`` old (the deployed stack's frame-to-command latency). ``period_ticks`` 0 and
    ``delay_ticks`` 0: the exact features of every tick.

    For a privileged teacher trained on what its student will see (``cobotguard train policy
    --teacher-feature-period-ticks``) and for the MuJoCo probe of the camera's cost
    (``policy.teacher_mujoco.TeacherController``). An episode's start has no history: the envs marked ``fresh``
    take their current features into every slot, as the joint history repeats its first state."""

    def __init__(self, period_ticks: float = 0.0, delay_ticks: int = 0):
        if period_ticks < 0 or delay_ticks < 0 or int(delay_ticks) != delay_ticks:
            raise ValueError(f"period_ticks must be >= 0 and delay_ticks an integer >= 0, got {period_ticks}, "
                             f"{delay_ticks}")
        self.period_ticks, self.delay_ticks = float(period_ticks), int(delay_ticks)
        self.reset()

    @property
    def exact(self) -> bool:
        return self.period_ticks == 0 and self.delay_ticks == 0

    def reset(self) -> None:
        self._past: list[torch.Tensor] = []  # oldest first, at most delay_ticks + 1
        self._held: torch.Tensor | None = None
        self._frame = -1

    def __call__(self, feats: torch.Tensor, tick: int, fresh: torch.Tensor | None = None) -> torch.Tensor:
        """This tick's features (E, F) -> those fed (E, F); ``tick``: the clock (frames are taken at the ticks
        where ``floor(tick / period_ticks)`` changes); ``fresh`` (E,) bool, or None."""
        if self.exact:
            return feats
        if fresh is not None and self._past:
            self._past = [torch.where(fresh[:, None], feats, p) for p in self._past]
            if self._held is not None:
                self._held = torch.where(fresh[:, None], feats, self._held)
        self._past = (self._past + [feats])[-(self.delay_ticks + 1):]
        late = self._past[0]  # delay_ticks old, or the oldest there is
        if self.period_ticks == 0:
            return late
        frame = math.floor(tick / self.period_ticks + 1e-9)
        if self._held is None or frame != self._frame:
            self._frame, self._held = frame, late
        return self._held


def teacher_feature_view(info: dict) -> CameraRateFeatures | None:
    """The view a privileged teacher's file was trained on (its train info's ``teacher_feature_period_ticks``
    and ``teacher_feature_delay_ticks``), or None for the exact features of every tick (the files before these
    options, and students)."""
    if not info.get("privileged"):
        return None
    view = CameraRateFeatures(float(info.get("teacher_feature_period_ticks") or 0.0),
                              int(info.get("teacher_feature_delay_ticks") or 0))
    return None if view.exact else view
