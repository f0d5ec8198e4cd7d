"""The accuracy and collision-floor benchmark scripts at smoke scale: Fig. 6 (nominal rows on MuJoCo, the IK
refinement's free-space accuracy) and the static-arm floor of the Table III protocol."""

import json
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_fig6_nominal_converges_below_the_goal(tmp_path):
    r = subprocess.run([sys.executable, "bench/fig6_accuracy.py", "--rows", "nominal", "--limit", "2", "--out",
                        str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "nominal.json").read_text())
    assert rep["targets"] == 2 and rep["converged"] == 2 and rep["collisions"] == 0
    for t in rep["results"]:
        assert t["final_error_mm"] < 0.01  # the free-space goal, met by the IK refinement
        assert t["target"][0] == 0.5
    assert (tmp_path / "nominal.png").stat().st_size > 10_000


def test_static_arm_floor_reports_rates():
    r = subprocess.run([sys.executable, "bench/static_arm.py", "--episodes", "8", "--mode", "protective"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout.strip().splitlines()[-1])
    assert rep["episodes"] == 8 and rep["controller"] == "static arm"
    for k in ("collision_rate", "tool_collision_rate"):
        assert 0.0 <= rep[k]["value"] <= 1.0 and rep[k]["ci95"][0] <= rep[k]["value"] <= rep[k]["ci95"][1]


def test_soak_command_checker_flags_what_passes_the_limits():
    """The soak's last-stage check, on hand-made commands: a step within the safety filter's joint-speed cap
    and the TCP speed limit passes; a joint jump, a position outside the limits and a sequence gap do what they
    should (the gap is not a speed)."""
    sys.path.insert(0, "bench")
    import numpy as np
    from cobotguard.interface import messages as M
    from cobotguard.robot.table import INDY7
    from soak import CommandChecker

    def cmd(seq, q, t_ms):
        c = M.JointCommand(controller="ik")
        c.header.seq, c.header.stamp_ns = seq, int(t_ms * 1e6)
        c.q_rad.extend(list(q))
        return c

    chk = CommandChecker()
    q0 = np.asarray(INDY7.q_home_rad)
    chk.add(cmd(1, q0, 0))
    chk.add(cmd(2, q0 + 0.001, 20))  # 0.05 rad/s per joint: fine
    assert chk.counts == {"position": 0, "joint_speed": 0, "ee_speed": 0, "commands": 2}
    chk.add(cmd(3, q0 + np.array([0.2, 0, 0, 0, 0, 0]), 40))  # 10 rad/s on joint 1
    assert chk.counts["joint_speed"] == 1 and chk.counts["ee_speed"] == 1
    chk.add(cmd(10, q0, 200))  # a gap in the sequence: not compared with the previous one
    assert chk.counts["joint_speed"] == 1
    bad = q0.copy()
    bad[0] = INDY7.upper_rad[0] + 0.01
    chk.add(cmd(11, bad, 220))
    assert chk.counts["position"] == 1


def test_perception_sim2sim_labels_and_scores_by_hand():
    """bench/perception_sim2sim.py's ground truth: the table's bottom layer and a box's cells are collidable, the
    robot's own cells are not (its look-ahead and AUROC are the training evaluator's, tested there)."""
    import importlib.util

    import numpy as np
    from cobotguard.robot.table import INDY7
    from cobotguard.scenario import Obstacle

    spec = importlib.util.spec_from_file_location("sim2sim", "bench/perception_sim2sim.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    grid = m.Grid()
    X, Y, Z = INDY7.workspace.dims
    # x 0.51-0.59, y -0.04-0.04, z 0-0.18: the centres of cells i 6-7, j 9-10, k 0-3 inside, the next ones 35 mm
    # or more away (the label counts centres within half a voxel of a surface)
    box = Obstacle("box", (0.08, 0.08, 0.18), (0.55, 0.0, 0.09))
    coll, near, inside = grid.labels((box,), np.asarray(INDY7.q_home_rad))
    coll = coll.reshape(X, Y, Z)
    assert coll[:, :, 0].all()  # the table top lies on the lowest voxel face
    above = coll[:, :, 1:]
    assert above.sum() == 2 * 2 * 3 and above[6:8, 9:11, :3].all()  # the box's cells above the table layer
    assert inside.any() and not (inside & coll.reshape(-1)).any() and near.sum() <= coll.sum()


def test_perception_dilation_rays_thresholds_and_a_small_run():
    """bench/perception_dilation.py: its strided pixels are CameraFrame.strided's for an odd stride, the training
    camera's nearest for 1.5; on five scenes the three inputs agree (voxel IoU >= 0.85, the camera parity) and a
    higher threshold never decodes more cells."""
    import importlib.util
    from types import SimpleNamespace

    import numpy as np

    spec = importlib.util.spec_from_file_location("dilation", "bench/perception_dilation.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    assert list(m.nearest_pixels(12, 3)) == list(range(1, 12, 3))  # strided(3): off 1, every 3rd
    p = m.nearest_pixels(240, 1.5)
    assert len(p) == 160 and p[0] == 0 and p[-1] == 239 and (np.diff(p) >= 1).all()
    out = m.run(SimpleNamespace(model="models/perception.pt", scenes=5, seed=0, ticks=2))
    assert out["calibrated_thresholds"]["near"] > out["calibrated_thresholds"]["far"] > 0.5
    for k in m.INPUTS:
        assert out["inputs"][k]["iou_vs_training"] >= 0.85
        d = [out["decoded"]["all"][k][t]["decoded"] for t in ("0.5", "0.8", "0.9")]
        assert d[0] >= d[1] >= d[2]


def test_occupancy_features_bench_times_both_methods_and_checks_them_equal(tmp_path):
    out = tmp_path / "f.json"
    r = subprocess.run([sys.executable, "bench/occupancy_features.py", "--envs", "1", "2", "--cells", "30", "300",
                        "--repeats", "3", "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert [(row["envs"], row["cells"]) for row in rep["rows"]] == [(1, 30), (1, 300), (2, 30), (2, 300)]
    for row in rep["rows"]:
        assert row["equal"] and row["ms"]["dense"] > 0 and row["ms"]["nearest"] > 0


def test_occupancy_clearance_error_stats_by_hand():
    sys.path.insert(0, "bench")
    try:
        from occupancy_clearance_error import _stats
    finally:
        sys.path.pop(0)
    import torch

    true = torch.tensor([0.02, 0.04, 0.06, 0.08])
    occ = torch.tensor([0.02, 0.12, 0.06, 0.05])  # errors 0, +0.08, 0, -0.03
    d_true = torch.tensor([-0.004, -0.004, 0.0, 0.001])  # two entities closing at 0.2 m/s
    d_occ = torch.tensor([-0.002, 0.0, 0.0, 0.0])
    frame = torch.tensor([0.02, 0.10, 0.06, 0.08])  # the frame's scene: the second entity's obstacle came 6 cm
    r = {"true": true, "occ": occ, "frame": frame, "d_true": d_true, "d_occ": d_occ}
    s = _stats(r, torch.ones(4, dtype=torch.bool))
    assert s["samples"] == 4 and s["over_by_5cm"] == 0.25 and s["occ_sees_nothing_within_0.1m"] == 0.25
    # the error's parts: the model's own (occ - frame: 0, +0.02, 0, -0.03) and the age (frame - true: 0, 0.06, 0, 0)
    assert s["model_error_median_m"] == 0.0 and abs(s["model_error_p90_m"] - 0.014) < 1e-4
    assert s["age_error_median_m"] == 0.0 and abs(s["age_error_p90_m"] - 0.042) < 1e-4
    assert s["error_p10_m"] <= s["error_median_m"] <= s["error_p90_m"] and s["error_p90_m"] > 0.03
    assert s["approaching"] == 2 and s["approach_speed_true_m_s"] == 0.2 and s["approach_speed_occ_m_s"] == 0.05
    assert _stats(r, torch.zeros(4, dtype=torch.bool)) == {"samples": 0}
    # the label's cells 1 cm short of the truth; the second entity's nearest label cells hidden from the camera
    r |= {"label": true - 0.01, "hidden": torch.tensor([False, True, False, False])}
    s = _stats(r, torch.ones(4, dtype=torch.bool))
    assert abs(s["label_error_median_m"] + 0.01) < 1e-6 and (s["visible_samples"], s["hidden_samples"]) == (3, 1)
    assert s["hidden_over_label_by_5cm"] == 1.0 and s["visible_over_label_by_5cm"] == 0.0  # +9 cm against +1, +1, -2
    # the union with the frame's voxels: the second entity's miss fixed, a phantom 6 cm short at the fourth
    r |= {"union": torch.tensor([0.02, 0.04, 0.06, 0.02])}
    s = _stats(r, torch.ones(4, dtype=torch.bool))
    assert (s["over_by_5cm"], s["under_by_5cm"]) == (0.25, 0.0)
    assert (s["union_over_by_5cm"], s["union_under_by_5cm"]) == (0.0, 0.25)


def test_occupancy_clearance_error_runs_the_deployed_stack(tmp_path):
    out = tmp_path / "e.json"
    r = subprocess.run([sys.executable, "bench/occupancy_clearance_error.py", "--episodes", "4", "--episode-s", "0.6",
                        "--task", "crossing", "--out", str(out)], capture_output=True, text=True, timeout=300,
                       env={**__import__("os").environ, "PYTHONPATH": "shared:training"})
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert set(rep["by_source"]) == {"standing", "moving", "table"} and rep["window_ticks"] >= 1
    assert rep["camera_period_steps"] == 3 and 0.0 <= rep["body_collision_rate"] <= 1.0
    for s in rep["by_source"].values():
        assert set(s["by_true_clearance_m"]) == {"-1..0.02", "0.02..0.05", "0.05..0.1", "0.1..0.15"}
    standing = rep["by_source"]["standing"]  # a standing obstacle is where its frame saw it
    assert not standing["samples"] or standing["age_error_median_m"] == standing["age_error_p90_m"] == 0.0
    moving = rep["by_source"]["moving"]  # a frame every 3 ticks: a crossing obstacle has moved since its frame
    assert moving["samples"] > 0 and (moving["age_error_median_m"], moving["age_error_p90_m"]) != (0.0, 0.0)
    # the label's cells: every sample is either visible or hidden, and the label errs by about its cells' size
    assert moving["visible_samples"] + moving["hidden_samples"] == moving["samples"]
    assert -0.05 < moving["label_error_median_m"] < 0.0
    assert 0.0 <= moving["union_over_by_5cm"] <= moving["over_by_5cm"]  # the union reads no more room than occ


def test_occupancy_clearance_error_has_no_frame_age_with_a_frame_every_tick(tmp_path):
    out = tmp_path / "e.json"
    r = subprocess.run([sys.executable, "bench/occupancy_clearance_error.py", "--episodes", "4", "--episode-s", "0.6",
                        "--task", "crossing", "--camera-period-steps", "1", "--out", str(out)], capture_output=True,
                       text=True, timeout=300, env={**__import__("os").environ, "PYTHONPATH": "shared:training"})
    assert r.returncode == 0, r.stderr
    rep = json.loads(out.read_text())
    assert rep["camera_period_steps"] == 1
    seen = [s for s in rep["by_source"].values() if s["samples"]]
    assert seen and all(s["age_error_median_m"] == s["age_error_p90_m"] == 0.0 for s in seen)
