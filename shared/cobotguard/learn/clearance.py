"""The clearance features of the robot's collision geometry and tool box: the privileged policy teacher's input
(docs/policy.md), from any signed distance field of the collidable world.

Per collision link (its smallest sphere clearance) and per tool-box corner, in this order: the clearance (the SDF
minus the sphere radius, clipped to ``CLEARANCE_CLIP_M``), the SDF gradient there (central differences,
``GRAD_STEP_M``) and the clearance's change over the last tick; ``5 * (links + 8)`` values (:func:`features`).
Training computes them from the ground-truth scene (``cobotguard_train.sim.clearance``); a deployed policy with
``PolicyConfig.occupancy_input`` from the perception model's decoded occupancy grid (:class:`OccupancyFeatures`:
:class:`OccupancySDF` over the occupied cells less the robot's own and the tool box's, the table exact), the
same function in the batched evaluator and in the policy service.

Imports torch: import this module lazily.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from cobotguard.learn.kinematics import TorchKinematics, tool_box_pose, tool_corners
from cobotguard.robot.table import INDY7, TableTop, Workspace

CLEARANCE_CLIP_M = (-0.1, 0.5)
GRAD_STEP_M = 0.01
N_CORNERS = 8
OCCUPANCY_CUBE_HALF_M = 0.0125
"""the half side of an occupied cell in :class:`OccupancySDF` as :class:`OccupancyFeatures` uses it: a quarter
voxel. A cell is occupied when its centre lies within half a voxel of a surface, so a full cube (0.025 m) puts
the surface 2 cm nearer than it is on average; on ground-truth grids (static task, 16 envs x 300 ticks,
``python -m cobotguard_train.perception.evaluate --occupancy-clearance``) 0.0125 m errs 1.0 cm on links and 1.3 cm
on tool corners within 0.2 m (0.025 m: 2.0 and 2.5 cm), never on the unsafe side (no truth under 0.05 m read
over 0.1 m)"""


def box_sdf_local(p: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Points in box frames (..., 3), half extents (..., 3) -> exact signed distance (...)."""
    q = p.abs() - half
    return q.clamp_min(0).norm(dim=-1) + q.max(dim=-1).values.clamp_max(0)


def table_sdf(points: torch.Tensor, table: TableTop = INDY7.table) -> torch.Tensor:
    """Points (E, P, 3) -> signed distance to the table slab (E, P)."""
    lo = torch.tensor(table.lower_m, device=points.device, dtype=points.dtype)
    hi = torch.tensor(table.upper_m, device=points.device, dtype=points.dtype)
    return box_sdf_local(points - (lo + hi) / 2, (hi - lo) / 2)


def voxel_centres(workspace: Workspace = INDY7.workspace, device="cpu") -> torch.Tensor:
    """Centres of the workspace grid (X * Y * Z, 3) [m] in base, x-major (index (i * Y + j) * Z + k), the bus
    grids' layout (``cobotguard.perception.grid``)."""
    axes = [lo + (torch.arange(n, device=device, dtype=torch.float32) + 0.5) * workspace.voxel_m
            for lo, n in zip(workspace.lower_m, workspace.dims)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def feature_dim(kin: TorchKinematics | None = None) -> int:
    """Size of :func:`features`: per collision link and per tool corner, clearance, gradient (3), change."""
    links = int((kin or TorchKinematics()).sphere_link.unique().numel())
    return 5 * (links + N_CORNERS)


def clearance_and_grad(sdf: Callable[[torch.Tensor], torch.Tensor], points: torch.Tensor,
                       radius: torch.Tensor | float):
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


class ClearanceWindow:
    """The change feature over a window: each clearance's change per tick over the last ``ticks`` ticks,
    (c_t - c_{t-k}) / k, k = ``ticks`` or the ticks since the env's episode started if fewer (zero on its first
    tick). ``ticks`` 1 is the one-tick change of :func:`features`.

    For features of a camera-bound world. An occupancy grid moves an obstacle only when a depth frame arrives (every
    3 ticks in the training sim, 3.33 at 15 Hz), so its one-tick change is zero between frames and three ticks'
    worth on the tick a frame lands. A window of the camera's period sees one frame in it, and so reads an
    obstacle's speed at every tick. The robot's own motion is read every tick either way."""

    def __init__(self, ticks: int = 1):
        if int(ticks) != ticks or ticks < 1:
            raise ValueError(f"a clearance window of >= 1 whole ticks, got {ticks!r}")
        self.ticks = int(ticks)
        self.reset()

    def reset(self) -> None:
        self._hist: torch.Tensor | None = None  # (ticks, E, C) the last clearances, newest last
        self._age: torch.Tensor | None = None  # (E,) ticks of history held, at most ``ticks``

    def change(self, clearance: torch.Tensor, fresh: torch.Tensor | None = None) -> torch.Tensor:
        """This tick's clearances (E, C) -> their change per tick over the window (E, C); ``fresh`` (E,) bool:
        the envs whose episode starts at this tick (their history is dropped)."""
        E = clearance.shape[0]
        if self._hist is None or self._hist.shape[1:] != clearance.shape:
            self._hist = clearance.detach().unsqueeze(0).repeat(self.ticks, 1, 1)
            self._age = torch.zeros(E, dtype=torch.long, device=clearance.device)
        assert self._age is not None
        if fresh is not None:
            self._age = torch.where(fresh, torch.zeros_like(self._age), self._age)
        k = self._age.clamp_min(1)
        ref = self._hist[self.ticks - k, torch.arange(E, device=clearance.device)]
        out = torch.where((self._age > 0)[:, None], (clearance - ref) / k[:, None], torch.zeros_like(clearance))
        self._hist = torch.cat([self._hist[1:], clearance.detach()[None]])
        self._age = (self._age + 1).clamp_max(self.ticks)
        return out


def features(kin: TorchKinematics, sdf: Callable[[torch.Tensor], torch.Tensor], q: torch.Tensor,
             corners: torch.Tensor, prev_clearance: torch.Tensor | None, fresh: torch.Tensor | None = None,
             T_links: torch.Tensor | None = None, window: ClearanceWindow | None = None):
    """The features (module docstring) of joints q (E, 6) and tool-box corners (E, 8, 3) [base] in the world of
    ``sdf``; each clearance's change since ``prev_clearance`` (zero when None, and for the envs where ``fresh``
    (E,) bool), or with ``window`` its change per tick over the window's ticks (``prev_clearance`` unused).
    ``T_links``: ``kin.link_transforms(q)`` if the caller has it. Returns (features (E, feature_dim),
    clearance (E, links + 8) for the next tick)."""
    centres, radii = kin.spheres(kin.link_transforms(q) if T_links is None else T_links)
    d, g = clearance_and_grad(sdf, centres, radii)  # (E, S), (E, S, 3)
    links = kin.sphere_link.unique()
    member = kin.sphere_link[None, :] == links[:, None]  # (L, S)
    masked = torch.where(member[None], d[:, None, :], torch.full_like(d[:, None, :], float("inf")))
    d_link, arg = masked.min(-1)  # (E, L)
    g_link = torch.gather(g, 1, arg[..., None].expand(-1, -1, 3))  # (E, L, 3)
    d_c, g_c = clearance_and_grad(sdf, corners, 0.0)
    clearance = torch.cat([d_link, d_c], 1)
    if window is not None:
        change = window.change(clearance, fresh)
    else:
        change = clearance - prev_clearance if prev_clearance is not None else torch.zeros_like(clearance)
        if fresh is not None:
            change = torch.where(fresh[:, None], torch.zeros_like(change), change)
    E = clearance.shape[0]
    grads = torch.cat([g_link, g_c], 1).reshape(E, -1)
    return torch.cat([clearance, grads, change], 1), clearance


def robot_and_tool_cells(kin: TorchKinematics, T_links: torch.Tensor, tool_size: torch.Tensor,
                         tool_offset: torch.Tensor, centres: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(E, N) bool each: the cell centres (N, 3) inside one of the robot's collision spheres at the link
    transforms ``T_links`` (``kin.link_transforms``), and inside its tool box (full size, offset (E, 3) in the
    TCP frame)."""
    c, r = kin.spheres(T_links)
    pts = centres[None]
    inside = ((pts[:, :, None] - c[:, None]).norm(dim=-1) < r).any(-1)  # (E, N, S) -> (E, N)
    centre, R = tool_box_pose(T_links[:, -1], tool_offset)
    local = (pts - centre[:, None]) @ R  # into the tool frame
    return inside, (local.abs() <= tool_size[:, None] / 2).all(-1)


def self_cells(kin: TorchKinematics, q: torch.Tensor, tool_size: torch.Tensor, tool_offset: torch.Tensor,
               centres: torch.Tensor, T_links: torch.Tensor | None = None) -> torch.Tensor:
    """(E, N) bool: the cell centres (N, 3) inside one of the robot's collision spheres at q (E, 6), or inside
    its tool box (:func:`robot_and_tool_cells`): the robot's own cells, which an occupancy grid's clearance leaves
    out. ``T_links``: ``kin.link_transforms(q)`` if the caller has it."""
    robot, tool = robot_and_tool_cells(kin, kin.link_transforms(q) if T_links is None else T_links, tool_size,
                                       tool_offset, centres)
    return robot | tool


def seen_cells(kin: TorchKinematics, occupied: torch.Tensor, q: torch.Tensor, tool_size: torch.Tensor,
               tool_offset: torch.Tensor, centres: torch.Tensor, T_links: torch.Tensor | None = None) -> torch.Tensor:
    """(E, X, Y, Z) bool: the occupied cells (E, X, Y, Z) less the robot's own at q (E, 6) and its tool box's
    (:func:`self_cells`), the cells an occupancy grid's clearance reads. On the CPU the own-cell test runs on the
    cells occupied in some env only (the same test, cell by cell, on fewer cells); on CUDA on every cell, which
    keeps the tick free of a host sync."""
    T = kin.link_transforms(q) if T_links is None else T_links
    E = occupied.shape[0]
    flat = occupied.reshape(E, -1)
    if centres.device.type != "cpu":
        return occupied & ~self_cells(kin, q, tool_size, tool_offset, centres, T_links=T).view_as(occupied)
    some = torch.nonzero(flat.any(0)).squeeze(1)
    out = torch.zeros_like(flat)
    if some.numel():
        own = self_cells(kin, q, tool_size, tool_offset, centres[some], T_links=T)
        out[:, some] = flat[:, some] & ~own
    return out.view_as(occupied)


class OccupancySDF:
    """Signed distance [m] to the collidable world as an occupancy grid sees it: the table top exactly (the robot
    stands on it: base frame z = 0) and every occupied cell (E, X, Y, Z) bool above the grid's bottom layer as a
    cube of half side ``cube_half_m`` about its centre (``centres`` (X*Y*Z, 3)). The bottom layer is left out: its
    cells all touch the table, which is exact here (an obstacle's lowest voxel is then seen from the layer above).
    Built once per grid, called on points (E, P, 3) -> (E, P), as often as the features' probes need.

    Two ways to the same value, chosen by the device (``method`` "auto") or named:

    - ``"dense"``: every probe against every occupied cell, chunked over envs (``chunk``). For CUDA, where the
      batched trainer and evaluator run it.
    - ``"nearest"``: only the cells that can hold a probe's minimum, found with a k-d tree of each env's occupied
      centres (scipy). For the CPU: the deployed policy service and the CPU's batched evaluator. Exact, not an
      approximation: a cube of half side h holds the ball of radius h about its centre and lies in the ball of
      radius h*sqrt(3), so with D the distance to the nearest occupied centre, a cell whose centre is farther than
      D + h*(sqrt(3) - 1) cannot be nearer than the nearest centre's own cube. Its candidates' distances are the
      dense path's arithmetic on the same values, so the two agree to the last bit
      (tests/test_occupancy_policy.py); ``bench/occupancy_features.py`` times both."""

    NEAREST_K = 16
    """centres asked of the tree per probe; a probe with more candidates than these is checked against all its
    env's cells (a flat wall of cells 0.5 m away has about 13)"""

    def __init__(self, occupied: torch.Tensor, centres: torch.Tensor, cube_half_m: float = OCCUPANCY_CUBE_HALF_M,
                 method: str = "auto", chunk: int = 64):
        if method == "auto":
            method = "nearest" if centres.device.type == "cpu" else "dense"
        if method not in ("dense", "nearest"):
            raise ValueError(f"an occupancy SDF method of 'auto', 'dense' or 'nearest', got {method!r}")
        keep = occupied.clone()
        keep[..., 0] = False
        self.flat = keep.reshape(keep.shape[0], -1)
        self.centres, self.method, self.chunk = centres, method, chunk
        self.half = torch.full((3,), cube_half_m, device=centres.device, dtype=centres.dtype)
        self._trees: list | None = None
        if method == "nearest":
            from scipy.spatial import cKDTree

            c64 = centres.detach().cpu().double().numpy()
            self._cells = [torch.nonzero(f).squeeze(1) for f in self.flat.cpu()]
            self._trees = [cKDTree(c64[i.numpy()]) if i.numel() else None for i in self._cells]
            # float32 rounding of the cube distances is far below this; the bound itself is exact
            self._margin = cube_half_m * (3 ** 0.5 - 1) + 1e-5

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        d = self._dense(points) if self.method == "dense" else self._nearest(points)
        return torch.minimum(d, table_sdf(points))

    def _dense(self, points: torch.Tensor) -> torch.Tensor:
        E, out = points.shape[0], []
        for a in range(0, E, self.chunk):
            pts, occ = points[a:a + self.chunk], self.flat[a:a + self.chunk]
            k = max(int(occ.sum(-1).max()), 1)
            # each env's occupied cells first (a stable sort of the mask), padded with cells masked out
            order = torch.sort(occ.to(torch.int8), dim=-1, descending=True, stable=True).indices[:, :k]
            cells = self.centres[order]  # (e, k, 3)
            valid = torch.gather(occ, 1, order)  # (e, k)
            d = box_sdf_local(pts[:, :, None, :] - cells[:, None], self.half)
            out.append(d.masked_fill(~valid[:, None, :], float("inf")).min(-1).values)
        return torch.cat(out)

    def _nearest(self, points: torch.Tensor) -> torch.Tensor:
        assert self._trees is not None
        E, P, _ = points.shape
        out = torch.full((E, P), float("inf"), dtype=points.dtype, device=points.device)
        p64 = points.detach().cpu().double().numpy()
        for e, (tree, cells) in enumerate(zip(self._trees, self._cells)):
            if tree is None:
                continue
            n = cells.numel()
            k = min(self.NEAREST_K, n)
            dist, j = tree.query(p64[e], k=k)
            dist, j = dist.reshape(P, k), j.reshape(P, k)
            near = cells[torch.from_numpy(j)]  # (P, k) cell indices, nearest first
            d = box_sdf_local(points[e][:, None, :] - self.centres[near], self.half)  # (P, k)
            d = d.min(-1).values  # the cells past the bound cannot hold the minimum, nor lower it
            if k < n:  # probes whose candidates may run past the k asked: all of the env's cells
                more = torch.from_numpy(dist[:, -1] <= dist[:, 0] + self._margin)
                if bool(more.any()):
                    rest = box_sdf_local(points[e][more][:, None, :] - self.centres[cells][None], self.half)
                    d[more] = rest.min(-1).values
            out[e] = d
        return out


class OccupancyFeatures:
    """:func:`features` of an occupancy grid, one per control tick, for E robots: the occupied cells less the
    robot's own (:func:`self_cells`) through :class:`OccupancySDF`. Keeps the last clearances for the change
    (a :class:`ClearanceWindow` of ``change_ticks``); :meth:`reset` (or ``fresh``) starts it again (an episode's
    start, a restarted joint history)."""

    def __init__(self, kin: TorchKinematics | None = None, workspace: Workspace = INDY7.workspace,
                 device="cpu", cube_half_m: float = OCCUPANCY_CUBE_HALF_M, change_ticks: int = 1,
                 method: str = "auto"):
        self.kin = kin or TorchKinematics(device=device)
        self.dims = workspace.dims
        self.centres = voxel_centres(workspace, device)
        self.cube_half_m = cube_half_m
        self.method = method  # OccupancySDF's
        self.window = ClearanceWindow(change_ticks)

    @property
    def dim(self) -> int:
        return feature_dim(self.kin)

    def reset(self) -> None:
        self.window.reset()

    def __call__(self, occupied: torch.Tensor, q: torch.Tensor, tool_size: torch.Tensor,
                 tool_offset: torch.Tensor, fresh: torch.Tensor | None = None) -> torch.Tensor:
        """occupied (E, X, Y, Z) bool, q (E, 6), tool size and offset (E, 3) [TCP frame] -> (E, dim)."""
        if tuple(occupied.shape[1:]) != tuple(self.dims):
            raise ValueError(f"an occupancy grid of {tuple(occupied.shape[1:])} cells; the workspace is {self.dims}")
        T = self.kin.link_transforms(q)
        seen = seen_cells(self.kin, occupied, q, tool_size, tool_offset, self.centres, T_links=T)
        feats, _ = features(self.kin, OccupancySDF(seen, self.centres, self.cube_half_m, self.method), q,
                            tool_corners(T[:, -1], tool_size, tool_offset), None, fresh, T_links=T,
                            window=self.window)
        return feats
