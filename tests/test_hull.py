"""Convex-hull perception (cobotguard.perception.hull, .tracking) and the baselines on it: clustering and hulls on
synthetic clouds, the robot / tool / table removed from the sim camera's frames, the Kalman tracker, hull
distances against brute force (numpy) and the k-DOP bound (torch), bad frames holding the arm, and eval."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from cobotguard import eval as ev
from cobotguard.control import registry
from cobotguard.control.distance import box_distance, hull_distance
from cobotguard.control.observation import CommandState, ObservationBuilder, Stamped
from cobotguard.control.pipeline import make_pipeline
from cobotguard.eval_camera import SimDepthFeed
from cobotguard.interface.commands import Goal
from cobotguard.perception.hull import HullConfig, RobotMask, cluster_hull, clusters, hull_obstacle, obstacle_points
from cobotguard.perception.reference import points as frame_points
from cobotguard.perception.tracking import ConstantVelocityKalman, HullPerception, HullScene, HullTracker, TrackerConfig
from cobotguard.robot.kinematics import link_transforms
from cobotguard.robot.table import INDY7
from cobotguard.scenario import load_scenario
from cobotguard.sim.world import SimWorld
from scipy.spatial import ConvexHull, cKDTree

CFG = HullConfig()
DOWN = (math.pi, 0.0, math.pi)


def _box_cloud(lo, hi, step=0.01) -> np.ndarray:
    axes = [np.arange(a, b + step / 2, step) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _box_hull(centre, size, stamp=0.0, velocity=(0.0, 0.0, 0.0), yaw=0.0):
    """The hull of an upright box (8 corners), as a HullObstacle."""
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * np.asarray(size) / 2
    corners = corners @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + np.asarray(centre)
    return hull_obstacle(ConvexHull(corners), stamp, velocity)


def _frame(scenario: str, seed: int = 0):
    world = SimWorld(load_scenario(scenario), seed=seed)
    return world, SimDepthFeed().frame(world, 0.0).value


def test_two_boxes_make_two_clusters_whose_hulls_have_the_boxes_volumes():
    a = _box_cloud((0.30, -0.20, 0.00), (0.40, -0.10, 0.20))  # 10 x 10 x 20 cm
    b = _box_cloud((0.50, 0.10, 0.00), (0.65, 0.18, 0.12))  # 15 x 8 x 12 cm, 10 cm away
    rng = np.random.default_rng(0)
    cloud = rng.permutation(np.concatenate([a, b, rng.uniform(0.2, 0.8, (3, 3))]))  # + 3 speckles: noise
    found = clusters(cloud, CFG)
    assert len(found) == 2
    volumes = sorted(ConvexHull(c).volume for c in found)
    np.testing.assert_allclose(volumes, sorted([0.1 * 0.1 * 0.2, 0.15 * 0.08 * 0.12]), rtol=1e-6)
    assert clusters(cloud[:5], CFG) == []  # too few points for any cluster


def test_hull_completion_reaches_the_table_and_a_flat_cluster_gets_a_box():
    front = _box_cloud((0.45, -0.05, 0.10), (0.55, -0.05, 0.30))  # a box's front face only, seen from -y
    h = cluster_hull(front, np.asarray(INDY7.camera.position_m), CFG)
    lo, hi = h.points[h.vertices].min(axis=0), h.points[h.vertices].max(axis=0)
    assert lo[2] == pytest.approx(0.0) and hi[2] == pytest.approx(0.30, abs=1e-9)  # down to the table top
    assert hi[1] > -0.05 + 0.5 * CFG.shadow_depth_m  # and pushed back, away from the camera
    line = np.stack([np.linspace(0.4, 0.5, 20), np.zeros(20), np.full(20, 0.2)], axis=1)  # collinear
    box = cluster_hull(line, np.asarray(INDY7.camera.position_m),
                       dataclasses.replace(CFG, shadow_depth_m=0.0, extrude_to_table=False))
    assert box.volume > 0 and len(box.vertices) == 8


def test_robot_tool_and_table_points_are_removed_from_the_sim_frames():
    world, frame = _frame("free_space")  # the arm, its tool, the table and nothing else
    mask = RobotMask()
    assert len(obstacle_points(frame, world.q, world.tool, CFG, mask)) < CFG.min_cluster_points
    assert HullPerception().step(frame, world.q, world.tool, 0.0).obstacles == ()
    # without the robot's geometry, the arm and the tool are obstacles
    raw = frame_points(frame).astype(float)
    ws = INDY7.workspace
    raw = raw[((raw >= ws.lower_m) & (raw <= ws.upper_m)).all(axis=1) & (raw[:, 2] > CFG.table_clearance_m)]
    assert len(clusters(raw, CFG)) >= 1
    # the mask itself: sphere centres, the tool box's centre and the table go; a point in free space stays
    T = link_transforms(world.q)
    tool_centre = T["tcp"][:3, :3] @ np.asarray(world.tool.offset) + T["tcp"][:3, 3]
    p = np.array([T["link3"][:3, 3], tool_centre, [0.5, 0.3, 0.5]])
    np.testing.assert_array_equal(mask.keep(p, world.q, world.tool, CFG), [False, False, True])
    # the box of static_center is found once, where it stands, from the table up to its top
    world, frame = _frame("static_center")
    hulls = HullPerception().step(frame, world.q, world.tool, 0.0).obstacles
    assert len(hulls) == 1
    ob = world.current_obstacles()[0]
    lo, hi = hulls[0].vertices.min(axis=0), hulls[0].vertices.max(axis=0)
    assert lo[2] == pytest.approx(0.0, abs=1e-9) and hi[2] == pytest.approx(ob.size[2], abs=0.01)
    np.testing.assert_allclose((lo + hi)[:2] / 2, ob.position[:2], atol=0.03)


def test_kalman_update_by_hand():
    cfg = TrackerConfig(meas_std_m=0.01, init_speed_std_m_s=0.5)
    kf = ConstantVelocityKalman(np.zeros(3), cfg)
    kf.update(np.array([0.01, 0.0, 0.0]))  # P_pp = R: the gain on position is 1/2, the velocity is uncorrelated
    np.testing.assert_allclose(kf.position, [0.005, 0, 0], atol=1e-15)
    np.testing.assert_allclose(kf.velocity, 0.0, atol=1e-15)
    assert kf.P[0, 0] == pytest.approx(0.01**2 / 2)
    kf.predict(0.1)  # P' = F P F^T + Q, by hand for the x axis
    q = cfg.accel_std_m_s2**2
    assert kf.P[0, 0] == pytest.approx(0.01**2 / 2 + 0.1**2 * 0.25 + q * 0.1**3 / 3)
    assert kf.P[0, 3] == pytest.approx(0.1 * 0.25 + q * 0.1**2 / 2)


def test_tracker_follows_a_moving_cluster_and_ends_lost_tracks():
    rng = np.random.default_rng(1)
    tracker, dt, v = HullTracker(), 1 / 15, np.array([0.0, -0.3, 0.0])
    ids = set()
    for k in range(20):
        t = k * dt
        moving = _box_hull(np.array([0.5, 0.3, 0.15]) + v * t + rng.normal(0, 0.003, 3), (0.1, 0.1, 0.3), t)
        static = _box_hull(np.array([0.3, -0.3, 0.1]) + rng.normal(0, 0.003, 3), (0.1, 0.1, 0.2), t)
        out = tracker.update([static, moving] if k % 2 else [moving, static], t)  # order must not matter
        assert len(out) == 2
        ids |= {o.track_id for o in out}
    assert ids == {0, 1}  # associated across all frames: no track was born again
    by_id = {o.track_id: o for o in out}
    moving_id = next(i for i, o in by_id.items() if o.centroid[0] > 0.4)
    np.testing.assert_allclose(by_id[moving_id].velocity, v, atol=0.05)  # the estimate converged
    np.testing.assert_allclose(by_id[1 - moving_id].velocity, 0.0, atol=0.05)
    # the moving one leaves the view: it coasts max_misses frames along its velocity, then its track ends
    y0 = by_id[moving_id].centroid[1]
    for m in range(1, tracker.cfg.max_misses + 2):
        t = (19 + m) * dt
        out = tracker.update([_box_hull((0.3, -0.3, 0.1), (0.1, 0.1, 0.2), t)], t)
        coasting = [o for o in out if o.track_id == moving_id]
        if m <= tracker.cfg.max_misses:
            assert coasting and coasting[0].centroid[1] == pytest.approx(y0 - 0.3 * m * dt, abs=0.02)
        else:
            assert not coasting and len(out) == 1
    # a far jump is a new obstacle, not the old one
    out = tracker.update([_box_hull((0.3, 0.4, 0.1), (0.1, 0.1, 0.2), 2.0)], 2.0)
    assert {o.track_id for o in out} == {1 - moving_id, 2}


def test_hull_distance_matches_brute_force_and_its_normal_the_gradient():
    rng = np.random.default_rng(0)
    h = hull_obstacle(ConvexHull(rng.normal(size=(40, 3)) * [0.1, 0.05, 0.08] + [0.5, 0.0, 0.2]), 0.0)
    V, T = h.vertices, h.triangles
    A, B, C = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    area = np.linalg.norm(np.cross(B - A, C - A), axis=1) / 2
    m = 200_000  # dense samples of the surface: the brute-force reference, ~1 mm apart
    k = rng.choice(len(T), m, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(m)), rng.random(m)
    S = (1 - r1)[:, None] * A[k] + (r1 * (1 - r2))[:, None] * B[k] + (r1 * r2)[:, None] * C[k]
    x = rng.uniform(-0.3, 0.3, (1500, 3)) + [0.5, 0.0, 0.2]
    d, n = hull_distance(x, h)
    inside = (x @ h.planes[:, :3].T + h.planes[:, 3] <= 0).all(axis=1)
    bf = np.where(inside, -1.0, 1.0) * cKDTree(S).query(x)[0]
    assert inside.sum() > 20
    assert np.all(np.abs(d - bf) < 2e-3) and np.all(np.abs(d) <= np.abs(bf) + 1e-9)  # exact <= sampled
    e = 1e-6
    grad = np.stack([(hull_distance(x + e * u, h)[0] - hull_distance(x - e * u, h)[0]) / (2 * e) for u in np.eye(3)],
                    axis=1)
    np.testing.assert_allclose(n, grad, atol=1e-4)
    # a box's hull is the box: the analytic distance
    box = _box_hull((0.5, 0.1, 0.2), (0.12, 0.2, 0.3), yaw=0.4)
    np.testing.assert_allclose(hull_distance(x, box)[0], box_distance(x, (0.5, 0.1, 0.2), (0.06, 0.1, 0.15), 0.4)[0],
                               atol=1e-9)
    # moving a hull moves its distance field
    moved = box.moved(0.5)
    assert moved is not box and np.allclose(moved.vertices, box.vertices)  # zero velocity: in place
    fast = dataclasses.replace(box, velocity=np.array([0.0, -0.2, 0.0])).moved(0.5)
    np.testing.assert_allclose(hull_distance(x, fast)[0], hull_distance(x + [0, 0.1, 0], box)[0], atol=1e-9)


def test_torch_kdop_contains_the_hull_is_exact_for_a_box_and_moves():
    torch = pytest.importorskip("torch")
    from cobotguard.control.distance_torch import scene_min_sdf, scene_tensors

    rng = np.random.default_rng(2)
    x = rng.uniform(-0.3, 0.3, (2000, 3)) + [0.5, 0.0, 0.2]
    blob = hull_obstacle(ConvexHull(rng.normal(size=(40, 3)) * [0.1, 0.05, 0.08] + [0.5, 0.0, 0.2]), 0.0,
                         velocity=(0.0, 0.2, 0.0))
    box = _box_hull((0.5, 0.1, 0.2), (0.12, 0.2, 0.3), yaw=0.4)
    for h in (blob, box):
        scene = scene_tensors((h,), None, "cpu", torch.float64)
        assert scene.shapes == 1
        pts = torch.tensor(x).view(1, 1, -1, 3).expand(1, 2, -1, 3)
        d = scene_min_sdf(pts, scene, torch.tensor([0.0, 0.5], dtype=torch.float64)).numpy()  # (1, 2, P)
        exact_now, exact_later = hull_distance(x, h)[0], hull_distance(x, h.moved(0.5))[0]
        assert np.all(d[0, 0] <= exact_now + 1e-9) and np.all(d[0, 1] <= exact_later + 1e-9)  # the safe side
    # the box: exact inside and in front of its faces
    ex = box_distance(x, (0.5, 0.1, 0.2), (0.06, 0.1, 0.15), 0.4)
    c, s = math.cos(0.4), math.sin(0.4)
    local = (x - [0.5, 0.1, 0.2]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    face = (np.abs(local) > [0.06, 0.1, 0.15]).sum(axis=1) <= 1
    np.testing.assert_allclose(d[0, 0][face], ex[0][face], atol=1e-9)


GOAL = Goal((0.5, 0.0, 0.3), DOWN)


def _tick(pipe, now, scene, stamp=None):
    obs = ObservationBuilder(pipe.controller.needs).build(
        now, CommandState(GOAL, "engage"), Stamped((np.asarray(INDY7.q_home_rad), None), now),
        sources={"hull": lambda: None if scene is None else Stamped(scene, now if stamp is None else stamp)})
    return pipe.step(obs)


def test_registry_variants_and_bad_frames_never_move_the_arm():
    assert registry.perceptions("apf") == ["ground_truth", "hull", "sdf"]  # sdf: tests/test_sdf_perception.py
    assert registry.perceptions("mppi") == ["ground_truth", "hull", "sdf"]
    assert registry.spec("apf", "hull").needs == {"hull"} and registry.spec("apf", "ground_truth").needs == {
        "ground_truth"}
    with pytest.raises(ValueError, match="no perception"):
        registry.spec("nominal", "hull")
    world, frame = _frame("static_center")
    q, tool = world.q, world.tool
    good = HullPerception().step(frame, q, tool, 0.0)
    nan_frame = dataclasses.replace(frame)
    object.__setattr__(nan_frame, "p_base_cam_m", np.array([np.nan, 0.0, 0.0]))  # as a corrupt frame would be
    empty = dataclasses.replace(frame, depth_raw=np.zeros_like(frame.depth_raw))
    assert good.ok and len(good.obstacles) == 1
    cases = {"nan depth": HullPerception().step(nan_frame, q, tool, 0.0),
             "empty frame": HullPerception().step(empty, q, tool, 0.0),
             "nan joints": HullPerception().step(frame, np.full(6, np.nan), tool, 0.0)}
    assert not any(s.ok for s in cases.values())
    home = np.asarray(INDY7.q_home_rad)
    for name in ("apf", "mppi"):
        def pipeline(name=name):
            pipe = make_pipeline(name, perception="hull")
            if name == "mppi":  # a small sampler: the holds do not depend on its size
                from cobotguard.control.mppi import MppiConfig, MppiController

                pipe.controller = MppiController(pipe.nominal, MppiConfig(samples=64), perception="hull")
            return pipe

        out = _tick(pipeline(), 0.0, good)
        assert out.controller == name and np.abs(out.q_cmd_rad - home).max() > 1e-6, name  # it moves on a good one
        bad = {**{k: dict(scene=s) for k, s in cases.items()}, "no frame": dict(scene=None),
               "stale frame": dict(scene=good, stamp=-0.5),
               "non-finite hull": dict(scene=HullScene((dataclasses.replace(good.obstacles[0], velocity=np.full(
                   3, np.nan)),), 0.0))}
        for what, kw in bad.items():
            pipe = pipeline()
            for k in range(3):
                out = _tick(pipe, 0.02 * k, **kw)
                assert out.controller == "hold", (name, what)
                np.testing.assert_array_equal(out.q_cmd_rad, home, err_msg=f"{name}: {what}")


def test_eval_apf_on_hulls_moves_and_reports_its_perception(tmp_path, capsys):
    """A 1.5 s piece of static_center (the box in the goal path, Protective) through ``cobotguard eval``."""
    sc = load_scenario("static_center")
    text = (tmp_path / "short.yaml")
    text.write_text(
        "name: short\nduration: 1.5\nmode: protective\n"
        f"robot: {{q0: {list(sc.q0_rad)}}}\n"
        "goal_path: {waypoints: [[0.5, 0.35, 0.25], [0.5, -0.35, 0.25]], rpy: [3.14159265, 0.0, 3.14159265], "
        "speed: 0.25}\n"
        "obstacles:\n  - {shape: box, size: [0.10, 0.10, 0.30], position: [0.5, 0.0, 0.15]}\n")
    assert ev.main(["--scenario", str(text), "--controller", "apf", "--perception", "hull", "--trials", "1",
                    "--detail"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["controller"] == "apf" and report["perception"] == ["hull"]
    assert report["hull"]["tracker"]["max_misses"] == TrackerConfig().max_misses
    assert report["active_share"]["apf"] > 0.9 and report["collision_rate"] == 0.0
    assert report["detail"][0]["final_error_m"] < 0.65  # it moved toward the end of the path (0.7 m from its start)
    with pytest.raises(ValueError, match="no perception 'hull'"):
        ev.EvalArgs(controller="nominal", perception="hull")
    # the same on the live services: the ik runs the tracked perception on sensor/depth (perception.tracked_input)
    assert ev.main(["--scenario", str(text), "--controller", "apf", "--perception", "hull", "--trials", "1",
                    "--detail", "--realtime"]) == 0
    live = json.loads(capsys.readouterr().out)
    assert live["backend"] == "live" and live["perception"] == ["hull"] and live["collision_rate"] == 0.0
    counts = live["hull"]["counts"]
    # 15 Hz for 1.5 s; on the loaded 2-core machine (make test builds the docker images meanwhile) a frame may
    # now and then arrive too old, which the ik drops (one of 21 seen)
    assert counts["frames"] >= 10 and counts["too_old"] <= 2, counts
    assert counts["no_joints"] <= 2, counts  # a first frame may come before the first joint state
    assert counts["world_replaced"] >= 1, counts  # the trial's scenario load: tracks from before it forgotten
    assert live["detail"][0]["final_error_m"] < 0.65


def test_the_bus_input_takes_the_arm_at_the_frame_and_stamps_the_sensor_time():
    """``TrackedInput`` (the ik's hull / sdf input): the joint state nearest the frame's origin stamp, the frame's
    age taken off its arrival, and frames it cannot place refused with a reason, the last scene kept."""
    from cobotguard.perception.tracked_input import JOINT_MATCH_S, TrackedInput, make_tracked_perception

    world, frame = _frame("static_center")
    perception, info = make_tracked_perception("hull")
    tracked = TrackedInput(perception, "hull")
    t0_ns = 10**18
    assert tracked.process(frame, t0_ns, 0.03, 100.0, None) is not None  # no joint state yet
    assert tracked.get() is None and tracked.counts.no_joints == 1
    far = np.array(world.q) + 0.3
    tracked.add_joints(t0_ns - 40_000_000, far)
    tracked.add_joints(t0_ns - 5_000_000, world.q)  # nearer the frame's stamp: the arm as the camera saw it
    tracked.add_joints(t0_ns + 45_000_000, far)
    assert np.array_equal(tracked.joints_at(t0_ns), world.q)
    assert tracked.joints_at(t0_ns + int(2 * JOINT_MATCH_S * 1e9) + 45_000_000) is None
    assert tracked.process(frame, t0_ns, 0.03, 100.0, None) is None
    got = tracked.get()
    assert got.stamp_s == pytest.approx(99.97) and got.value.ok  # sensor time on the consumer's clock
    assert len(got.value.obstacles) == 1  # the box; the arm's own points removed at its joints
    for age in (0.6, -0.2):  # older than max_frame_age_s, or from the future (clocks out of step)
        assert "old at arrival" in tracked.process(frame, t0_ns, age, 101.0, None)
    assert tracked.counts.too_old == 2 and tracked.get() is got and tracked.counts.frames == 1
    tracked.reset()
    assert tracked.get() is None
    with pytest.raises(FileNotFoundError, match="train sdf"):
        make_tracked_perception("sdf", None)
    with pytest.raises(ValueError, match="unknown"):
        make_tracked_perception("voxels")
