"""Labels and camera on hand-built scenes: a box at a known place gives the expected occupied, occluded and
observed cells and depth; the torch voxelization agrees with an independent numpy reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cobotguard.robot.table import INDY7
from cobotguard_train.sim import camera as cam
from cobotguard_train.sim import labels as lab
from cobotguard_train.sim.config import TASKS, CameraConfig, TaskConfig
from cobotguard_train.sim.env import BatchedSim
from cobotguard_train.sim.scene import PARK_Z_M, Scene

CFG = TaskConfig()
CAMERA = INDY7.camera
# Box x in [0.46, 0.54], y in [-0.04, 0.04], z in [0, 0.28]: off the voxel faces, so the cells are unambiguous.
BOX_CENTRE, BOX_HALF = (0.5, 0.0, 0.14), (0.04, 0.04, 0.14)


def one_box_scene(present: bool = True) -> Scene:
    c = torch.tensor([[BOX_CENTRE if present else (0.0, 0.0, PARK_Z_M)]])
    z1, z2 = torch.zeros(1, 0), torch.zeros(1, 0, 3)
    return Scene(c, torch.zeros(1, 1), torch.tensor([[BOX_HALF]]), torch.zeros(1, 1, 3), z2, z1, z1, z2)


def render(scene: Scene, stride: int = 4) -> tuple[torch.Tensor, cam.Rays]:
    """Noise-free depth of table + obstacles only (no robot, tool parked), nominal camera."""
    rays = cam.make_rays(CAMERA, stride, "cpu")
    t = INDY7.table
    table_c = torch.tensor([[[(a + b) / 2 for a, b in zip(t.lower_m, t.upper_m)]]])
    table_h = torch.tensor([[[(b - a) / 2 for a, b in zip(t.lower_m, t.upper_m)]]])
    eye = torch.eye(3).expand(1, 1, 3, 3)
    n0, n03, n033 = torch.zeros(1, 0), torch.zeros(1, 0, 3), torch.zeros(1, 0, 3, 3)
    prims = cam.RenderPrims(
        torch.cat([table_c, scene.box_centre], 1), torch.cat([eye, eye], 1), torch.cat([table_h, scene.box_half], 1),
        n03, n033, n0, n0, n03, n033, n0, n0,
        torch.tensor([[[0.0, 0.0, PARK_Z_M]]]), eye, torch.full((1, 1, 3), 0.01), torch.ones(1),
    )
    o, R = cam.nominal_pose(CAMERA)
    return cam.cast(o[None], R[None], rays, prims, None), rays


def test_occupancy_of_a_known_box():
    centres = lab.voxel_centres(CFG)
    occ = lab.occupancy(lab.esdf_grid(one_box_scene(), centres, CFG.grid_dims), CFG.voxel_m)[0]
    expected = torch.zeros(CFG.grid_dims, dtype=torch.bool)
    expected[:, :, 0] = True  # the table top (cells at exactly half a voxel above it)
    expected[5:7, 9:11, 0:6] = True  # x centres 0.475, 0.525; y -0.025, 0.025; z 0.025 .. 0.275
    assert torch.equal(occ, expected)
    esdf = lab.esdf_grid(one_box_scene(), centres, CFG.grid_dims)[0]
    assert abs(esdf[5, 9, 3].item() - (-0.015)) < 1e-6  # centre (0.475, -0.025, 0.175): 0.015 inside the x/y faces
    assert abs(esdf[7, 9, 3].item() - 0.035) < 1e-6  # centre x = 0.575, 0.035 beyond the x = 0.54 face


def test_depth_of_known_surfaces():
    depth, rays = render(one_box_scene(), stride=1)
    o, R = cam.nominal_pose(CAMERA)
    # The box's front face (y = -0.04) at x = 0.5, z = 0.2, and the bare table top at (0.3, -0.3, 0).
    for p in ((0.5, -0.04, 0.2), (0.3, -0.3, 0.0)):
        z, i, j = cam.project(torch.tensor([[p]]), o[None], R[None], CAMERA, 1)
        # The pixel centre's ray hits within a pixel's footprint of p: compare with 1 cm slack.
        assert abs(depth[0, i.item(), j.item()].item() - z.item()) < 0.01


def test_occluded_cells_behind_the_box():
    centres = lab.voxel_centres(CFG)
    o, R = cam.nominal_pose(CAMERA)
    masks = {}
    for present in (True, False):
        depth, _ = render(one_box_scene(present))
        masks[present] = lab.occluded(depth, o[None], R[None], centres, CAMERA, 4, CFG.voxel_m, CFG.grid_dims)[0]

    def cell(x, y, z):
        return tuple(int((v - lo) / CFG.voxel_m) for v, lo in zip((x, y, z), CFG.workspace_lower_m))

    behind, front, inside = cell(0.5, 0.2, 0.1), cell(0.5, -0.3, 0.1), cell(0.51, 0.01, 0.1)
    assert masks[True][behind] and not masks[False][behind]  # the box hides the cell behind it
    assert not masks[True][front] and not masks[False][front]
    assert masks[True][inside]
    assert masks[True].sum() > masks[False].sum()
    # Cells under the table top's surface layer are seen from above; nothing in the empty scene hides the
    # first layer except the camera's field of view and range.
    top = masks[False][:, :, 1:]
    assert top.float().mean() < 0.2


def numpy_voxelize(depth: np.ndarray, stride: int, cfg: TaskConfig) -> np.ndarray:
    """Independent float64 reference: pixel (u, v), depth z -> p = o + R_base_cam @ (z (u - cx) / fx, ...)."""
    H, W = depth.shape
    R = CAMERA.R_base_cam()
    o = np.asarray(CAMERA.position_m)
    grid = np.zeros(cfg.grid_dims, dtype=np.uint8)
    for i in range(H):
        for j in range(W):
            z = float(depth[i, j])
            if z <= 0:
                continue
            u, v = j * stride + (stride - 1) / 2, i * stride + (stride - 1) / 2
            p = o + R @ np.array([z * (u - CAMERA.cx) / CAMERA.fx, z * (v - CAMERA.cy) / CAMERA.fy, z])
            ijk = np.floor((p - np.asarray(cfg.workspace_lower_m)) / cfg.voxel_m).astype(int)
            if (ijk >= 0).all() and (ijk < np.asarray(cfg.grid_dims)).all():
                grid[tuple(ijk)] = 1
    return grid


def test_voxelization_matches_numpy_reference():
    cfg = TASKS["default"]
    sim = BatchedSim(cfg, 2)
    s = sim.reset(torch.Generator().manual_seed(5))
    E = s.depth.shape[0]
    vox = cam.voxelize(s.depth, sim.cam_pos0.expand(E, 3), sim.cam_R0.expand(E, 3, 3), sim.rays,
                       cfg.workspace_lower_m, cfg.voxel_m, cfg.grid_dims)
    assert torch.equal(vox, s.voxels)
    for e in range(E):
        ref = numpy_voxelize(s.depth[e].numpy(), cfg.camera.stride, cfg)
        agree = (ref == s.voxels[e].numpy()).mean()
        assert agree >= 0.98, agree
        assert ref.sum() > 50


def test_sensor_noise_is_drawn_per_episode_in_its_ranges():
    """The training sensor model is a range drawn per episode that holds the deployed sim camera's model and a
    RealSense D435's published depth RMS error (<= 2 % at 2 m: k z^2 with k up to 0.02 * 2 / 2^2 = 0.01 /m,
    docs/training_sim.md); each env's depth gets its own noise and dropout."""
    cc = CameraConfig()
    mujoco_camera = pytest.importorskip("cobotguard.sim.camera")
    deployed = mujoco_camera.DepthNoise()
    assert cc.noise_base_m[0] <= deployed.base_m <= cc.noise_base_m[1]
    assert cc.noise_quad_per_m[0] <= deployed.quad_per_m <= cc.noise_quad_per_m[1]
    assert cc.dropout[0] <= deployed.dropout <= cc.dropout[1]
    assert cc.noise_quad_per_m[0] <= 0.005 and cc.noise_quad_per_m[1] >= 0.02 * 2.0 / 2.0**2 - 1e-12
    with pytest.raises(ValueError, match="dropout"):
        CameraConfig(dropout=(0.0, 1.0))
    with pytest.raises(ValueError, match="noise_quad_per_m"):
        CameraConfig(noise_quad_per_m=(0.01, 0.002))

    drawn = cam.sample_noise(cc, 2000, torch.Generator().manual_seed(0), "cpu")
    for x, (lo, hi) in zip(drawn, (cc.noise_base_m, cc.noise_quad_per_m, cc.dropout)):
        assert lo <= x.min().item() and x.max().item() <= hi
        assert x.min().item() < lo + 0.02 * (hi - lo) and x.max().item() > hi - 0.02 * (hi - lo)  # spans it

    # Per env: a flat surface at 2 m seen by 3 envs with their own models.
    z = torch.full((3, 200, 200), 2.0)
    models = cam.SensorNoise(torch.tensor([0.0, 0.002, 0.0]), torch.tensor([0.002, 0.01, 0.0]),
                             torch.tensor([0.0, 0.0, 0.2]))
    d = cam.sensor_effects(z, CAMERA, models, 0.0, torch.Generator().manual_seed(1))
    std = [(d[e][d[e] > 0] - 2.0).std().item() for e in range(3)]
    assert std[0] == pytest.approx(0.002 * 4, rel=0.05) and std[1] == pytest.approx(0.002 + 0.01 * 4, rel=0.05)
    assert std[2] == 0.0 and (d[2] == 0).float().mean().item() == pytest.approx(0.2, abs=0.01)
    assert (d[:2] == 0).sum() == 0

    s = BatchedSim(TASKS["default"], 16, render=False).reset(torch.Generator().manual_seed(2))
    assert s.cam_noise.quad_per_m.shape == (16,) and s.cam_noise.quad_per_m.unique().numel() == 16
