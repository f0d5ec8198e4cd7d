"""The deploy path's voxelizer: a depth frame -> the workspace grid of cell states, in NVIDIA Warp on CPU or CUDA.

Two kernels per frame (``_kernels.py``; the maths, step by step, is ``reference.py``'s, which they match cell
for cell): ``mark_points`` (one thread per pixel: its point in base, the cell it falls in) and ``classify`` (one
thread per cell: OCCUPIED, or its centre projected into the image: FREE or UNKNOWN). The result is what
``perception/voxels`` carries (``grid.py``). Warp is imported when a :class:`Voxelizer` is built, not when this
module is, so the library and the training package stay free of it; :meth:`Voxelizer.warmup` launches every
kernel once, so that compiling and loading them (seconds on the CPU the first time, then the kernel cache)
happens at start-up and not on the first frame.

    vox = Voxelizer(VoxelizerConfig(device="cpu"))
    vox.warmup((480, 640))
    cells = vox.voxelize(CameraFrame.from_message(depth_frame))  # (12, 20, 12) uint8
    msg = grid.encode_grid(cells, seq, depth_frame.header.origin_stamp_ns)
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass, field

import numpy as np

from cobotguard.perception.frame import CameraFrame
from cobotguard.robot.table import INDY7, Workspace

WARP_HINT = "warp is not installed: install the learn extra (pip install -e '.[learn]'; pins in pyproject.toml)"


@dataclass(frozen=True)
class VoxelizerConfig:
    """``device``: ``"cpu"``, ``"cuda"`` or ``"cuda:N"`` (Warp's device names); ``workspace``: the grid;
    ``cols_per_thread``: pixels of a row per kernel thread, 0 = auto (1 on CUDA, a whole row on the CPU)."""

    device: str = "cpu"
    workspace: Workspace = field(default_factory=lambda: INDY7.workspace)
    cols_per_thread: int = 0

    def __post_init__(self) -> None:
        if re.fullmatch(r"cpu|cuda(:\d+)?", self.device) is None:
            raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")
        if self.cols_per_thread < 0:
            raise ValueError(f"cols_per_thread must be >= 0 (0 = auto), got {self.cols_per_thread}")


@functools.cache
def _corners(workspace: Workspace) -> np.ndarray:
    """The 8 corners (8, 3) of the workspace box in base."""
    lo, hi = workspace.lower_m, workspace.upper_m
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def workspace_window(frame: CameraFrame, workspace: Workspace, margin_px: int = 2) -> tuple[int, int, int, int]:
    """The pixels that can see the workspace: rows [v0, v1) x columns [u0, u1) of ``frame``, possibly empty.

    Why it is safe: with all 8 corners of the box in front of the camera, the box projects inside the convex
    hull of the corners' projections, so a pixel outside their bounding rectangle has no point of the box on
    its ray. The margin covers float32 rounding: a ray 2 px outside the rectangle passes the box at >= 0.2 mm
    at depths >= 0.3 m (f <= 1500 px, field <= 90 degrees), where a point's rounding is ~1e-6 m, so no point
    that the reference puts inside the box is dropped. With a corner behind the camera (or within 1 mm of its
    plane), the whole image."""
    H, W = frame.shape
    p = (_corners(workspace) - frame.p_base_cam_m) @ frame.R_base_cam  # rows: R^T (c - o)
    if p[:, 2].min() <= 1e-3:
        return 0, H, 0, W
    u = frame.fx * p[:, 0] / p[:, 2] + frame.cx
    v = frame.fy * p[:, 1] / p[:, 2] + frame.cy

    def span(a: np.ndarray, n: int) -> tuple[int, int]:
        a0, a1 = int(np.clip(np.floor(a.min()) - margin_px, 0, n)), int(np.clip(np.ceil(a.max()) + margin_px + 1, 0, n))
        return (a0, a1) if a0 < a1 else (0, 0)

    (v0, v1), (u0, u1) = span(v, H), span(u, W)
    return v0, v1, u0, u1


def _import_warp():
    try:
        import warp as wp
    except ModuleNotFoundError as e:
        if e.name != "warp":
            raise
        raise ModuleNotFoundError(WARP_HINT, name="warp") from e
    wp.config.log_level = wp.LOG_WARNING  # no banner or kernel-load lines on stdout
    wp.init()
    return wp


class Voxelizer:
    """Depth frames -> (nx, ny, nz) uint8 cell states on one Warp device. Buffers are allocated per image size and
    reused; not thread-safe (one per thread)."""

    def __init__(self, cfg: VoxelizerConfig = VoxelizerConfig()):
        wp = _import_warp()
        from cobotguard.perception import _kernels

        if cfg.device.startswith("cuda") and not wp.is_cuda_available():
            raise ValueError(f"device {cfg.device!r}: Warp sees no CUDA device; use device='cpu'")
        self.cfg, self._wp, self._k = cfg, wp, _kernels
        self.device = wp.get_device(cfg.device)
        ws = cfg.workspace
        self._dims = ws.dims
        self._lower = wp.vec3(*ws.lower_m)
        n = int(np.prod(self._dims))
        self._occupied = wp.zeros(n, dtype=wp.uint8, device=self.device)
        self._states = wp.zeros(n, dtype=wp.uint8, device=self.device)
        self._shape: tuple[int, int] | None = None

    def _depth_buffers(self, shape: tuple[int, int]):
        """(host staging array as numpy, device array) of ``shape`` uint16; one pair, replaced on a new size."""
        wp = self._wp
        if self._shape != shape:
            pinned = self.device.is_cuda  # page-locked host memory: a faster upload
            self._host = wp.zeros(shape, dtype=wp.uint16, device="cpu", pinned=pinned)
            self._dev = self._host if self.device.is_cpu else wp.zeros(shape, dtype=wp.uint16, device=self.device)
            self._host_np = self._host.numpy()  # a view on the CPU
            self._shape = shape
        return self._host_np, self._dev

    def voxelize(self, frame: CameraFrame) -> np.ndarray:
        """Frame -> (nx, ny, nz) uint8 cell states (``grid.FREE`` / ``UNKNOWN`` / ``OCCUPIED``)."""
        wp, K = self._wp, self._k
        host, dev = self._depth_buffers(frame.shape)
        np.copyto(host, frame.depth_raw)
        if dev is not self._host:
            wp.copy(dev, self._host)
        k = frame.kernel_constants()
        common = (k["fx"], k["fy"], k["cx"], k["cy"], k["scale"], k["min_range"], k["max_range"],
                  wp.mat33(*k["R"].reshape(-1)), wp.vec3(*k["o"]), self._lower, np.float32(self.cfg.workspace.voxel_m))
        nx, ny, nz = self._dims
        v0, v1, u0, u1 = workspace_window(frame, self.cfg.workspace)
        cols = self.cfg.cols_per_thread or (1 if self.device.is_cuda else max(u1 - u0, 1))
        self._occupied.zero_()
        if v1 > v0 and u1 > u0:
            wp.launch(K.mark_points, dim=(v1 - v0) * -(-(u1 - u0) // cols),
                      inputs=(dev, v0, u0, u1, cols, *common, nx, ny, nz, self._occupied), device=self.device)
        wp.launch(K.classify, dim=nx * ny * nz, inputs=(dev, *common, ny, nz, self._occupied, self._states),
                  device=self.device)
        return self._states.numpy().reshape(self._dims).copy()  # numpy() waits for the device

    def warmup(self, shape: tuple[int, int] = (INDY7.camera.height_px, INDY7.camera.width_px)) -> None:
        """Compile / load and launch every kernel once, on a blank frame of ``shape`` (H, W) (its buffers stay)."""
        self.voxelize(blank_frame(shape))


def blank_frame(shape: tuple[int, int]) -> CameraFrame:
    """A frame of no returns from a camera at the origin looking down the base -x axis: the workspace (x > 0) is
    behind it, so its window is the whole image and both kernels run."""
    R_base_cam = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical x, y, z = base y, -z, -x
    return CameraFrame(np.zeros(shape, np.uint16), 1.0, 1.0, 0.0, 0.0, 0.001, 0.1, 1.0, R_base_cam, np.zeros(3))
