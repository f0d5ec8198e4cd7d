"""Scene representations of the paper's Table III ablations (Section IV-G), batched for training and evaluation.

A perception model (``PerceptionNet``, the same 3D-CNN encoder-decoder and critic heads for every row) is trained
on one of three representations, ``PerceptionConfig.representation``:
- ``collidable`` (ours): it reads the raw voxelized point cloud and its own previous prediction (recurrent) and
  reconstructs the *collidable* occupancy: obstacles and table, robot and tool removed, occluded obstacles kept.
- ``input`` (AE, "a 3D CNN pretrained to reconstruct the input voxel grid"): it reads the raw voxels alone (no
  memory) and reconstructs them, robot and tool included.
- ``map`` (Mapping + AE, "explicitly filters out robot and tool points ..., constructs a voxel-based occupancy
  grid" used "as external memory", Voxblox in the paper): each new frame's occupied cells, less those the robot
  and the tool box fill (known geometry, inflated by ``filter_margin_m``), are written into a per-env occupancy
  map; the cells the frame sees free (in front of its measured surface) are cleared; unseen cells (behind a
  surface, no return, outside the image) keep what the map held. The model reads that map (no memory of its own)
  and reconstructs it. As in the paper, the filter also removes obstacle cells close to the robot.

:class:`SceneInput` is what each representation reads, remembers and is trained to reconstruct, so that the
perception trainer, the policy's rollouts (``policy.task``) and the batched evaluator run a model of any kind the
same way. The services run ``collidable`` models only (``cobotguard.learn.perception.check_deployable``).
"""

from __future__ import annotations

import torch
from cobotguard.learn.perception import JOINT_HISTORY, REPRESENTATIONS, proprio_vector

from ..sim import camera as cam
from ..sim.env import BatchedSim, State
from ..sim.kinematics import TorchKinematics


def perception_proprio(st: State) -> torch.Tensor:
    """The proprioception a perception model reads (E, PROPRIO_DIM): the sim's joint history (newest first),
    goal, mode and tool box."""
    return proprio_vector(st.q_hist[:, :JOINT_HISTORY], st.target_pos, st.target_R, st.protective, st.tool_size,
                          st.tool_offset)


def near_robot(kin, q: torch.Tensor, centres: torch.Tensor, dims: tuple[int, int, int], within_m: float,
               chunk: int = 256) -> torch.Tensor:
    """Cells (E, X, Y, Z) bool whose centre lies within ``within_m`` of a collision sphere's surface at joints
    q (E, dof); ``centres`` (X * Y * Z, 3) voxel centres. Computed in env chunks to bound memory."""
    c_spheres, radii = kin.spheres(kin.link_transforms(q))
    flat = centres
    out = []
    for i in range(0, q.shape[0], chunk):
        d = torch.cdist(flat.expand(c_spheres[i:i + chunk].shape[0], -1, -1), c_spheres[i:i + chunk]) - radii
        out.append((d.min(-1).values < within_m).reshape(-1, *dims))
    return torch.cat(out)


class SceneInput:
    """What a model of ``kind`` reads and remembers on the grid of ``sim``; memory (E, X, Y, Z) float per env:
    the model's last prediction (``collidable``), unused zeros (``input``) or the occupancy map (``map``)."""

    def __init__(self, kind: str, sim: BatchedSim, filter_margin_m: float = 0.05):
        if kind not in REPRESENTATIONS:
            raise ValueError(f"unknown representation {kind!r}; known: {REPRESENTATIONS}")
        if kind == "map" and sim.cfg.camera.latency_steps:
            raise ValueError("the map integrates each frame at its render tick: camera latency must be 0")
        self.kind, self.sim, self.margin = kind, sim, filter_margin_m
        # the filter removes the whole robot, its base too (link0 is not part of the collision model)
        self.kin = TorchKinematics(sim.robot, sim.device, collision_links=sim.kin.link_names)

    def initial(self, E: int) -> torch.Tensor:
        return torch.zeros(E, *self.sim.dims, device=self.sim.device)

    @staticmethod
    def forget(memory: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """Zero the memory of the envs whose episode starts (``start`` (E,) bool)."""
        return torch.where(start[:, None, None, None], torch.zeros_like(memory), memory)

    def inputs(self, st: State, memory: torch.Tensor, fresh: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(grid the model reads, its second channel, the memory after this tick's frame) for state ``st``.
        ``fresh`` (E,) bool: envs whose episode just started (their first frame is new whatever the clock)."""
        if self.kind == "collidable":
            return st.voxels, memory, memory
        if self.kind == "input":
            return st.voxels, torch.zeros_like(memory), memory
        new = self.new_frame(st, fresh)
        updated = torch.where(new[:, None, None, None], self.integrate(st, memory), memory)
        return updated, torch.zeros_like(memory), updated

    def after(self, memory: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        """The memory carried to the next tick, given the model's occupancy logits of this one."""
        return torch.sigmoid(logits) if self.kind == "collidable" else memory

    def target(self, st: State, grid: torch.Tensor) -> torch.Tensor:
        """What the model learns to reconstruct (E, X, Y, Z) bool: the collidable occupancy label (ours) or
        the grid it read (AE, Mapping + AE)."""
        return st.occupancy if self.kind == "collidable" else grid > 0.5

    # ------------------------------------------------------------------------------------------ the map
    def new_frame(self, st: State, fresh: torch.Tensor | None) -> torch.Tensor:
        """(E,) bool: a frame was rendered at this tick (the camera's clock), or the env's episode just began."""
        E = st.q.shape[0]
        period = self.sim.cfg.camera.period_steps
        on_clock = period == 1 or int(st.clock) % period == 0
        new = torch.full((E,), on_clock, dtype=torch.bool, device=st.q.device)
        return new if fresh is None else new | fresh

    def robot_cells(self, st: State) -> torch.Tensor:
        """(E, X, Y, Z) bool: cells the robot's collision spheres or the tool box fill, inflated by the margin."""
        sim, c = self.sim, self.sim.centres  # (P, 3)
        robot = near_robot(self.kin, st.q, c, sim.dims, self.margin)
        tc = st.tcp_pos + (st.tcp_R @ st.tool_offset.unsqueeze(-1)).squeeze(-1)  # the tool box, as tool_box_pose
        local = torch.einsum("eji,epj->epi", st.tcp_R, c.unsqueeze(0) - tc.unsqueeze(1))  # cells in the tool frame
        tool = (local.abs() <= st.tool_size.unsqueeze(1) / 2 + self.margin).all(-1).view(-1, *sim.dims)
        return robot | tool

    def integrate(self, st: State, memory: torch.Tensor) -> torch.Tensor:
        """The map after this tick's frame: its occupied cells less the robot's written in, the cells it sees
        free cleared, the others kept."""
        sim = self.sim
        E, H, W = st.depth.shape
        occupied = (st.voxels > 0) & ~self.robot_cells(st)
        o, R = sim.cam_pos0.expand(E, 3), sim.cam_R0.expand(E, 3, 3)  # the calibrated pose, as the point cloud
        z, i, j = cam.project(sim.centres.unsqueeze(0).expand(E, -1, -1), o, R, sim.camera, sim.cfg.camera.stride)
        in_img = (i >= 0) & (i < H) & (j >= 0) & (j < W) & (z > 0)
        surface = torch.gather(st.depth.reshape(E, -1), 1, (i.clamp(0, H - 1) * W + j.clamp(0, W - 1)))
        free = (in_img & (surface > 0) & (z < surface - sim.cfg.voxel_m)).view(E, *sim.dims)  # a cell in front
        kept = torch.where(free, torch.zeros_like(memory), memory)
        return torch.where(occupied, torch.ones_like(memory), kept)
