"""The depth camera's extrinsics file: where the camera's optical frame is in the robot base frame.

One small file, written by ``cobotguard calibrate-camera`` (``hardware/calibration.py``) and read by the RealSense
bridge (``hardware/realsense.py``), which puts the pose into every ``DepthFrame`` (``p_base_cam_m``,
``q_base_cam_wxyz``). The convention is the DepthFrame's: the pose of the camera's *optical* frame (x right,
y down, z forward, OpenCV; the D435's depth frame) in the base frame, i.e. ``p_base = R_base_cam p_cam +
p_base_cam``, the quaternion wxyz of ``R_base_cam`` (its columns are the optical axes in base). Not the
RealSense "camera link" frame (x forward, y left, z up) of ROS.

The file (YAML; a ``.json`` path is written and read as JSON, which YAML also reads)::

    # cobotguard camera extrinsics: ...
    format: cobotguard/camera-extrinsics
    version: 1
    p_base_cam_m: [0.55, -1.15, 0.75]           # [m], the optical centre in base
    q_base_cam_wxyz: [0.33, -0.94, 0.04, -0.01] # unit quaternion (w, x, y, z), R_base_cam
    source: "calibrate-camera"                  # who wrote it: calibrate-camera | table | manual | ...
    rms_m: 0.0018                               # calibration residual [m], null when unknown
    created: "2025-05-01T12:00:00+00:00"        # ISO 8601

Validation (``ExtrinsicsError``, naming the file and the field): every number finite, p of 3 and q of 4 values,
``|q|`` within 1e-3 of 1 (then normalised, so a hand-typed quaternion with four decimals loads), ``rms_m`` null
or >= 0, no unknown field (a typo must not pass silently), the format and version known.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cobotguard.geometry import matrix_to_quat, quat_to_matrix

# Where `cobotguard calibrate-camera` writes and the RealSense bridge reads by default (relative to the working
# directory: the checkout for `cobotguard launch`; compose mounts ./calibration there, read-only)
DEFAULT_PATH = Path("calibration/camera_extrinsics.yaml")
FORMAT = "cobotguard/camera-extrinsics"
VERSION = 1
QUAT_NORM_TOL = 1e-3  # |q| - 1 allowed before normalising: four typed decimals, not a wrong rotation
_FIELDS = ("p_base_cam_m", "q_base_cam_wxyz", "source", "rms_m", "created")


class ExtrinsicsError(ValueError):
    """An extrinsics file or value that cannot be used (missing, unreadable, malformed, non-finite)."""


def _vector(values, n: int, what: str) -> tuple[float, ...]:
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ExtrinsicsError(f"{what}: expected {n} numbers, got {values!r}") from None
    if a.shape != (n,):
        raise ExtrinsicsError(f"{what}: expected {n} numbers, got {values!r}")
    if not np.all(np.isfinite(a)):
        raise ExtrinsicsError(f"{what}: non-finite value in {a.tolist()}")
    return tuple(float(v) for v in a)


@dataclass(frozen=True)
class CameraExtrinsics:
    """The optical frame of the depth camera (x right, y down, z forward) in the robot base frame.

    ``p_base_cam_m`` (3,) [m]: the optical centre in base; ``q_base_cam_wxyz`` (4,): unit quaternion of
    ``R_base_cam`` (normalised on construction). Metadata: ``source`` (who made it), ``rms_m`` (calibration
    residual [m], None when unknown), ``created`` (ISO 8601 text)."""

    p_base_cam_m: tuple[float, float, float]
    q_base_cam_wxyz: tuple[float, float, float, float]
    source: str = "manual"
    rms_m: float | None = None
    created: str = ""

    def __post_init__(self) -> None:
        p = _vector(self.p_base_cam_m, 3, "p_base_cam_m")
        q = np.asarray(_vector(self.q_base_cam_wxyz, 4, "q_base_cam_wxyz"))
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise ExtrinsicsError(f"q_base_cam_wxyz must be a unit quaternion (w, x, y, z), |q| = {norm:.6g}")
        object.__setattr__(self, "p_base_cam_m", p)
        if abs(norm - 1.0) > 1e-12:  # only when needed: normalising again would move the last bits (a round trip)
            q = q / norm
        object.__setattr__(self, "q_base_cam_wxyz", tuple(float(v) for v in q))
        if not isinstance(self.source, str) or not self.source.strip():
            raise ExtrinsicsError(f"source must be a non-empty text, got {self.source!r}")
        if self.rms_m is not None:
            if isinstance(self.rms_m, bool) or not isinstance(self.rms_m, (int, float)) \
                    or not math.isfinite(self.rms_m) or self.rms_m < 0:
                raise ExtrinsicsError(f"rms_m must be null or a finite number >= 0 [m], got {self.rms_m!r}")
            object.__setattr__(self, "rms_m", float(self.rms_m))
        if isinstance(self.created, _dt.datetime):  # YAML reads an unquoted timestamp as a datetime
            object.__setattr__(self, "created", self.created.isoformat())
        if not isinstance(self.created, str):
            raise ExtrinsicsError(f"created must be ISO 8601 text, got {self.created!r}")

    # ------------------------------------------------------------------ conversions
    def R_base_cam(self) -> np.ndarray:
        """(3, 3) rotation whose columns are the optical x (right), y (down), z (forward) axes in base."""
        return quat_to_matrix(self.q_base_cam_wxyz)

    def T_base_cam(self) -> np.ndarray:
        """(4, 4) homogeneous transform, optical frame -> base."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_base_cam(), self.p_base_cam_m
        return T

    @staticmethod
    def from_matrix(T_base_cam, source: str = "manual", rms_m: float | None = None,
                    created: str | None = None) -> CameraExtrinsics:
        """From a (4, 4) transform optical -> base (``created`` defaults to now, UTC)."""
        T = np.asarray(T_base_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ExtrinsicsError(f"T_base_cam must be a finite (4, 4) transform, got shape {T.shape}")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
            raise ExtrinsicsError("T_base_cam's rotation is not a proper rotation (R^T R != I or det <= 0)")
        return CameraExtrinsics(tuple(T[:3, 3]), tuple(matrix_to_quat(R)), source, rms_m,
                                now_iso() if created is None else created)

    @staticmethod
    def from_camera(camera=None) -> CameraExtrinsics:
        """The robot table's nominal camera pose (``INDY7.camera``: the sim's mounting), ``source`` "table"."""
        if camera is None:
            from cobotguard.robot.table import INDY7

            camera = INDY7.camera
        return CameraExtrinsics(tuple(camera.position_m), tuple(matrix_to_quat(camera.R_base_cam())), "table",
                                None, "")

    # ------------------------------------------------------------------ the file
    def to_dict(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "p_base_cam_m": list(self.p_base_cam_m),
                "q_base_cam_wxyz": list(self.q_base_cam_wxyz), "source": self.source, "rms_m": self.rms_m,
                "created": self.created}

    @staticmethod
    def from_dict(obj) -> CameraExtrinsics:
        if not isinstance(obj, dict):
            raise ExtrinsicsError(f"expected a mapping of {', '.join(_FIELDS)}, got {type(obj).__name__}")
        fmt, version = obj.get("format", FORMAT), obj.get("version", VERSION)
        if fmt != FORMAT:
            raise ExtrinsicsError(f"format is {fmt!r}, expected {FORMAT!r}")
        if version != VERSION:
            raise ExtrinsicsError(f"version {version!r} is not supported (this cobotguard reads {VERSION})")
        unknown = sorted(set(obj) - set(_FIELDS) - {"format", "version"})
        if unknown:
            raise ExtrinsicsError(f"unknown field(s) {unknown} (known: {', '.join(_FIELDS)})")
        missing = [f for f in ("p_base_cam_m", "q_base_cam_wxyz") if f not in obj]
        if missing:
            raise ExtrinsicsError(f"missing field(s) {missing}")
        kwargs = {f: obj[f] for f in _FIELDS if f in obj}
        if kwargs.get("created", "") is None:
            kwargs["created"] = ""
        try:
            return CameraExtrinsics(**kwargs)
        except ExtrinsicsError:
            raise
        except (TypeError, ValueError) as exc:
            raise ExtrinsicsError(str(exc)) from None

    def dumps(self, json_format: bool = False) -> str:
        """The file's text: YAML (flow lists, floats as ``repr``: loads back bit for bit) or JSON."""
        d = self.to_dict()
        if json_format:
            return json.dumps(d, indent=2) + "\n"
        lines = ["# cobotguard camera extrinsics: the depth camera's optical frame (x right, y down, z forward) "
                 "in the robot base frame", "# (p_base = R_base_cam p_cam + p_base_cam); "
                 "shared/cobotguard/hardware/extrinsics.py"]
        # JSON scalars and flow lists are YAML; quoting `created` keeps YAML from reading it as a datetime
        lines += [f"{k}: {json.dumps(v)}" for k, v in d.items()]
        return "\n".join(lines) + "\n"

    def save(self, path: str | Path) -> Path:
        """Write the file (YAML, or JSON for a ``.json`` path) atomically: a reader never sees half a file."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        tmp.write_text(self.dumps(json_format=path.suffix == ".json"))
        os.replace(tmp, path)
        return path

    @staticmethod
    def load(path: str | Path) -> CameraExtrinsics:
        """Read and validate a file written by :meth:`save` (or by hand); :class:`ExtrinsicsError` naming it."""
        import yaml

        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ExtrinsicsError(f"{path}: cannot read the camera extrinsics file ({exc.strerror or exc})") \
                from None
        try:
            obj = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
        except (ValueError, yaml.YAMLError) as exc:
            raise ExtrinsicsError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'} ({exc})") \
                from None
        try:
            return CameraExtrinsics.from_dict(obj)
        except ExtrinsicsError as exc:
            raise ExtrinsicsError(f"{path}: {exc}") from None


def now_iso() -> str:
    """Now, UTC, ISO 8601 to the second (the ``created`` field)."""
    return _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat()
