"""Synthetic calibration scenes: a known camera and marker plate, and the images the camera would take of the
marker on the flange. What ``tests/test_calibration.py`` and ``bench/calibration_noise.py`` run the calibration
(:mod:`cobotguard.hardware.calibration`) on, so the pipeline is checked from images against a known truth.

A :class:`SyntheticCell` holds the truth: ``T_base_cam`` (4, 4), the optical frame (OpenCV: x right, y down, z
forward) in base, and ``T_flange_marker`` (4, 4), the marker's centre in the flange (the model's ``tcp`` frame).
For joints q the marker is at ``T_cam_marker = inv(T_base_cam) T_base_flange(q) T_flange_marker`` (flange by our
Pinocchio FK). :meth:`SyntheticCell.render` warps cv2.aruco's marker (with its white margin) into the camera with
the cell's intrinsics: a homography of the paper's corners, 2x supersampled and area-averaged, then Gaussian blur
and grey-level noise. The default cell (:meth:`SyntheticCell.default`) is the table's nominal camera moved by
(30, -20, 15) mm and ~2.5 deg, and a plate 15 mm off the flange centre, turned 29 deg.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from cobotguard.geometry import make_T, rpy_to_matrix
from cobotguard.hardware.calibration import Intrinsics, MarkerSpec, Observation

# The D435's infrared 1 stream at 1280x720 (87 deg HFOV: fx ~ 674 px; a round 640 here)
D435_IR_1280 = Intrinsics(1280, 720, 640.0, 640.0, 639.5, 359.5)


@dataclass(frozen=True, eq=False)
class SyntheticCell:
    """The truth of a synthetic calibration (module docstring): the stream's intrinsics, the marker, and the poses
    ``T_base_cam`` (4, 4) and ``T_flange_marker`` (4, 4)."""

    intr: Intrinsics
    marker: MarkerSpec
    T_base_cam: np.ndarray
    T_flange_marker: np.ndarray

    @staticmethod
    def default() -> SyntheticCell:
        from cobotguard.robot.table import INDY7

        cam = INDY7.camera
        return SyntheticCell(
            D435_IR_1280, MarkerSpec("DICT_4X4_50", 7, 0.10),
            make_T(cam.R_base_cam() @ rpy_to_matrix((0.03, -0.02, 0.025)),
                   np.asarray(cam.position_m) + [0.03, -0.02, 0.015]),
            make_T(rpy_to_matrix((0.03, -0.02, 0.5)), (0.012, -0.008, 0.004)))

    @cached_property
    def kin(self):
        """The Pinocchio arm model (:class:`cobotguard.control.kinematics.ArmKinematics`), built on first use."""
        from cobotguard.control.kinematics import ArmKinematics

        return ArmKinematics()

    def T_cam_marker(self, q_rad) -> np.ndarray:
        """Joints (6,) -> the true (4, 4) T_cam_marker."""
        return np.linalg.inv(self.T_base_cam) @ self.kin.fk(q_rad) @ self.T_flange_marker

    def project(self, T_cam_marker: np.ndarray, points: np.ndarray | None = None) -> np.ndarray:
        """Marker-frame points (N, 3) [m] (default: the marker's 4 corners) -> (N, 2) pixels, no image."""
        pts = self.marker.object_points() if points is None else points
        uv, _ = cv2.projectPoints(pts, cv2.Rodrigues(T_cam_marker[:3, :3])[0], T_cam_marker[:3, 3], self.intr.K(),
                                  None)
        return uv.reshape(-1, 2)

    def render(self, T_cam_marker: np.ndarray, rng: np.random.Generator, noise: float = 2.0, blur: float = 0.8,
               ss: int = 2) -> np.ndarray:
        """(H, W) uint8 infrared-like image of the marker (black square + 60/300 white margin) on grey 90.

        ``noise``: std of the additive Gaussian noise [grey levels]; ``blur``: Gaussian blur sigma [px], 0 for
        none; ``ss``: supersampling factor per axis (area-averaged down)."""
        intr, marker = self.intr, self.marker
        side, margin = 300, 60
        tex = cv2.aruco.generateImageMarker(marker.aruco_dictionary(), marker.marker_id, side, borderBits=1)
        tex = cv2.copyMakeBorder(tex, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
        n = tex.shape[0]
        k = n / side * marker.size_m / 2  # the paper's half side [m]
        paper = np.array([[-k, k, 0], [k, k, 0], [k, -k, 0], [-k, -k, 0]])
        K = intr.K().copy()  # the supersampled camera: pixel u's centre is at ss * u + (ss - 1) / 2 there
        K[:2, :2] *= ss
        K[0, 2], K[1, 2] = (intr.cx + 0.5) * ss - 0.5, (intr.cy + 0.5) * ss - 0.5
        dst, _ = cv2.projectPoints(paper, cv2.Rodrigues(T_cam_marker[:3, :3])[0], T_cam_marker[:3, 3], K, None)
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], np.float32)
        H = cv2.getPerspectiveTransform(src, dst.reshape(4, 2).astype(np.float32))
        size = (intr.width_px * ss, intr.height_px * ss)
        warped = cv2.warpPerspective(tex, H, size, flags=cv2.INTER_LINEAR).astype(float)
        mask = cv2.warpPerspective(np.full_like(tex, 255), H, size, flags=cv2.INTER_LINEAR).astype(float) / 255
        img = 90.0 * (1 - mask) + warped * mask
        img = cv2.resize(img, (intr.width_px, intr.height_px), interpolation=cv2.INTER_AREA)
        if blur:
            img = cv2.GaussianBlur(img, (0, 0), blur)
        return np.clip(img + rng.normal(0.0, noise, img.shape), 0, 255).astype(np.uint8)

    def render_q(self, q_rad, rng: np.random.Generator, noise: float = 2.0, blur: float = 0.8) -> np.ndarray:
        """:meth:`render` of the marker at joints ``q_rad`` (6,)."""
        return self.render(self.T_cam_marker(q_rad), rng, noise, blur)

    def visible(self, q_rad) -> bool:
        """The marker in front of the camera at 0.5-1.8 m, facing it within 50 deg, its paper inside the image;
        the flange above the table and no link frame below it."""
        from cobotguard.robot.kinematics import link_transforms

        T_cm = self.T_cam_marker(q_rad)
        p = T_cm[:3, 3]
        if not 0.5 < p[2] < 1.8 or -T_cm[:3, 2] @ (p / np.linalg.norm(p)) < np.cos(np.radians(50)):
            return False
        if self.kin.fk(q_rad)[2, 3] < 0.15 or min(T[2, 3] for T in link_transforms(q_rad).values()) < 0.0:
            return False
        uv = self.project(T_cm, self.marker.object_points() * 1.5)
        w, h = self.intr.width_px, self.intr.height_px
        return uv.min() > 10 and uv[:, 0].max() < w - 10 and uv[:, 1].max() < h - 10

    def random_poses(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n, 6) joint vectors uniform within the limits (less 0.1 rad) that pass :meth:`visible` (rejection)."""
        from cobotguard.robot.table import INDY7

        lo, hi = INDY7.lower_rad + 0.1, INDY7.upper_rad - 0.1
        out = []
        while len(out) < n:
            q = rng.uniform(lo, hi)
            if self.visible(q):
                out.append(q)
        return np.array(out)

    def observations(self, qs) -> list[Observation]:
        """Exact corners (no image) of joints (N, 6), named ``p0``, ``p1``, ..., for the checks that need none."""
        return [Observation(f"p{i}", q, self.project(self.T_cam_marker(q))) for i, q in enumerate(qs)]


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """Two (4, 4) poses -> (position error [mm], rotation error [deg]) of the estimate."""
    dr = cv2.Rodrigues(T_est[:3, :3].T @ T_true[:3, :3])[0]
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1000), float(np.degrees(np.linalg.norm(dr)))
