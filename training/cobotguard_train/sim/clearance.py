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

from .env import BatchedSim, State
from .kinematics import TorchKinematics, tool_box_pose
from .scene import scene_sdf, table_sdf

CLEARANCE_CLIP_M = (-0.1, 0.5)
GRAD_STEP_M = 0.01
N_CORNERS = 8


def privileged_feature_dim(kin: TorchKinematics | None = None) -> int:
    """Size of :func:`privileged_features`: per collision link and per tool corner, clearance, its gradient
    (3) and its change over the last tick."""
    links = int((kin or TorchKinematics()).sphere_link.unique().numel())
    return 5 * (links + N_CORNERS)


OCCUPANCY_CUBE_HALF_M = 0.0125
"""the half side of an occupied cell in :func:`privileged_features` from an occupancy grid: a quarter voxel.
A cell is occupied when its centre lies within half a voxel of a surface, so a full cube (0.025 m) puts the
surface 2 cm nearer than it is on average; on ground-truth grids (static task, 16 envs x 300 ticks, s4's
evaluation) 0.0125 m errs 1.0 cm on links and 1.3 cm on tool corners within 0.2 m (0.025 m: 2.0 and 2.5 cm),
never on the unsafe side (no truth under 0.05 m read over 0.1 m)"""


def _clearance_and_grad(sdf, points: torch.Tensor, radius: torch.Tensor | float):
    """``sdf`` (points (E, Q, 3) -> (E, Q)) minus ``radius`` at points (E, P, 3), clipped, and its
    central-difference gradient (E, P, 3)."""
    E, P, _ = points.shape
    h = GRAD_STEP_M
    offs = torch.eye(3, device=points.device, dtype=points.dtype) * h
    probe = torch.cat([points, points.unsqueeze(2).add(offs).reshape(E, 3 * P, 3),
                       points.unsqueeze(2).sub(offs).reshape(E, 3 * P, 3)], 1)
    d = sdf(probe)
    d0, dp, dm = d[:, :P], d[:, P:4 * P].reshape(E, P, 3), d[:, 4 * P:].reshape(E, P, 3)
    grad = (dp - dm) / (2 * h)
    return (d0 - radius).clamp(*CLEARANCE_CLIP_M), grad


def self_cells(kin: TorchKinematics, q: torch.Tensor, tool_size: torch.Tensor, tool_offset: torch.Tensor,
               centres: torch.Tensor) -> torch.Tensor:
    """(E, N) bool: the cell centres (N, 3) inside one of the robot's collision spheres at q (E, 6), or inside
    its tool box (full size, offset (E, 3) in the TCP frame): the robot's own cells, which an occupancy grid's
    clearance leaves out (:func:`privileged_features` with ``occupied``)."""
    T = kin.link_transforms(q)
    c, r = kin.spheres(T)
    pts = centres[None]
    inside = ((pts[:, :, None] - c[:, None]).norm(dim=-1) < r).any(-1)  # (E, N, S) -> (E, N)
    centre, R = tool_box_pose(T[:, -1], tool_offset)
    local = (pts - centre[:, None]) @ R  # into the tool frame
    return inside | (local.abs() <= tool_size[:, None] / 2).all(-1)


def occupancy_sdf(occupied: torch.Tensor, centres: torch.Tensor, voxel_m: float, points: torch.Tensor,
                  chunk: int = 64, cube_half_m: float | None = None) -> torch.Tensor:
    """Signed distance [m] at points (E, P, 3) to the collidable world as an occupancy grid sees it: the table
    top exactly (the robot stands on it: base frame z = 0) and every occupied cell (E, X, Y, Z) bool above the
    grid's bottom layer as a cube of side ``voxel_m`` about its centre (``centres`` (X*Y*Z, 3)). The bottom layer
    is left out: its cells all touch the table, which is exact here (an obstacle's lowest ``voxel_m`` is then
    seen from the layer above). Negative inside a cube, down to -voxel_m / 2. Chunked over envs (``chunk``)."""
    E, P, _ = points.shape
    h = 0.5 * voxel_m if cube_half_m is None else cube_half_m
    keep = occupied.clone()
    keep[..., 0] = False
    flat = keep.reshape(E, -1)
    out = []
    for a in range(0, E, chunk):
        pts, occ = points[a:a + chunk], flat[a:a + chunk]
        k = max(int(occ.sum(-1).max()), 1)
        # each env's occupied cells first (a stable sort of the mask), padded with cells masked out
        order = torch.sort(occ.to(torch.int8), dim=-1, descending=True, stable=True).indices[:, :k]
        cells = centres[order]  # (e, k, 3)
        valid = torch.gather(occ, 1, order)  # (e, k)
        q = (pts[:, :, None, :] - cells[:, None]).abs() - h  # (e, P, k, 3)
        d = q.clamp(min=0).norm(dim=-1) + q.max(-1).values.clamp(max=0)
        out.append(d.masked_fill(~valid[:, None, :], float("inf")).min(-1).values)
    return torch.minimum(torch.cat(out), table_sdf(points))


def split_clearance(clearance: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`privileged_features`' clearance (E, links + 8) -> (per collision link (E, links), per tool-box
    corner (E, 8))."""
    return clearance[:, :-N_CORNERS], clearance[:, -N_CORNERS:]


def privileged_features(sim: BatchedSim, st: State, prev_clearance: torch.Tensor | None,
                        fresh: torch.Tensor | None = None, occupied: torch.Tensor | None = None):
    """The privileged teacher's view of the scene, from ground truth: for each collision link the smallest
    sphere clearance (scene SDF minus radius) with the SDF gradient at that sphere, and for each tool-box
    corner its clearance and gradient; each clearance's change since ``prev_clearance`` (zero when None, and
    for the envs where ``fresh`` (E,) bool: an episode just started).
    Clearances clipped to ``CLEARANCE_CLIP_M``. Returns (features (E, privileged_feature_dim), clearance
    (E, links + 8) for the next tick).
    ``occupied`` (E, X, Y, Z) bool: the same features of the world as that occupancy grid sees it
    (:func:`occupancy_sdf`, e.g. a perception model's decoded occupancy) instead of the ground truth."""
    kin = sim.kin
    if occupied is None:
        def sdf(p):
            return scene_sdf(st.scene, p)
    else:
        own = self_cells(kin, st.q, st.tool_size, st.tool_offset, sim.centres).view_as(occupied)
        seen = occupied & ~own

        def sdf(p):
            return occupancy_sdf(seen, sim.centres, sim.cfg.voxel_m, p, cube_half_m=OCCUPANCY_CUBE_HALF_M)
    centres, radii = kin.spheres(kin.link_transforms(st.q))
    d, g = _clearance_and_grad(sdf, centres, radii)  # (E, S), (E, S, 3)
    links = kin.sphere_link.unique()
    member = kin.sphere_link[None, :] == links[:, None]  # (L, S)
    masked = torch.where(member[None], d[:, None, :], torch.full_like(d[:, None, :], float("inf")))
    d_link, arg = masked.min(-1)  # (E, L)
    g_link = torch.gather(g, 1, arg[..., None].expand(-1, -1, 3))  # (E, L, 3)
    d_c, g_c = _clearance_and_grad(sdf, st.tool_corners, 0.0)
    clearance = torch.cat([d_link, d_c], 1)
    change = clearance - prev_clearance if prev_clearance is not None else torch.zeros_like(clearance)
    if fresh is not None:
        change = torch.where(fresh[:, None], torch.zeros_like(change), change)
    E = clearance.shape[0]
    grads = torch.cat([g_link, g_c], 1).reshape(E, -1)
    return torch.cat([clearance, grads, change], 1), clearance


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
