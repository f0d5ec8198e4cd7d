"""A depth frame as the voxelizers take it: the raw image, its intrinsics and range, the camera pose in base.

Built from a ``messages.DepthFrame`` (the bus) by :meth:`CameraFrame.from_message`, which checks what the
maths relies on and raises ``messages.DecodeError`` otherwise. The pixel convention is the sim's and the
training sim's (``shared/cobotguard/sim/camera.py``): pixel (row v, column u) looks along
``R_base_cam @ ((u - cx) / fx, (v - cy) / fy, 1)`` from ``p_base_cam_m``, and its value times ``depth_scale_m`` is
the depth along the optical axis (z), as a D435 reports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from cobotguard.geometry import quat_to_matrix
from cobotguard.interface import messages as M
from cobotguard.interface.keys import DEPTH_MAX_HEIGHT_PX, DEPTH_MAX_WIDTH_PX


@dataclass(frozen=True)
class CameraFrame:
    """depth_raw (H, W) uint16, ``depth_scale_m`` metres per unit, 0 = no return; a value whose depth lies outside
    [min_range_m, max_range_m] counts as no return too. fx, fy, cx, cy [px]; R_base_cam (3, 3) (columns: optical
    x right, y down, z forward, in base); p_base_cam_m (3,) the optical centre in base; origin_stamp_ns: the
    sensor frame's stamp (for the grid's header)."""

    depth_raw: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale_m: float
    min_range_m: float
    max_range_m: float
    R_base_cam: np.ndarray
    p_base_cam_m: np.ndarray
    origin_stamp_ns: int = 0

    def __post_init__(self) -> None:
        d = self.depth_raw
        if not (isinstance(d, np.ndarray) and d.dtype == np.uint16 and d.ndim == 2 and min(d.shape) > 0):
            raise M.DecodeError(f"depth_raw must be (H, W) uint16, got {getattr(d, 'shape', None)} "
                                f"{getattr(d, 'dtype', type(d).__name__)}")
        if d.shape[0] > DEPTH_MAX_HEIGHT_PX or d.shape[1] > DEPTH_MAX_WIDTH_PX:
            raise M.DecodeError(f"depth frame {d.shape[1]}x{d.shape[0]} is over the largest depth mode "
                                f"{DEPTH_MAX_WIDTH_PX}x{DEPTH_MAX_HEIGHT_PX} (DEPTH_MAX_WIDTH_PX/HEIGHT_PX)")
        values = dict(fx=self.fx, fy=self.fy, cx=self.cx, cy=self.cy, depth_scale_m=self.depth_scale_m,
                      min_range_m=self.min_range_m, max_range_m=self.max_range_m)
        for name, v in values.items():
            if not math.isfinite(v):
                raise M.DecodeError(f"depth frame {name}: non-finite value {v}")
        if self.fx <= 0 or self.fy <= 0 or self.depth_scale_m <= 0:
            raise M.DecodeError(f"depth frame: fx, fy and depth_scale_m must be > 0, got {self.fx}, {self.fy}, "
                                f"{self.depth_scale_m}")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise M.DecodeError(f"depth frame: range must satisfy 0 <= min < max, got [{self.min_range_m}, "
                                f"{self.max_range_m}]")
        R, p = np.asarray(self.R_base_cam), np.asarray(self.p_base_cam_m)
        if R.shape != (3, 3) or p.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(p).all()):
            raise M.DecodeError(f"camera pose must be a finite (3, 3) rotation and (3,) position, got {R.shape}, "
                                f"{p.shape}")
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise M.DecodeError("R_base_cam is not a rotation")

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth_raw.shape  # type: ignore[return-value]

    @classmethod
    def from_message(cls, frame) -> CameraFrame:
        """``messages.DepthFrame`` -> CameraFrame (the image is a read-only view of the message's bytes)."""
        w, h = int(frame.width), int(frame.height)
        if w <= 0 or h <= 0 or len(frame.data) != 2 * w * h:
            raise M.DecodeError(f"DepthFrame: {len(frame.data)} bytes for {w}x{h} uint16")
        if w > DEPTH_MAX_WIDTH_PX or h > DEPTH_MAX_HEIGHT_PX:  # before reshaping a hostile size
            raise M.DecodeError(f"DepthFrame: {w}x{h} is over the largest depth mode")
        q = M.finite_vector(frame.q_base_cam_wxyz, 4, "DepthFrame.q_base_cam_wxyz")
        if np.linalg.norm(q) < 1e-6:
            raise M.DecodeError("DepthFrame.q_base_cam_wxyz is not a rotation")
        return cls(
            depth_raw=np.frombuffer(frame.data, dtype="<u2").reshape(h, w),
            fx=frame.fx, fy=frame.fy, cx=frame.cx, cy=frame.cy, depth_scale_m=frame.depth_scale_m,
            min_range_m=frame.min_range_m, max_range_m=frame.max_range_m,
            R_base_cam=quat_to_matrix(q),
            p_base_cam_m=M.finite_vector(frame.p_base_cam_m, 3, "DepthFrame.p_base_cam_m"),
            origin_stamp_ns=int(frame.header.origin_stamp_ns),
        )

    def strided(self, stride: int) -> CameraFrame:
        """Every ``stride``-th pixel in u and v, as the training sim renders (``CameraConfig.stride``): its ray j is
        the centre of pixel block j, u = (j + 0.5) * stride - 0.5; here pixel u = j * stride + (stride - 1) // 2,
        the same ray for an odd stride, half a pixel from it for an even one. Intrinsics follow: fx / stride,
        (cx - offset) / stride. A model trained on strided renders sees the point density it was trained on."""
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if stride == 1:
            return self
        off = (stride - 1) // 2
        return replace(self, depth_raw=np.ascontiguousarray(self.depth_raw[off::stride, off::stride]),
                       fx=self.fx / stride, fy=self.fy / stride, cx=(self.cx - off) / stride,
                       cy=(self.cy - off) / stride)

    def kernel_constants(self) -> dict:
        """The frame's numbers in float32, as both voxelizers compute with them (one rounding, one place)."""
        f = np.float32
        return dict(fx=f(self.fx), fy=f(self.fy), cx=f(self.cx), cy=f(self.cy), scale=f(self.depth_scale_m),
                    min_range=f(self.min_range_m), max_range=f(self.max_range_m),
                    R=np.asarray(self.R_base_cam, dtype=np.float32), o=np.asarray(self.p_base_cam_m, np.float32))


def decode_depth(payload: bytes) -> tuple[CameraFrame, int]:
    """A ``sensor/depth`` payload -> (frame, its origin stamp [ns]), through the one decoding path
    (``messages.decode_stream``); the services' depth subscribers (``node.Latest``) take this as their decoder."""
    msg = M.decode_stream("depth", payload)
    return CameraFrame.from_message(msg), msg.header.origin_stamp_ns
