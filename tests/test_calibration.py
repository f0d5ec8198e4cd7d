"""Camera-to-base calibration (hardware/calibration.py, ``cobotguard calibrate-camera``) on synthetic scenes.

A scene has a ground-truth camera (the table's nominal mounting moved by ~40 mm and ~2.5 deg) and marker plate
(T_flange_marker, 15 mm off the flange centre, turned 29 deg). For random joint vectors within the limits that
put the marker in view and facing the camera, the flange pose comes from our FK and the image is rendered by
warping cv2.aruco's marker (with its white margin) into the camera with the true intrinsics (a homography of
the paper's corners, 2x supersampled and area-averaged, then blur and noise; ``hardware/calibration_synth.py``,
which ``bench/calibration_noise.py`` sweeps over noise levels). The pipeline then runs from the images, as on
the robot.
"""

from __future__ import annotations

import json
import logging
import re
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from cobotguard import cli
from cobotguard.geometry import make_T, rpy_to_matrix
from cobotguard.hardware import calibration as cal
from cobotguard.hardware.calibration_capture import (
    CaptureError,
    Settle,
    extrinsics_to_T,
    intrinsics_from_rs,
    suggest_goals,
)
from cobotguard.hardware.calibration_samples import load_samples, save_sample
from cobotguard.hardware.calibration_synth import SyntheticCell, pose_errors
from cobotguard.hardware.extrinsics import CameraExtrinsics
from cobotguard.robot.kinematics import link_transforms
from cobotguard.robot.table import INDY7
from cobotguard.tools.calibrate_capture import run_capture

# The scene's truth and renderer (hardware/calibration_synth.py, shared with bench/calibration_noise.py)
CELL = SyntheticCell.default()
INTR, MARKER, T_BASE_CAM, T_FLANGE_MARKER = CELL.intr, CELL.marker, CELL.T_base_cam, CELL.T_flange_marker
_cam = INDY7.camera
KIN = CELL.kin
truth_T_cam_marker, project, render = CELL.T_cam_marker, CELL.project, CELL.render
random_poses, observations, errors = CELL.random_poses, CELL.observations, pose_errors


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    qs = random_poses(rng, 12)
    return qs, [render(truth_T_cam_marker(q), rng) for q in qs]


def names(n):
    return [f"p{i}" for i in range(n)]


def test_recovers_camera_and_marker_from_images(scene):
    qs, images = scene
    res = cal.calibrate_images(images, qs, names(len(qs)), MARKER, INTR)
    dp, dr = errors(res.T_base_cam, T_BASE_CAM)
    assert dp < 2.0 and dr < 0.2, (dp, dr)
    dm, _ = errors(res.T_flange_marker, T_FLANGE_MARKER)
    assert dm < 2.0
    assert res.rms_px < 0.6 and res.rms_mm < 1.5 and not res.outliers and not res.skipped
    assert errors(res.T_base_cam_initial, T_BASE_CAM)[0] < 50.0  # OpenCV's hand-eye start
    ext = res.extrinsics()
    assert ext.source == "calibrate-camera" and ext.rms_m == pytest.approx(res.rms_mm / 1000)
    assert np.allclose(ext.T_base_cam(), res.T_base_cam, atol=1e-9)
    assert "RMS" in res.report() and "p11" in res.report()


def test_pixel_noise_degrades_gracefully(scene):
    qs, _ = scene
    rng = np.random.default_rng(1)
    rms, err = [], []
    for noise, blur in ((0.0, 0.0), (6.0, 1.2), (12.0, 1.5)):
        images = [render(truth_T_cam_marker(q), rng, noise, blur) for q in qs]
        res = cal.calibrate_images(images, qs, names(len(qs)), MARKER, INTR)
        rms.append(res.rms_px)
        err.append(errors(res.T_base_cam, T_BASE_CAM))
    assert rms[0] < rms[1] < rms[2] < 1.5, rms
    assert all(dp < 4.0 and dr < 0.3 for dp, dr in err), err


def test_mirrored_pnp_solutions_do_not_spoil_the_start():
    """IPPE's second solution ranked first for 4 of 12 poses (what corner noise does to a small marker far
    away): the iterated hand-eye still starts within 1 mm of the truth."""
    qs = random_poses(np.random.default_rng(2), 12)
    T_bf = np.stack([KIN.fk(q) for q in qs])
    cands = []
    for i, q in enumerate(qs):
        T = truth_T_cam_marker(q)
        mirrored = T.copy()
        mirrored[:3, :3] = T[:3, :3] @ cv2.Rodrigues(np.array([0.6, 0.8, 0.0]))[0]  # ~57 deg off
        cands.append([mirrored, T] if i % 3 == 0 else [T, mirrored])
    T_cb, T_fm = cal._initial(T_bf, cands)
    assert errors(np.linalg.inv(T_cb), T_BASE_CAM)[0] < 1.0
    assert errors(T_fm, T_FLANGE_MARKER)[0] < 1.0


def test_refuses_too_few_poses():
    obs = observations(random_poses(np.random.default_rng(3), 5))
    with pytest.raises(cal.CalibrationError, match="5 poses with the marker found, need at least 8"):
        cal.calibrate(obs, MARKER, INTR)


def test_refuses_rotation_about_one_axis():
    q0 = random_poses(np.random.default_rng(4), 1)[0]
    qs = [q0 + np.r_[0, 0, 0, 0, 0, d] for d in np.linspace(-1.2, 1.2, 10)]  # joint 5 only: about flange z
    with pytest.raises(cal.CalibrationError, match="degenerate motion"):
        cal.calibrate(observations(qs), MARKER, INTR)
    T = np.stack([make_T(np.eye(3), rng_p) for rng_p in np.random.default_rng(5).uniform(-0.3, 0.3, (10, 3))])
    with pytest.raises(cal.CalibrationError, match="hardly rotated"):
        cal.check_motion(T)  # pure translations


def test_refuses_high_rms_and_flags_outliers():
    rng = np.random.default_rng(6)
    qs = random_poses(rng, 12)
    obs = observations(qs)
    with pytest.raises(cal.CalibrationError, match="above the limits"):  # joints read while moving
        cal.calibrate([cal.Observation(o.name, o.q_rad + rng.normal(0, 0.02, 6), o.corners_px) for o in obs],
                      MARKER, INTR)
    bad = list(obs)
    bad[4] = cal.Observation("p4", obs[4].q_rad + np.r_[0.0, 0.0, 0.0, 0.0, 0.05, 0.0], obs[4].corners_px)
    res = cal.calibrate(bad, MARKER, INTR, cal.CalibrationConfig(max_rms_px=10.0, max_rms_mm=20.0))
    assert res.outliers == ("p4",)
    res = cal.calibrate(bad, MARKER, INTR, cal.CalibrationConfig(drop_outliers=True))
    assert [n for n, _ in res.skipped] == ["p4"] and "outlier" in res.skipped[0][1]
    dp, dr = errors(res.T_base_cam, T_BASE_CAM)
    assert dp < 0.1 and dr < 0.01  # exact corners: only the solver's tolerance remains


def test_image_without_marker_is_skipped_with_a_warning(scene, caplog):
    qs, images = scene
    blank = np.full_like(images[0], 90)
    with caplog.at_level(logging.WARNING, logger="cobotguard.calibration"):
        res = cal.calibrate_images([*images[:3], blank, *images[4:]], qs, names(len(qs)), MARKER, INTR)
    assert [n for n, _ in res.skipped] == ["p3"] and len(res.residuals) == 11
    assert "p3" in caplog.text and "not found" in caplog.text
    with pytest.raises(cal.CalibrationError, match=r"7 poses .* need at least 8 \(5 skipped"):
        cal.calibrate_images([blank] * 5 + list(images[5:]), qs, names(12), MARKER, INTR)


def test_extrinsics_of_the_depth_frame_from_a_colour_stream():
    res = cal.CalibrationResult(T_BASE_CAM, np.eye(4), T_BASE_CAM, (), 0.1, 0.2)
    T_depth_color = make_T(rpy_to_matrix((0.001, -0.002, 0.003)), (0.015, 0.0003, -0.0001))
    ext = res.extrinsics(T_depth_color)  # p_base = T_base_color p_color, p_depth = T_depth_color p_color
    p_color = np.array([0.1, -0.05, 1.0, 1.0])
    assert np.allclose(ext.T_base_cam() @ T_depth_color @ p_color, T_BASE_CAM @ p_color, atol=1e-9)


def _write_samples(d, qs, images, **kw):
    for i, (q, img) in enumerate(zip(qs, images)):
        save_sample(d, i, img, q, INTR, MARKER, **kw)


def test_cli_solve_writes_a_loadable_file_and_check_reads_it(scene, tmp_path, capsys):
    qs, images = scene
    samples, out = tmp_path / "samples", tmp_path / "cal" / "extrinsics.yaml"
    _write_samples(samples, qs[:10], images[:10])
    assert cli.main(["calibrate-camera", "solve", "--samples", str(samples), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "RMS" in text and "pose_009" in text and "vs the robot table's nominal camera" in text
    ext = CameraExtrinsics.load(out)
    dp, dr = errors(ext.T_base_cam(), T_BASE_CAM)
    assert dp < 2.0 and dr < 0.2 and ext.source == "calibrate-camera" and 0 < ext.rms_m < 0.002
    assert cli.main(["calibrate-camera", "check", str(out)]) == 0
    offset = float(re.search(r"\(\|([0-9.]+)\| mm\)", capsys.readouterr().out).group(1))
    assert offset == pytest.approx(np.linalg.norm([30, -20, 15]), abs=2.0)  # the scene's camera vs the nominal
    assert cli.main(["calibrate-camera", "check", str(out), "--max-offset-m", "0.02"]) == 1
    # refusals write nothing: too few poses; a wrong marker id (found nowhere)
    few, out2 = tmp_path / "few", tmp_path / "none.yaml"
    _write_samples(few, qs[:5], images[:5])
    assert cli.main(["calibrate-camera", "solve", "--samples", str(few), "--out", str(out2)]) == 1
    assert cli.main(["calibrate-camera", "solve", "--samples", str(samples), "--marker-id", "3",
                     "--out", str(out2)]) == 1
    assert not out2.exists() and "need at least 8" in capsys.readouterr().err


def test_samples_must_share_one_stream(scene, tmp_path):
    qs, images = scene
    _write_samples(tmp_path, qs[:2], images[:2])
    meta = json.loads((tmp_path / "pose_001.json").read_text())
    meta["intrinsics"]["fx"] = 641.0
    (tmp_path / "pose_001.json").write_text(json.dumps(meta))
    with pytest.raises(cal.CalibrationError, match="pose_001.json: its stream, intrinsics"):
        load_samples(tmp_path)
    (tmp_path / "pose_000.png").unlink()
    with pytest.raises(cal.CalibrationError, match="pose_000.png: missing"):
        load_samples(tmp_path)


class ScriptedArm:
    """The arm of ``run_capture``: a goal moves it (our IK, from a few seeds) unless it is the refused one."""

    def __init__(self, refuse_index: int):
        self.q, self.sent, self.refuse_index = np.array(INDY7.q_home_rad), 0, refuse_index

    def latest(self):
        return self.q.copy()

    def send_goal(self, goal):
        self.sent += 1
        if self.sent - 1 == self.refuse_index:
            return "ik: goal unreachable"
        T = make_T(rpy_to_matrix(goal["rpy"]), goal["position"])
        seeds = [self.q] + list(np.random.default_rng(self.sent).uniform(-2.5, 2.5, (20, 6)))
        for seed in seeds:
            r = KIN.solve(seed, T, max_iters=200)
            if r.converged(1e-5, 1e-4) and min(t[2, 3] for t in link_transforms(r.q_rad).values()) > -0.01:
                self.q = r.q_rad
                return None
        raise AssertionError(f"suggested goal {goal} not reachable")


def test_capture_loop_with_suggested_goals_then_solve(tmp_path, capsys):
    """suggest_goals -> run_capture (scripted arm, rendered camera, fake clock) -> samples -> solve."""
    rng = np.random.default_rng(7)
    arm, now = ScriptedArm(refuse_index=2), [0.0]
    camera = SimpleNamespace(grab=lambda: (render(truth_T_cam_marker(arm.q), rng), INTR, np.eye(4)))
    goals = suggest_goals(n=12)

    def sleep(dt):
        now[0] += dt

    n = run_capture(camera, arm, tmp_path, MARKER, goals, clock=lambda: now[0], sleep=sleep)
    assert n == 11 and "pose_010" in capsys.readouterr().out  # the refused goal is skipped
    s = load_samples(tmp_path)
    assert s.marker == MARKER and s.intrinsics == INTR and len(s.names) == 11
    res = cal.calibrate_images(s.images, s.q_rad, s.names, s.marker, s.intrinsics)
    dp, dr = errors(res.T_base_cam, T_BASE_CAM)
    assert dp < 2.0 and dr < 0.2, (dp, dr)


def test_settle():
    s = Settle(hold_s=1.0, still_rad=0.001, goal_m=(0.5, 0.0, 0.3), goal_tol_m=0.005)
    q = np.zeros(6)
    assert not any(s.update(t, q + 0.01 * t, (0.5, 0, 0.3)) for t in np.arange(0, 2, 0.05))  # moving
    assert not s.update(2.0, q, (0.5, 0, 0.3))  # stopped, but not for 1 s yet
    assert [s.update(t, q, (0.5, 0, 0.3)) for t in (2.5, 3.1)] == [False, True]
    s2 = Settle(hold_s=0.5, goal_m=(0.5, 0.0, 0.3))
    assert not any(s2.update(t, q, (0.52, 0, 0.3)) for t in np.arange(0, 2, 0.05))  # still, 20 mm short


def test_realsense_conversions_and_missing_library(monkeypatch, capsys):
    rot = (1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0)  # column-major: R = [[1,0,0],[0,0,-1],[0,1,0]]
    T = extrinsics_to_T(SimpleNamespace(rotation=rot, translation=(0.015, 0.0, 0.0)))
    assert np.allclose(T[:3, :3] @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]) and np.allclose(T[:3, 3], [0.015, 0, 0])
    ri = SimpleNamespace(width=1280, height=720, fx=640.0, fy=641.0, ppx=640.2, ppy=358.9,
                         model="distortion.inverse_brown_conrady", coeffs=[0.0] * 5)
    assert intrinsics_from_rs(ri) == cal.Intrinsics(1280, 720, 640.0, 641.0, 640.2, 358.9)
    with pytest.raises(CaptureError, match="not OpenCV's"):
        intrinsics_from_rs(SimpleNamespace(**{**vars(ri), "coeffs": [0.1, 0, 0, 0, 0]}))
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails as when not installed
    assert cli.main(["calibrate-camera", "capture", "--samples", "x", "--manual"]) == 2
    assert "bridge` extra" in capsys.readouterr().err


def test_suggested_goals_face_the_camera_about_several_axes():
    goals = suggest_goals(n=12)
    T_cam_base = np.linalg.inv(make_T(_cam.R_base_cam(), _cam.position_m))
    T_bf = []
    for g in goals:
        T = T_cam_base @ make_T(rpy_to_matrix(g["rpy"]), g["position"])
        p = T[:3, 3]
        assert np.degrees(np.arccos(-T[:3, 2] @ p / np.linalg.norm(p))) < 40  # flange z toward the camera
        T_bf.append(make_T(rpy_to_matrix(g["rpy"]), g["position"]))
    cal.check_motion(np.stack(T_bf))  # rotations about several axes


def test_cli_marker_prints_a_detectable_marker_of_the_given_size(tmp_path, capsys):
    out = tmp_path / "m.png"
    args = ["calibrate-camera", "marker", "--out", str(out), "--marker-id", "7", "--marker-size-m", "0.05"]
    assert cli.main([*args, "--dpi", "200"]) == 0
    c = cal.detect_marker(cv2.imread(str(out), cv2.IMREAD_GRAYSCALE), MARKER)  # DICT_4X4_50 id 7
    side_px = np.linalg.norm(c[1] - c[0])
    assert side_px == pytest.approx(0.05 / 0.0254 * 200, abs=1.0) and "--marker-size-m" in capsys.readouterr().out


def test_capture_manual_mode_and_no_joint_state(tmp_path):
    rng = np.random.default_rng(8)
    qs = random_poses(rng, 2)
    arm, now, answers = SimpleNamespace(q=qs[0]), [0.0], iter(["", "", "", "q"])
    arm.latest = lambda: arm.q.copy()
    arm.hide = False
    camera = SimpleNamespace(grab=lambda: (np.full((720, 1280), 90, np.uint8) if arm.hide else
                                           render(truth_T_cam_marker(arm.q), rng), INTR, np.eye(4)))

    def prompt(_):  # the user jogs between captures: second pose, then the marker out of view
        answer = next(answers)
        calls = prompt.calls = getattr(prompt, "calls", 0) + 1
        arm.q, arm.hide = (qs[1], False) if calls == 2 else (arm.q, calls == 3)
        return answer

    def sleep(dt):
        now[0] += dt

    n = run_capture(camera, arm, tmp_path, MARKER, None, clock=lambda: now[0], sleep=sleep, prompt=prompt)
    assert n == 2 and sorted(p.name for p in tmp_path.glob("*.json")) == ["pose_000.json", "pose_001.json"]
    assert np.allclose(load_samples(tmp_path).q_rad, qs)
    arm.latest = lambda: None
    with pytest.raises(RuntimeError, match="no joint state"):
        run_capture(camera, arm, tmp_path, MARKER, None, clock=lambda: now[0], sleep=sleep, prompt=prompt)


def test_noise_bench_writes_its_table(tmp_path, capsys):
    """bench/calibration_noise.py (docs/real_robot.md's noise table) at its smallest: one scene, two levels."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import calibration_noise

    out = tmp_path / "noise.json"
    assert calibration_noise.main(["--scenes", "1", "--levels", "0:0", "12:1.5", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["command"].startswith("bench/calibration_noise.py --scenes 1")
    clean, heavy = rep["summary"]
    assert (clean["noise"], heavy["noise"], clean["scenes"], clean["refused"]) == (0.0, 12.0, 1, 0)
    assert clean["cam_mm"]["median"] < 2.0 and clean["rms_px"]["median"] < heavy["rms_px"]["median"] < 1.5
    table = out.with_suffix(".md").read_text()
    assert "| 12, 1.5 px |" in table and table.split("\n\n", 2)[2] in capsys.readouterr().out
