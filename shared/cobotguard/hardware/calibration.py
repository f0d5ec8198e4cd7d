"""Camera-to-base calibration of the fixed depth camera (eye-to-hand): an ArUco marker rides on the flange.

The pure core of ``cobotguard calibrate-camera`` (no camera, no bus): it takes images, the stream's intrinsics
and the measured joint vectors, and returns the camera's pose in the robot base frame, or a
:class:`CalibrationError` that says what to do.

Frames. ``base``: the robot base. ``flange``: the model's ``tcp`` frame, the tool flange face (link6 + 0.06 m,
where the gripper mounts), from the joints by our Pinocchio FK (:class:`cobotguard.control.kinematics.ArmKinematics`,
the URDF generated from the robot table). ``cam``: the optical frame (x right, y down, z forward, OpenCV) of the
stream whose images are used (infrared 1 = the D435's depth frame; colour: see ``T_depth_stream`` in
:meth:`CalibrationResult.extrinsics`). ``marker``: the printed square's centre, x right and y up in the printed
image, z out of the paper (OpenCV's ``SOLVEPNP_IPPE_SQUARE`` corner order: top-left, top-right, bottom-right,
bottom-left).

Method, pose i (robot-world/hand-eye, ``A X = Z B``; OpenCV's calibrateRobotWorldHandEye docs, with its
"world" our camera and its "camera" our marker):

    T_cam_marker_i = T_cam_base  T_base_flange_i  T_flange_marker        (both unknowns fixed over the poses)

1. Detect the marker (cv2.aruco, sub-pixel corners); an image without it is skipped with a warning.
2. ``T_cam_marker_i`` by ``cv2.solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)``: both of its (mirror) solutions.
3. Refuse degenerate motion before solving: hand-eye needs relative flange rotations about at least two
   different axes (Tsai & Lenz 1989; with one axis, the translation along it is unobservable).
4. Initial ``T_cam_base``, ``T_marker_flange`` by ``cv2.calibrateRobotWorldHandEye`` (Shah 2013), on each
   pose's better PnP solution first, then on the solution nearest to what the previous round predicts.
5. Refine both (12 parameters) with ``scipy.optimize.least_squares`` on the 4 corner reprojection errors of
   every pose (Huber loss, so one bad pose does not drag the rest), which weighs each pose by what the image
   actually measured instead of the PnP depth (poorly conditioned for one small marker).
6. Residuals per pose in px and in mm (the px error times depth / focal length: how far the corner missed,
   across the line of sight); poses above ``max(outlier_px, 3 x median)`` are flagged; the calibration is
   refused when its RMS is above ``max_rms_px`` or ``max_rms_mm``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares

from cobotguard.hardware.extrinsics import CameraExtrinsics

log = logging.getLogger("cobotguard.calibration")


class CalibrationError(ValueError):
    """The samples cannot give a trustworthy calibration; the message says why and what to change."""


@dataclass(frozen=True)
class MarkerSpec:
    """The printed ArUco marker: ``dictionary`` (a ``cv2.aruco.DICT_*`` name), ``marker_id``, and ``size_m``,
    the side of the black square (its outer edge, as OpenCV defines it), measured on the print [m]."""

    dictionary: str = "DICT_4X4_50"
    marker_id: int = 0
    size_m: float = 0.10

    def __post_init__(self) -> None:
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50, DICT_5X5_100)")
        if not 0 <= self.marker_id < self.aruco_dictionary().bytesList.shape[0]:
            raise ValueError(f"marker id {self.marker_id} is not in {self.dictionary}")
        if not 0.01 <= self.size_m <= 1.0:
            raise ValueError(f"marker size must be in [0.01, 1] m (the black square's side), got {self.size_m}")

    def aruco_dictionary(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def object_points(self) -> np.ndarray:
        """(4, 3) corners in the marker frame [m], in ArUco's detection order."""
        h = self.size_m / 2
        return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])

    def to_json(self) -> dict:
        return {"dictionary": self.dictionary, "marker_id": self.marker_id, "size_m": self.size_m}


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the stream the images come from [px]; ``dist``: OpenCV's (k1, k2, p1, p2, k3),
    which is librealsense's Brown-Conrady model (the D435 reports zeros for its infrared streams)."""

    width_px: int
    height_px: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        vals = np.array([self.fx, self.fy, self.cx, self.cy, *self.dist], dtype=float)
        if not np.all(np.isfinite(vals)) or self.fx <= 0 or self.fy <= 0 or self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"intrinsics must be finite with positive size and focal lengths, got {self}")
        if len(self.dist) != 5:
            raise ValueError(f"dist must hold 5 coefficients (k1, k2, p1, p2, k3), got {len(self.dist)}")

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict:
        return {"width_px": self.width_px, "height_px": self.height_px, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "dist": list(self.dist)}

    @staticmethod
    def from_json(obj: dict) -> Intrinsics:
        return Intrinsics(int(obj["width_px"]), int(obj["height_px"]), float(obj["fx"]), float(obj["fy"]),
                          float(obj["cx"]), float(obj["cy"]), tuple(float(v) for v in obj.get("dist", [0.0] * 5)))


@dataclass(frozen=True)
class CalibrationConfig:
    """The solve's acceptance rules (``cobotguard calibrate-camera solve --help``)."""

    min_poses: int = 8
    """poses with the marker found, at least (12 unknowns; fewer leave too little to average and check)"""
    min_rotation_deg: float = 15.0
    """the largest rotation between two flange poses must exceed this: small rotations amplify noise"""
    min_axis_spread: float = 0.05
    """second / first eigenvalue of the relative rotation axes' scatter: below it, the flange turned about one
    axis only (about +-18 deg of cone), and hand-eye cannot resolve the translation along it"""
    max_rms_px: float = 2.0
    """refuse above this corner reprojection RMS [px]"""
    max_rms_mm: float = 3.0
    """refuse above this RMS across the line of sight [mm] (the learned stack trains with 10 mm camera jitter)"""
    outlier_px: float = 2.0
    """a pose whose RMS is above max(this, 3 x the median pose RMS) is flagged as an outlier"""
    drop_outliers: bool = False
    """leave the flagged poses out and solve again (they are listed as skipped); off: flagged only"""

    def __post_init__(self) -> None:
        if self.min_poses < 3:
            raise ValueError(f"min_poses must be >= 3 (calibrateRobotWorldHandEye's minimum), got {self.min_poses}")


@dataclass(frozen=True)
class Observation:
    """One pose: its ``name`` (the sample's), joints ``q_rad`` (6,), detected corners ``corners_px`` (4, 2)."""

    name: str
    q_rad: np.ndarray
    corners_px: np.ndarray


@dataclass(frozen=True)
class PoseResidual:
    name: str
    rms_px: float
    max_px: float
    rms_mm: float
    outlier: bool = False


@dataclass(frozen=True)
class CalibrationResult:
    """``T_base_cam`` (4, 4): the image stream's optical frame in base; ``T_flange_marker`` (4, 4); the
    hand-eye start of the refinement; per-pose residuals; ``skipped``: (sample name, reason) left out."""

    T_base_cam: np.ndarray
    T_flange_marker: np.ndarray
    T_base_cam_initial: np.ndarray
    residuals: tuple[PoseResidual, ...]
    rms_px: float
    rms_mm: float
    skipped: tuple[tuple[str, str], ...] = field(default=())

    @property
    def outliers(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.residuals if r.outlier)

    def extrinsics(self, T_depth_stream: np.ndarray | None = None) -> CameraExtrinsics:
        """The file's content: the *depth* optical frame in base. ``T_depth_stream`` (4, 4) maps the image
        stream's optical frame into the depth frame (librealsense ``get_extrinsics_to``; identity for infrared 1)."""
        T = self.T_base_cam if T_depth_stream is None else self.T_base_cam @ np.linalg.inv(T_depth_stream)
        return CameraExtrinsics.from_matrix(T, source="calibrate-camera", rms_m=self.rms_mm / 1000.0)

    def report(self) -> str:
        """Human-readable summary: per-pose residuals, outliers, the result."""
        lines = [f"{'pose':<16} {'rms px':>7} {'max px':>7} {'rms mm':>7}"]
        for r in self.residuals:
            flag = "  OUTLIER" if r.outlier else ""
            lines.append(f"{r.name:<16} {r.rms_px:7.2f} {r.max_px:7.2f} {r.rms_mm:7.2f}{flag}")
        lines += [f"{name:<16} skipped: {why}" for name, why in self.skipped]
        p, rpy = self.T_base_cam[:3, 3], np.degrees(cv2.Rodrigues(self.T_base_cam[:3, :3])[0].ravel())
        lines.append(f"RMS {self.rms_px:.2f} px, {self.rms_mm:.2f} mm over {len(self.residuals)} poses")
        lines.append(f"T_base_cam: p = [{p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}] m, rotation vector [{rpy[0]:.2f}, "
                     f"{rpy[1]:.2f}, {rpy[2]:.2f}] deg")
        m = self.T_flange_marker[:3, 3] * 1000
        lines.append(f"T_flange_marker: p = [{m[0]:.1f}, {m[1]:.1f}, {m[2]:.1f}] mm")
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- detection
def detect_marker(image: np.ndarray, marker: MarkerSpec) -> np.ndarray | None:
    """(H, W) or (H, W, 3) uint8 image -> (4, 2) sub-pixel corners [px] of ``marker.marker_id``, or None when it
    is not found exactly once (two of the same id would be ambiguous)."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(marker.aruco_dictionary(), params).detectMarkers(gray)
    if ids is None:
        return None
    hits = [c for c, i in zip(corners, ids.ravel()) if int(i) == marker.marker_id]
    return hits[0].reshape(4, 2).astype(np.float64) if len(hits) == 1 else None


def marker_pose_candidates(corners_px: np.ndarray, marker: MarkerSpec, intr: Intrinsics) -> list[np.ndarray]:
    """(4, 2) corners -> the (4, 4) T_cam_marker solutions of IPPE-square PnP, best reprojection first.

    A small planar square has two poses mirrored about the line of sight that fit its corners almost equally
    well (Collins & Bartoli 2014): at 1 m, 0.5 px of corner noise is enough to prefer the wrong one."""
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(marker.object_points(), corners_px.reshape(4, 1, 2), intr.K(),
                                                np.asarray(intr.dist), flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if n < 1:
        raise CalibrationError("solvePnP found no marker pose")
    order = np.argsort(np.asarray(errs).ravel()[:n])
    return [_T(cv2.Rodrigues(rvecs[k])[0], tvecs[k].ravel()) for k in order]


def marker_pose(corners_px: np.ndarray, marker: MarkerSpec, intr: Intrinsics) -> np.ndarray:
    """(4, 2) corners -> (4, 4) T_cam_marker, the better-fitting IPPE solution."""
    return marker_pose_candidates(corners_px, marker, intr)[0]


def flange_poses(q_rad: np.ndarray) -> np.ndarray:
    """(N, 6) joints -> (N, 4, 4) T_base_flange, by the Pinocchio model of the robot table's URDF."""
    from cobotguard.control.kinematics import ArmKinematics

    kin = ArmKinematics()
    return np.stack([kin.fk(q) for q in np.asarray(q_rad, dtype=float)])


# ---------------------------------------------------------------------------------------------- checks
def check_motion(T_base_flange: np.ndarray, config: CalibrationConfig = CalibrationConfig()) -> None:
    """Raise :class:`CalibrationError` when the flange rotations cannot determine hand-eye (N, 4, 4)."""
    R = T_base_flange[:, :3, :3]
    axes, angles = [], []
    for i in range(len(R)):
        for j in range(i + 1, len(R)):
            rv = cv2.Rodrigues(R[i].T @ R[j])[0].ravel()  # relative rotation, in flange frame i
            a = float(np.linalg.norm(rv))
            angles.append(a)
            if a > np.radians(5.0):  # below this, a relative axis is mostly noise
                axes.append(rv / a)
    biggest = np.degrees(max(angles, default=0.0))
    if biggest < config.min_rotation_deg:
        raise CalibrationError(f"the flange hardly rotated between poses (largest relative rotation {biggest:.1f} "
                               f"deg, need > {config.min_rotation_deg:g}): tilt and turn the marker between poses")
    A = np.asarray(axes)
    w, V = np.linalg.eigh(A.T @ A / len(A))  # scatter of the unit axes: sign-free, ascending eigenvalues
    spread = w[1] / w[2]
    if spread < config.min_axis_spread:
        ax = V[:, 2]
        raise CalibrationError(
            f"degenerate motion: every rotation between poses is about one flange axis (~[{ax[0]:.2f}, {ax[1]:.2f}, "
            f"{ax[2]:.2f}], spread {spread:.3f} < {config.min_axis_spread:g}); rotate about at least two "
            "different axes (tilt the marker left/right and up/down, not only turn joint 5 or 6)")


# ---------------------------------------------------------------------------------------------- the solve
def calibrate_images(images, q_rad, names, marker: MarkerSpec, intr: Intrinsics,
                     config: CalibrationConfig = CalibrationConfig()) -> CalibrationResult:
    """Images (N of (H, W[, 3]) uint8), joints (N, 6), sample names -> the calibration. Images without the
    marker are skipped with a warning (and listed in ``skipped``); then :func:`calibrate`."""
    obs, skipped = [], []
    for img, q, name in zip(images, q_rad, names):
        c = detect_marker(img, marker)
        if c is None:
            why = f"marker {marker.dictionary} id {marker.marker_id} not found (exactly once) in the image"
            log.warning("%s: %s, pose skipped", name, why)
            skipped.append((name, why))
            continue
        obs.append(Observation(name, np.asarray(q, dtype=float), c))
    return calibrate(obs, marker, intr, config, skipped=tuple(skipped))


def calibrate(obs: list[Observation], marker: MarkerSpec, intr: Intrinsics,
              config: CalibrationConfig = CalibrationConfig(), skipped: tuple = ()) -> CalibrationResult:
    """Observations -> :class:`CalibrationResult`, or :class:`CalibrationError` (too few poses, degenerate
    motion, RMS above the limits). With ``config.drop_outliers``, flagged poses are left out (listed in
    ``skipped``) and the rest solved again, under the same rules."""
    result = _solve(obs, marker, intr, config, tuple(skipped))
    if config.drop_outliers and result.outliers:
        out = set(result.outliers)
        why = {r.name: f"outlier: {r.rms_px:.2f} px RMS, dropped (--drop-outliers)" for r in result.residuals}
        log.warning("dropping outlier poses %s and solving again", ", ".join(sorted(out)))
        result = _solve([o for o in obs if o.name not in out], marker, intr, config,
                        tuple(skipped) + tuple((n, why[n]) for n in sorted(out)))
    if result.rms_px > config.max_rms_px or result.rms_mm > config.max_rms_mm:
        bad = ", ".join(result.outliers) or "none flagged"
        raise CalibrationError(
            f"RMS {result.rms_px:.2f} px / {result.rms_mm:.2f} mm is above the limits ({config.max_rms_px:g} px, "
            f"{config.max_rms_mm:g} mm); outlier poses: {bad}. Check the marker size and id, that the marker "
            f"plate is rigid, that the arm had settled, and re-capture.\n{result.report()}")
    return result


def _solve(obs: list[Observation], marker: MarkerSpec, intr: Intrinsics, config: CalibrationConfig,
           skipped: tuple) -> CalibrationResult:
    """Steps 3-6 of the module doc, without the RMS limits."""
    if len(obs) < config.min_poses:
        raise CalibrationError(f"{len(obs)} poses with the marker found, need at least {config.min_poses}"
                               + (f" ({len(skipped)} skipped: {skipped[0][1]}, ...)" if skipped else ""))
    T_bf = flange_poses(np.stack([o.q_rad for o in obs]))
    check_motion(T_bf, config)
    T_cb0, T_fm0 = _initial(T_bf, [marker_pose_candidates(o.corners_px, marker, intr) for o in obs])
    corners = np.stack([o.corners_px for o in obs])  # (N, 4, 2)
    T_cb, T_fm = _refine(T_cb0, T_fm0, T_bf, corners, marker, intr)
    err_px, depth = _reprojection(T_cb, T_fm, T_bf, marker, intr, corners)
    if np.any(depth <= 0):
        raise CalibrationError("the refined solution puts the marker behind the camera: check the marker size, "
                               "id and the joint readings")
    err_mm = err_px * depth * 1000.0 / (0.5 * (intr.fx + intr.fy))  # (N, 4) miss across the line of sight
    pose_rms = np.sqrt(np.mean(err_px ** 2, axis=1))
    limit = max(config.outlier_px, 3.0 * float(np.median(pose_rms)))
    residuals = tuple(PoseResidual(o.name, float(pose_rms[i]), float(err_px[i].max()),
                                   float(np.sqrt(np.mean(err_mm[i] ** 2))), bool(pose_rms[i] > limit))
                      for i, o in enumerate(obs))
    return CalibrationResult(np.linalg.inv(T_cb), T_fm, np.linalg.inv(T_cb0), residuals,
                             float(np.sqrt(np.mean(err_px ** 2))), float(np.sqrt(np.mean(err_mm ** 2))), skipped)


def _initial(T_base_flange: np.ndarray, candidates: list[list[np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Hand-eye on each pose's best PnP solution; then each pose takes the candidate nearest in rotation to what
    that solution predicts, and hand-eye runs again until the choice settles (a mirrored PnP pose is ~2x the
    viewing angle off, far more than a start from mostly right poses is). -> (T_cam_base, T_flange_marker)."""
    chosen = [c[0] for c in candidates]
    for _ in range(5):
        T_cb, T_fm = _hand_eye(T_base_flange, np.stack(chosen))
        pred = T_cb @ T_base_flange @ T_fm
        new = [min(c, key=lambda T, P=P: _angle(T[:3, :3], P[:3, :3])) for c, P in zip(candidates, pred)]
        if all(a is b for a, b in zip(new, chosen)):
            break
        chosen = new
    return T_cb, T_fm


def _angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """The angle of the rotation between two rotation matrices [rad]."""
    return float(np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1.0) / 2.0, -1.0, 1.0)))


def _hand_eye(T_base_flange: np.ndarray, T_cam_marker: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's robot-world/hand-eye: its world2cam = our T_marker_cam, base2gripper = T_flange_base; it returns
    base2world = T_cam_base and gripper2cam = T_marker_flange. -> (T_cam_base, T_flange_marker)."""
    T_mc = np.linalg.inv(T_cam_marker)
    T_fb = np.linalg.inv(T_base_flange)
    R_cb, t_cb, R_mf, t_mf = cv2.calibrateRobotWorldHandEye(
        list(T_mc[:, :3, :3]), list(T_mc[:, :3, 3:]), list(T_fb[:, :3, :3]), list(T_fb[:, :3, 3:]),
        method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    return _T(R_cb, t_cb.ravel()), np.linalg.inv(_T(R_mf, t_mf.ravel()))


def _pack(T_cb: np.ndarray, T_fm: np.ndarray) -> np.ndarray:
    return np.concatenate([cv2.Rodrigues(T_cb[:3, :3])[0].ravel(), T_cb[:3, 3],
                           cv2.Rodrigues(T_fm[:3, :3])[0].ravel(), T_fm[:3, 3]])


def _unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return _T(cv2.Rodrigues(x[0:3])[0], x[3:6]), _T(cv2.Rodrigues(x[6:9])[0], x[9:12])


def _project(T_cb, T_fm, T_bf, marker: MarkerSpec, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Predicted corners (N, 4, 2) [px] and their depths (N, 4) [m]: cam <- base <- flange_i <- marker."""
    P = np.c_[marker.object_points(), np.ones(4)]  # (4, 4) homogeneous, one corner per row
    p_cam = np.einsum("ij,njk,kl,ml->nmi", T_cb, T_bf, T_fm, P)[..., :3]  # (N, 4, 3)
    pts = np.ascontiguousarray(p_cam.reshape(-1, 3))
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), intr.K(), np.asarray(intr.dist))
    return uv.reshape(-1, 4, 2), p_cam[..., 2]


def _reprojection(T_cb, T_fm, T_bf, marker, intr, corners) -> tuple[np.ndarray, np.ndarray]:
    """Corner errors (N, 4) [px] and depths (N, 4) [m]."""
    uv, z = _project(T_cb, T_fm, T_bf, marker, intr)
    return np.linalg.norm(uv - corners, axis=-1), z


def _refine(T_cb0, T_fm0, T_bf, corners, marker: MarkerSpec, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Least squares over (T_cam_base, T_flange_marker), 12 parameters, on the (N * 8) corner residuals [px]."""

    def residuals(x: np.ndarray) -> np.ndarray:
        uv, _ = _project(*_unpack(x), T_bf, marker, intr)
        return (uv - corners).ravel()

    # Huber with a 1 px knee: quadratic for pixel noise, linear for a bad pose (a blurred or mis-read image)
    sol = least_squares(residuals, _pack(T_cb0, T_fm0), loss="huber", f_scale=1.0, x_scale="jac", max_nfev=2000)
    if not sol.success:
        raise CalibrationError(f"the refinement did not converge: {sol.message}")
    return _unpack(sol.x)


def _T(R: np.ndarray, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(p, dtype=float).ravel()
    return T
