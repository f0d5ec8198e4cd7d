"""Ground-truth labels on the workspace grid: ESDF, collidable occupancy and occlusion (Section III-D-3).

The ESDF is the exact signed distance from each voxel centre to the collidable world (obstacles and table),
evaluated analytically; the robot and the tool are *not* part of it, so they are removed from the labels by
construction, and cells the camera cannot see are labelled all the same. Shapes: E envs, grid (X, Y, Z).
"""

from __future__ import annotations

import torch
from cobotguard.learn.clearance import voxel_centres as workspace_centres
from cobotguard.robot.table import Camera, Workspace

from .camera import project
from .config import TaskConfig
from .scene import Scene, scene_sdf

# The table top lies exactly on the lowest voxel face, so its cells sit at exactly half a voxel; this
# tolerance counts them as collidable (the paper's Fig. 5 shows the table as occupied) without letting
# float32 rounding decide.
OCCUPANCY_TOL_M = 1e-4


def voxel_centres(cfg: TaskConfig, device="cpu") -> torch.Tensor:
    """Centres of the task's workspace grid (X * Y * Z, 3) [m] in base, x-major (index (i * Y + j) * Z + k):
    ``cobotguard.learn.clearance.voxel_centres``, the deployed layout."""
    ws = Workspace(tuple(cfg.workspace_lower_m), tuple(cfg.workspace_upper_m), cfg.voxel_m)
    return workspace_centres(ws, device)


def esdf_grid(scene: Scene, centres: torch.Tensor, dims: tuple[int, int, int]) -> torch.Tensor:
    """Scene (E envs) and voxel centres (P, 3) -> ESDF (E, X, Y, Z) [m] (negative inside obstacles/table)."""
    E = scene.box_centre.shape[0]
    return scene_sdf(scene, centres.unsqueeze(0).expand(E, -1, -1)).view(E, *dims)


def occupancy(esdf: torch.Tensor, voxel_m: float) -> torch.Tensor:
    """ESDF (E, X, Y, Z) -> collidable occupancy (E, X, Y, Z) bool: ESDF below half a voxel. Elementwise, so any
    shape, torch or numpy (the MuJoCo benches label their worlds with it)."""
    return esdf < 0.5 * voxel_m + OCCUPANCY_TOL_M


def occluded(depth_clean: torch.Tensor, o: torch.Tensor, R_cam: torch.Tensor, centres: torch.Tensor,
             camera: Camera, stride: float, voxel_m: float, dims: tuple[int, int, int]) -> torch.Tensor:
    """Cells the camera cannot observe (E, X, Y, Z) bool: outside the image or range, or whose centre lies
    more than half a voxel behind the first surface (noise-free depth (E, H', W')) on its line of sight.
    Uses the true (jittered) camera pose (E, 3), (E, 3, 3)."""
    E, H, W = depth_clean.shape
    z, i, j = project(centres.unsqueeze(0).expand(E, -1, -1), o, R_cam, camera, stride)
    in_img = (i >= 0) & (i < H) & (j >= 0) & (j < W) & (z >= camera.min_range_m) & (z <= camera.max_range_m)
    flat = i.clamp(0, H - 1) * W + j.clamp(0, W - 1)
    surface = torch.gather(depth_clean.reshape(E, -1), 1, flat)
    visible = in_img & (z <= surface + 0.5 * voxel_m)
    return (~visible).view(E, *dims)
