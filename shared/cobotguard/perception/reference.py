"""The voxelization maths in numpy: the reference the Warp kernels (``_kernels.py``) are tested against, cell
for cell (``tests/test_perception_voxelize.py``).

Float32 throughout, with the kernels' order of operations written out term by term (no matmul, whose
summation order BLAS chooses) and the kernels compiled without FMA contraction, so both round alike and the
grids match exactly, also for a point on a cell face.

1. Point cloud (every pixel with a return in range): p_base = o + z * (R_base_cam @ ((u - cx) / fx, (v - cy) / fy, 1)),
   as the training sim's ``depth_to_points`` (``training/cobotguard_train/sim/camera.py``).
2. Occupied: a cell holding >= 1 point, ``floor((p - lower) / voxel)`` (the training sim's ``voxelize``).
3. Free or unknown (the other cells), by projecting each cell centre c into the image, as the training sim's
   ``occluded`` label (``training/cobotguard_train/sim/labels.py``) on the measured depth: p_cam = R^T (c - o);
   the centre is seen if its depth z = p_cam.z is in [min_range, max_range], it projects to a pixel
   (column floor(fx x / z + cx + 0.5), row likewise) of the image, that pixel has a return d in range, and
   z <= d + voxel / 2 (at most half a cell behind the surface). Seen: FREE; else UNKNOWN.
"""

from __future__ import annotations

import numpy as np

from cobotguard.perception.frame import CameraFrame
from cobotguard.perception.grid import FREE, OCCUPIED, UNKNOWN
from cobotguard.robot.table import INDY7, Workspace

f32 = np.float32


def _valid_depth(raw: np.ndarray, k: dict) -> tuple[np.ndarray, np.ndarray]:
    """Raw uint16 (...) -> depth [m] float32 (...) and whether it is a return in range (...)."""
    z = raw.astype(np.float32) * k["scale"]
    return z, (raw != 0) & (z >= k["min_range"]) & (z <= k["max_range"])


def points(frame: CameraFrame) -> np.ndarray:
    """Frame -> (N, 3) float32 points in base, one per pixel with a return in range (row-major pixel order)."""
    k = frame.kernel_constants()
    z, ok = _valid_depth(frame.depth_raw, k)
    v, u = np.nonzero(ok)
    z = z[v, u]
    dx = (u.astype(np.float32) - k["cx"]) / k["fx"]
    dy = (v.astype(np.float32) - k["cy"]) / k["fy"]
    R, o = k["R"], k["o"]
    # ray direction in base (optical z = 1), then the point at depth z along it
    b = [R[r, 0] * dx + R[r, 1] * dy + R[r, 2] for r in range(3)]
    return np.stack([o[r] + z * b[r] for r in range(3)], axis=1)


def cell_centres(workspace: Workspace = INDY7.workspace) -> np.ndarray:
    """(nx * ny * nz, 3) float32 centres of the grid's cells in base, in the bus byte order (x slowest)."""
    lower, voxel = np.asarray(workspace.lower_m, np.float32), f32(workspace.voxel_m)
    ijk = np.indices(workspace.dims).reshape(3, -1).T.astype(np.float32)
    return np.stack([lower[r] + (ijk[:, r] + f32(0.5)) * voxel for r in range(3)], axis=1)


def occupied_cells(p: np.ndarray, workspace: Workspace = INDY7.workspace) -> np.ndarray:
    """Points (N, 3) float32 in base -> (nx, ny, nz) bool, True where >= 1 point falls inside."""
    lower, voxel = np.asarray(workspace.lower_m, np.float32), f32(workspace.voxel_m)
    ijk = np.floor((p - lower) / voxel).astype(np.int64)
    inside = ((ijk >= 0) & (ijk < np.asarray(workspace.dims))).all(axis=1)
    grid = np.zeros(workspace.dims, dtype=bool)
    grid[tuple(ijk[inside].T)] = True
    return grid


def seen_cells(frame: CameraFrame, workspace: Workspace = INDY7.workspace) -> np.ndarray:
    """Frame -> (nx, ny, nz) bool, True where the cell centre is seen (step 3 of the module docstring)."""
    k = frame.kernel_constants()
    R, o = k["R"], k["o"]
    H, W = frame.shape
    c = cell_centres(workspace)
    r = [c[:, a] - o[a] for a in range(3)]
    x, y, z = (R[0, a] * r[0] + R[1, a] * r[1] + R[2, a] * r[2] for a in range(3))  # R^T (c - o)
    in_range = (z >= k["min_range"]) & (z <= k["max_range"])
    zs = np.where(in_range, z, f32(1.0))  # only to keep the division quiet where the answer is already "no"
    u = k["fx"] * x / zs + k["cx"] + f32(0.5)
    v = k["fy"] * y / zs + k["cy"] + f32(0.5)
    in_img = in_range & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    col = np.floor(np.where(in_img, u, 0)).astype(np.int64)
    row = np.floor(np.where(in_img, v, 0)).astype(np.int64)
    d, ok = _valid_depth(frame.depth_raw[row, col], k)
    return (in_img & ok & (z <= d + f32(0.5) * f32(workspace.voxel_m))).reshape(workspace.dims)


def voxelize(frame: CameraFrame, workspace: Workspace = INDY7.workspace) -> np.ndarray:
    """Frame -> (nx, ny, nz) uint8 cell states (``grid.FREE`` / ``UNKNOWN`` / ``OCCUPIED``)."""
    occ = occupied_cells(points(frame), workspace)
    seen = seen_cells(frame, workspace)
    return np.where(occ, OCCUPIED, np.where(seen, FREE, UNKNOWN)).astype(np.uint8)
