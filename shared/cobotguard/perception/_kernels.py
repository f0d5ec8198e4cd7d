"""Warp kernels of the voxelizer. Imported only by :class:`cobotguard.perception.voxelize.Voxelizer` (never at import
time of the library, never by training/); the maths is ``reference.py``'s, operation for operation.

FMA contraction is off for this module (``fuse_fp``, i.e. nvrtc ``--fmad=false`` on CUDA): a fused multiply-add
rounds once where numpy rounds twice, which would move a point lying on a cell face into the neighbouring cell
and break the exact match with the reference. (On the CPU, Warp's generated C++ keeps every operation its own
statement, which clang does not contract; with the option on, a test of 10^5 random ``c + d * (a * b + a * c + b)``
still matched numpy bit for bit there.)
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"fuse_fp": False, "enable_backward": False})

FREE = wp.constant(wp.uint8(0))
UNKNOWN = wp.constant(wp.uint8(127))
OCCUPIED = wp.constant(wp.uint8(255))


@wp.func
def in_range(raw: wp.uint16, scale: float, min_range: float, max_range: float) -> bool:
    z = float(raw) * scale
    return raw != wp.uint16(0) and z >= min_range and z <= max_range


@wp.kernel
def mark_points(depth: wp.array2d(dtype=wp.uint16), v0: int, u0: int, u1: int, cols: int, fx: float, fy: float,
                cx: float, cy: float, scale: float, min_range: float, max_range: float, R: wp.mat33, o: wp.vec3,
                lower: wp.vec3, voxel: float, nx: int, ny: int, nz: int, occupied: wp.array(dtype=wp.uint8)):
    """Pixels of the window rows [v0, ...) x columns [u0, u1) (``voxelize.workspace_window``: no pixel outside it
    can hold a point of the workspace), ``cols`` of a row per thread: each pixel's point in base -> occupied[cell]
    = 1 (every writer writes 1, so no atomics). On CUDA cols = 1 (a thread per pixel); on the CPU, where Warp
    runs the threads one after another, a whole row per thread saves the per-thread cost (~5 ns a thread)."""
    t = wp.tid()
    spans = (u1 - u0 + cols - 1) // cols
    v = v0 + t // spans
    ua = u0 + (t % spans) * cols
    dy = (float(v) - cy) / fy
    for u in range(ua, wp.min(ua + cols, u1)):
        raw = depth[v, u]
        if in_range(raw, scale, min_range, max_range):
            z = float(raw) * scale
            dx = (float(u) - cx) / fx
            px = o[0] + z * (R[0, 0] * dx + R[0, 1] * dy + R[0, 2])
            py = o[1] + z * (R[1, 0] * dx + R[1, 1] * dy + R[1, 2])
            pz = o[2] + z * (R[2, 0] * dx + R[2, 1] * dy + R[2, 2])
            i = int(wp.floor((px - lower[0]) / voxel))
            j = int(wp.floor((py - lower[1]) / voxel))
            k = int(wp.floor((pz - lower[2]) / voxel))
            if i >= 0 and i < nx and j >= 0 and j < ny and k >= 0 and k < nz:
                occupied[(i * ny + j) * nz + k] = wp.uint8(1)


@wp.kernel
def classify(depth: wp.array2d(dtype=wp.uint16), fx: float, fy: float, cx: float, cy: float, scale: float,
             min_range: float, max_range: float, R: wp.mat33, o: wp.vec3, lower: wp.vec3, voxel: float,
             ny: int, nz: int, occupied: wp.array(dtype=wp.uint8), states: wp.array(dtype=wp.uint8)):
    """One thread per cell: OCCUPIED if marked, else project its centre into the image: FREE if seen, else UNKNOWN."""
    c = wp.tid()
    if occupied[c] != wp.uint8(0):
        states[c] = OCCUPIED
        return
    i = c // (ny * nz)
    j = (c // nz) % ny
    k = c % nz
    rx = lower[0] + (float(i) + 0.5) * voxel - o[0]
    ry = lower[1] + (float(j) + 0.5) * voxel - o[1]
    rz = lower[2] + (float(k) + 0.5) * voxel - o[2]
    x = R[0, 0] * rx + R[1, 0] * ry + R[2, 0] * rz  # p_cam = R^T (c - o)
    y = R[0, 1] * rx + R[1, 1] * ry + R[2, 1] * rz
    z = R[0, 2] * rx + R[1, 2] * ry + R[2, 2] * rz
    state = UNKNOWN
    if z >= min_range and z <= max_range:
        uu = fx * x / z + cx + 0.5
        vv = fy * y / z + cy + 0.5
        if uu >= 0.0 and uu < float(depth.shape[1]) and vv >= 0.0 and vv < float(depth.shape[0]):
            raw = depth[int(wp.floor(vv)), int(wp.floor(uu))]
            if in_range(raw, scale, min_range, max_range):
                if z <= float(raw) * scale + 0.5 * voxel:
                    state = FREE
    states[c] = state
