"""``cobotguard calibrate-camera``: the fixed camera's pose in the robot base (eye-to-hand, an ArUco marker on the
flange). docs/real_robot.md, "Camera calibration".

    cobotguard calibrate-camera marker --out marker.png                # a printable marker (DICT_4X4_50 id 0, 100 mm)
    cobotguard calibrate-camera poses --out poses.yaml                 # a default pose list to review / edit
    cobotguard calibrate-camera capture --samples runs/calib [--poses poses.yaml | --manual]
    cobotguard calibrate-camera solve --samples runs/calib [--out calibration/camera_extrinsics.yaml]
    cobotguard calibrate-camera check [calibration/camera_extrinsics.yaml]

``solve`` exits 1 and writes nothing when it refuses (too few poses, degenerate motion, RMS above the limits);
``check`` exits 1 only when ``--max-offset-m`` / ``--max-angle-deg`` are given and exceeded. The core is
``hardware/calibration.py``; ``capture`` is the only part that needs the camera (pyrealsense2) and the bus.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from cobotguard.hardware.extrinsics import DEFAULT_PATH


def _marker_args(p: argparse.ArgumentParser, defaults: bool) -> None:
    d = (lambda v: v) if defaults else (lambda v: None)
    p.add_argument("--dictionary", default=d("DICT_4X4_50"), help="ArUco dictionary (cv2.aruco DICT_* name)")
    p.add_argument("--marker-id", type=int, default=d(0))
    p.add_argument("--marker-size-m", type=float, default=d(0.10),
                   help="side of the printed black square, measured on the print [m]")


def _parser() -> argparse.ArgumentParser:
    from cobotguard.hardware.calibration import CalibrationConfig

    c = CalibrationConfig()
    ap = argparse.ArgumentParser(prog="cobotguard calibrate-camera", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("solve", help="solve from a samples directory and write the extrinsics file")
    s.add_argument("--samples", type=Path, required=True)
    s.add_argument("--out", type=Path, default=DEFAULT_PATH, help=f"extrinsics file to write (default {DEFAULT_PATH})")
    _marker_args(s, defaults=False)  # default: what the samples recorded
    s.add_argument("--min-poses", type=int, default=c.min_poses)
    s.add_argument("--max-rms-px", type=float, default=c.max_rms_px)
    s.add_argument("--max-rms-mm", type=float, default=c.max_rms_mm)
    s.add_argument("--outlier-px", type=float, default=c.outlier_px)
    s.add_argument("--drop-outliers", action="store_true", help="leave flagged poses out and solve again")
    k = sub.add_parser("check", help="how far a calibration is from the robot table's nominal camera pose")
    k.add_argument("file", type=Path, nargs="?", default=DEFAULT_PATH)
    k.add_argument("--max-offset-m", type=float, default=None, help="exit 1 beyond this position offset")
    k.add_argument("--max-angle-deg", type=float, default=None, help="exit 1 beyond this rotation")
    g = sub.add_parser("capture", help="drive or jog the arm, save image + joints per pose (camera + bus)")
    g.add_argument("--samples", type=Path, required=True, help="directory to write (poses are appended)")
    mode = g.add_mutually_exclusive_group()
    mode.add_argument("--poses", type=Path, default=None,
                      help="YAML list of goals {position: [x, y, z], rpy: [r, p, y]} sent on cmd/goal in turn "
                           "(default: `calibrate-camera poses`' list)")
    mode.add_argument("--manual", action="store_true", help="jog the arm yourself; Enter captures, q + Enter ends")
    _marker_args(g, defaults=True)
    g.add_argument("--stream", choices=("infrared1", "color"), default="infrared1")
    g.add_argument("--width", type=int, default=1280)
    g.add_argument("--height", type=int, default=720)
    g.add_argument("--fps", type=int, default=15)
    g.add_argument("--serial", default="", help="RealSense serial number (default: the first camera)")
    g.add_argument("--settle-timeout-s", type=float, default=30.0, help="per goal: give up on it after this")
    m = sub.add_parser("marker", help="write a printable marker image (PNG) for --dpi")
    m.add_argument("--out", type=Path, required=True)
    _marker_args(m, defaults=True)
    m.add_argument("--dpi", type=int, default=300)
    p = sub.add_parser("poses", help="write the default pose list (for the nominal camera) to edit")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("-n", type=int, default=12)
    return ap


def main(argv: list[str]) -> int:
    a = _parser().parse_args(argv)
    return {"solve": solve_main, "check": check_main, "capture": capture_main, "poses": poses_main,
            "marker": marker_main}[a.cmd](a)


def _marker(a, fallback=None):
    from cobotguard.hardware.calibration import MarkerSpec

    if a.dictionary is None and a.marker_id is None and a.marker_size_m is None:
        return fallback
    base = fallback or MarkerSpec()
    return MarkerSpec(a.dictionary or base.dictionary, base.marker_id if a.marker_id is None else a.marker_id,
                      a.marker_size_m or base.size_m)


def solve_main(a) -> int:
    from cobotguard.hardware.calibration import CalibrationConfig, CalibrationError, calibrate_images
    from cobotguard.hardware.calibration_samples import load_samples

    try:
        config = CalibrationConfig(min_poses=a.min_poses, max_rms_px=a.max_rms_px, max_rms_mm=a.max_rms_mm,
                                   outlier_px=a.outlier_px, drop_outliers=a.drop_outliers)
        samples = load_samples(a.samples)
        marker = _marker(a, fallback=samples.marker)  # the recorded marker, with what the options correct
        result = calibrate_images(samples.images, samples.q_rad, samples.names, marker, samples.intrinsics, config)
    except (CalibrationError, ValueError) as exc:
        print(f"calibrate-camera solve: refused, nothing written: {exc}", file=sys.stderr)
        return 1
    print(result.report())
    if result.outliers:
        print(f"outlier poses: {', '.join(result.outliers)} (re-capture them, or --drop-outliers)")
    ext = result.extrinsics(samples.T_depth_stream)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    ext.save(a.out)
    print(f"wrote {a.out} (the depth optical frame in base; stream {samples.stream})")
    _print_check(ext)
    return 0


def _print_check(ext) -> tuple[float, float]:
    """Print the calibration against ``INDY7.camera``; returns (position offset [m], rotation angle [deg])."""
    from cobotguard.hardware.extrinsics import CameraExtrinsics

    nominal = CameraExtrinsics.from_camera()
    d = np.asarray(ext.p_base_cam_m) - np.asarray(nominal.p_base_cam_m)
    R = ext.R_base_cam() @ nominal.R_base_cam().T
    angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    axis = float(np.degrees(np.arccos(np.clip(ext.R_base_cam()[:, 2] @ nominal.R_base_cam()[:, 2], -1, 1))))
    print(f"vs the robot table's nominal camera (INDY7.camera): offset [{d[0] * 1000:+.1f}, {d[1] * 1000:+.1f}, "
          f"{d[2] * 1000:+.1f}] mm (|{np.linalg.norm(d) * 1000:.1f}| mm), rotation {angle:.2f} deg (optical axis "
          f"{axis:.2f} deg)")
    return float(np.linalg.norm(d)), angle


def check_main(a) -> int:
    from cobotguard.hardware.extrinsics import CameraExtrinsics, ExtrinsicsError

    try:
        ext = CameraExtrinsics.load(a.file)
    except ExtrinsicsError as exc:
        print(f"calibrate-camera check: {exc}", file=sys.stderr)
        return 1
    rms = "unknown" if ext.rms_m is None else f"{ext.rms_m * 1000:.2f} mm"
    print(f"{a.file}: source {ext.source}, created {ext.created or '?'}, rms {rms}")
    p = ext.p_base_cam_m
    print(f"p_base_cam_m [{p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}], q_base_cam_wxyz "
          f"[{', '.join(f'{v:.4f}' for v in ext.q_base_cam_wxyz)}]")
    offset, angle = _print_check(ext)
    bad = [f"offset {offset:.3f} m > {a.max_offset_m} m" for _ in [0] if a.max_offset_m is not None
           and offset > a.max_offset_m]
    bad += [f"rotation {angle:.2f} deg > {a.max_angle_deg} deg" for _ in [0] if a.max_angle_deg is not None
            and angle > a.max_angle_deg]
    if bad:
        print(f"calibrate-camera check: beyond the limits: {'; '.join(bad)}", file=sys.stderr)
        return 1
    return 0


def marker_main(a) -> int:
    import cv2

    marker = _marker(a)
    side = int(round(marker.size_m / 0.0254 * a.dpi))
    img = cv2.aruco.generateImageMarker(marker.aruco_dictionary(), marker.marker_id, side, borderBits=1)
    quiet = side // 4  # the white margin the detector needs around the black square (>= 1 bit)
    img = cv2.copyMakeBorder(img, quiet, quiet + side // 8, quiet, quiet, cv2.BORDER_CONSTANT, value=255)
    label = f"{marker.dictionary} id {marker.marker_id}: black square {marker.size_m * 1000:.0f} mm"
    cv2.putText(img, label, (quiet, img.shape[0] - side // 16), cv2.FONT_HERSHEY_SIMPLEX, side / 1400, 0,
                max(1, side // 400))
    if not cv2.imwrite(str(a.out), img):
        print(f"calibrate-camera marker: cannot write {a.out}", file=sys.stderr)
        return 1
    print(f"wrote {a.out}: print it at 100 % (no fit to page) at {a.dpi} dpi, glue it flat on a rigid plate, then "
          f"measure the black square: pass the measured side as --marker-size-m (nominal {marker.size_m} m)")
    return 0


def poses_main(a) -> int:
    import yaml

    from cobotguard.hardware.calibration_capture import suggest_goals

    a.out.write_text("# calibration goals (base frame, TCP = flange face): position [m], rpy [rad]; the flange\n"
                     "# faces the nominal camera (INDY7.camera), tilted and rolled. Review before sending.\n"
                     + yaml.safe_dump(suggest_goals(n=a.n), default_flow_style=None, sort_keys=False))
    print(f"wrote {a.n} goals to {a.out}")
    return 0


def _load_goals(path: Path | None) -> list[dict]:
    from cobotguard.hardware.calibration_capture import suggest_goals
    from cobotguard.interface.commands import parse_goal

    if path is None:
        return suggest_goals()
    import yaml

    goals = yaml.safe_load(path.read_text())
    if not isinstance(goals, list) or not goals:
        raise ValueError(f"{path}: expected a YAML list of goals {{position: [x, y, z], rpy: [r, p, y]}}")
    for i, g in enumerate(goals):
        try:
            parse_goal(json.dumps(g))  # the same validation as `cobotguard send goal`
        except Exception as exc:  # CommandError, or a goal that is not JSON-able
            raise ValueError(f"{path}: goal {i}: {exc}") from None
    return goals


def capture_main(a) -> int:
    from cobotguard.hardware.calibration_capture import CaptureError, RealSenseImages
    from cobotguard.tools.calibrate_capture import BusArm, run_capture

    try:
        marker = _marker(a)
        goals = None if a.manual else _load_goals(a.poses)
        camera = RealSenseImages(a.stream, a.width, a.height, a.fps, a.serial)
    except (CaptureError, ValueError, OSError) as exc:
        print(f"calibrate-camera capture: {exc}", file=sys.stderr)
        return 2
    try:
        camera.start()
        with BusArm() as arm:
            n = run_capture(camera, arm, a.samples, marker, goals, stream=a.stream,
                            settle_timeout_s=a.settle_timeout_s, clock=time.monotonic)
    except (CaptureError, RuntimeError) as exc:
        print(f"calibrate-camera capture: {exc}", file=sys.stderr)
        return 1
    finally:
        camera.stop()
    print(f"{n} poses saved in {a.samples}; now: cobotguard calibrate-camera solve --samples {a.samples}")
    return 0
