"""Simulated depth camera: geometry against a hand-computed ray-box hit, range, noise, dropout, messages."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from cobotguard.geometry import quat_to_matrix
from cobotguard.interface import messages
from cobotguard.robot.table import INDY7
from cobotguard.scenario import Obstacle
from cobotguard.sim.camera import DepthCamera, DepthNoise, depth_to_points, fill_depth_frame
from cobotguard.sim.esdf import box_sdf, table_sdf
from cobotguard.sim.world import SimWorld

IDEAL = DepthNoise(0.0, 0.0, 0.0)
CAM = INDY7.camera
BOX = Obstacle("box", (0.3, 0.3, 0.4), (0.5, 0.0, 0.2))
# Park the arm pointing away from the camera (+y), behind the box.
Q_AWAY = (1.5708, 0.0, -1.5708, 0.0, -1.5708, 0.0)


def _slab_hit(p, d, lo, hi) -> float:
    """Hand-written ray-AABB intersection: smallest t >= 0 with p + t d inside [lo, hi]."""
    with np.errstate(divide="ignore"):
        t1, t2 = (np.asarray(lo) - p) / d, (np.asarray(hi) - p) / d
    return float(np.max(np.minimum(t1, t2)))


@pytest.fixture(scope="module")
def world():
    w = SimWorld()
    w.reset(Q_AWAY)
    w.set_obstacles([BOX])
    return w


def test_box_appears_at_the_right_depth(world):
    cam = DepthCamera.with_resolution(65, 49, noise=IDEAL)  # odd sizes: the centre pixel is on the axis
    depth = cam.render_ideal(world.model, world.data)
    assert depth.shape == (49, 65) and depth.dtype == np.float32
    R, p = cam.camera.R_base_cam(), np.asarray(CAM.position_m)
    lo, hi = np.asarray(BOX.position) - 0.15, np.asarray(BOX.position) + [0.15, 0.15, 0.2]
    t = _slab_hit(p, R[:, 2], lo, hi)  # the optical axis aims at (0.5, 0, 0.2): inside the box
    assert depth[24, 32] == pytest.approx(t, abs=1e-5)
    # every return of the box or the table lies on its surface
    gid = cam.last_geomid.reshape(depth.shape)
    for name, sdf in (("obstacle0", lambda x: box_sdf(x, BOX.position, np.asarray(BOX.size) / 2)),
                      ("table", table_sdf)):
        mask = gid == world.model.geom(name).id
        pts = depth_to_points(np.where(mask, depth, 0.0), cam.camera)
        assert len(pts) > 0.02 * depth.size and np.max(np.abs(sdf(pts))) < 1e-4, name


def test_noise_is_depth_dependent_gaussian(world):
    noise = DepthNoise(base_m=0.002, quad_per_m=0.004, dropout=0.0)
    cam = DepthCamera.with_resolution(160, 120, noise=noise)
    ideal = cam.render_ideal(world.model, world.data)
    noisy = cam.render(world, np.random.default_rng(0))
    both = (ideal > 0) & (noisy > 0)
    err = (noisy - ideal)[both]
    sigma = noise.base_m + noise.quad_per_m * ideal[both] ** 2
    assert abs(np.mean(err)) < 3e-4
    assert np.std(err / sigma) == pytest.approx(1.0, rel=0.1)


def test_out_of_range_is_zero(world):
    near = DepthCamera(replace(CAM, width_px=80, height_px=48, max_range_m=1.2), noise=IDEAL)
    d = near.render_ideal(world.model, world.data)
    assert np.all(d <= 1.2) and np.any(d == 0) and np.any(d > 0)
    far = DepthCamera(replace(CAM, width_px=80, height_px=48, min_range_m=1.3), noise=IDEAL)
    d2 = far.render_ideal(world.model, world.data)
    assert np.all((d2 == 0) | (d2 >= 1.3))
    full = DepthCamera.with_resolution(80, 48, noise=IDEAL).render_ideal(world.model, world.data)
    assert np.all((d2 == 0) == ((full == 0) | (full < 1.3)))
    # the top rows look over the table's far edge into nothing: no return
    assert np.all(full[0] == 0)


def test_dropout_rate(world):
    cam = DepthCamera.with_resolution(160, 120, noise=DepthNoise(0.0, 0.0, dropout=0.2))
    ideal = cam.render_ideal(world.model, world.data)
    d = cam.render(world, np.random.default_rng(1))
    hit = ideal > 0
    assert np.mean(d[hit] == 0) == pytest.approx(0.2, abs=0.02)
    assert np.all(d[~hit] == 0)


def test_camera_body_is_excluded_and_robot_is_seen():
    w = SimWorld()  # home pose: the arm stands in front of the camera
    cam = DepthCamera.with_resolution(106, 60, noise=IDEAL)
    cam.render_ideal(w.model, w.data)
    seen = set(cam.last_geomid[cam.last_geomid >= 0].tolist())
    assert w.model.geom("camera_body").id not in seen
    assert w.model.geom("table").id in seen
    assert any(w.model.geom(g).name.startswith("link") for g in seen)


def test_depth_frame_round_trip(world):
    cam = DepthCamera()
    depth = cam.render(world, np.random.default_rng(2))
    msg = cam.to_message(depth, seq=7, stamp_ns=123)
    assert (msg.width, msg.height) == (424, 240) and msg.header.seq == 7 and msg.header.stamp_ns == 123
    assert (msg.fx, msg.cx, msg.min_range_m, msg.max_range_m) == (CAM.fx, CAM.cx, 0.3, 3.0)
    back = messages.depth_image(messages.decode(messages.DepthFrame, msg.SerializeToString()))
    np.testing.assert_allclose(back, depth, atol=0.0005 + 1e-6)
    np.testing.assert_allclose(quat_to_matrix(msg.q_base_cam_wxyz), CAM.R_base_cam(), atol=1e-9)
    np.testing.assert_allclose(msg.p_base_cam_m, CAM.position_m)
    with pytest.raises(ValueError, match="does not match"):
        fill_depth_frame(messages.DepthFrame(), depth[:10], CAM, 0)


def test_depth_to_points_hand_computed():
    cam = replace(CAM, width_px=5, height_px=3)
    depth = np.zeros((3, 5), dtype=np.float32)
    depth[1, 2] = 2.0  # the centre pixel: straight along the optical axis
    depth[0, 4] = 1.0
    pts = depth_to_points(depth, cam)
    R, p = cam.R_base_cam(), np.asarray(cam.position_m)
    np.testing.assert_allclose(pts[1], p + 2.0 * R[:, 2])
    ray = np.array([(4 - cam.cx) / cam.fx, (0 - cam.cy) / cam.fy, 1.0])
    np.testing.assert_allclose(pts[0], p + R @ ray)
    assert depth_to_points(np.zeros((3, 5)), cam).shape == (0, 3)


@pytest.mark.parametrize("width,height", [(424, 240), (97, 61)])
def test_culled_render_is_the_full_render(width, height):
    """Casting only the rays that may meet a moving geom (the rest from the cached image of the static ones) gives
    the very image, and geom ids, of casting every ray: random arm configurations, a moving and a static
    obstacle, and after the obstacle set changes (a recompiled model, a new cache)."""
    rng = np.random.default_rng(4)
    full = DepthCamera.with_resolution(width, height, noise=IDEAL, cull=False)
    culled = DepthCamera.with_resolution(width, height, noise=IDEAL)
    w = SimWorld()
    sets = ([BOX, Obstacle("cylinder", (0.06, 0.35), (0.5, 0.3, 0.175), velocity=(0.0, -0.2, 0.0))],
            [Obstacle("box", (0.1, 0.1, 0.1), (0.45, -0.2, 0.5), yaw=0.4)], [])
    culled_rays = []
    for obstacles in sets:
        w.set_obstacles(obstacles)
        for _ in range(8):
            w.reset(tuple(rng.uniform(-2.0, 2.0, 6)))
            w.step(0.05 * rng.uniform())  # obstacles move
            a, b = full.render_ideal(w.model, w.data), culled.render_ideal(w.model, w.data)
            assert np.array_equal(a, b) and np.array_equal(full.last_geomid, culled.last_geomid)
            dynamic = culled._split(w.model)[0]
            culled_rays.append(culled._dynamic_mask(w.model, w.data, dynamic).mean())
    assert 0.0 < np.mean(culled_rays) < 0.6  # it does cull: the moving geoms cover part of the image
