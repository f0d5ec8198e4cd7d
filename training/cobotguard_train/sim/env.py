"""The batched simulator's functional API: ``state = sim.reset(gen)``, ``state = sim.step(state, action, gen)``.

:class:`BatchedSim` holds only constants (robot tensors, rays, config); everything that changes lives in the
immutable :class:`State`. Randomness comes from the ``torch.Generator`` passed in (or torch's global one).
The action is the residual joint target of Section III-C-2: ``q_des = q + a`` (rad), clipped to the joint
limits; each joint follows ``q_des`` as a first-order lag with time constant ``joint_tau_s`` and the table's
velocity limits, at 50 Hz. Episodes end after ``episode_s``; finished envs are reset inside ``step`` (the
returned state then shows the new episode, while ``costs``/``rewards``/``done`` describe the transition that
ended the old one). Shapes: E = num_envs, dof = 6, grid (X, Y, Z).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from cobotguard.geometry import make_T, rpy_to_matrix
from cobotguard.robot.table import INDY7, RobotTable

from . import camera as cam
from . import costs as cost_fns
from . import labels as lab
from .config import TaskConfig
from .kinematics import TorchKinematics, axis_angle_to_matrix, rpy_to_matrix_t, tool_box_pose, tool_corners
from .scene import Scene, clear_robot, move, sample_scene, scene_sdf


@dataclass(frozen=True)
class State:
    """Everything that changes, batched over E envs (a frozen value; ``step`` returns a new one).

    q, qdot (E, dof) [rad, rad/s]; q_des_1, q_des_2 (E, dof): joint targets of the last two steps;
    tcp_pos (E, 3), tcp_R (E, 3, 3): T_base_tcp; tool_size, tool_offset (E, 3) [m, TCP frame]; tool_fill (E,);
    tool_corners (E, 8, 3) [base]; protective (E,) bool (else Engage); target_pos (E, 3), target_R (E, 3, 3);
    scene: obstacles; cam_pos (E, 3), cam_R (E, 3, 3): the true (jittered) camera pose; t (E,) step in episode;
    depth (E, H', W') measured depth [m] (0 = no return); voxels (E, X, Y, Z) uint8 observed point cloud;
    esdf (E, X, Y, Z) [m], occupancy (E, X, Y, Z) bool, occluded (E, X, Y, Z) bool: labels;
    costs / rewards: dicts of (E,) float (Table I, rewards unscaled); done (E,) bool.
    Costs are evaluated on the state after the step (the speeds over the step), so they belong to this frame.
    With ``render=False`` the camera fields (depth, voxels, occluded) are empty placeholders.
    """

    q: torch.Tensor
    qdot: torch.Tensor
    q_des_1: torch.Tensor
    q_des_2: torch.Tensor
    tcp_pos: torch.Tensor
    tcp_R: torch.Tensor
    tool_size: torch.Tensor
    tool_offset: torch.Tensor
    tool_fill: torch.Tensor
    tool_corners: torch.Tensor
    protective: torch.Tensor
    target_pos: torch.Tensor
    target_R: torch.Tensor
    scene: Scene
    cam_pos: torch.Tensor
    cam_R: torch.Tensor
    t: torch.Tensor
    depth: torch.Tensor
    voxels: torch.Tensor
    esdf: torch.Tensor
    occupancy: torch.Tensor
    occluded: torch.Tensor
    costs: dict[str, torch.Tensor]
    rewards: dict[str, torch.Tensor]
    done: torch.Tensor

    def replace(self, **kw) -> State:
        return dataclasses.replace(self, **kw)


def _where(mask: torch.Tensor, a, b):
    """Per-env select over tensors, NamedTuples and dicts: ``a`` where mask (E,) else ``b``."""
    if isinstance(a, torch.Tensor):
        if a.dim() == 0 or a.shape[0] != mask.shape[0]:  # placeholders of unrendered observations
            return a
        return torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a, b)
    if isinstance(a, dict):
        return {k: _where(mask, a[k], b[k]) for k in a}
    if isinstance(a, State):
        return State(*(_where(mask, getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(State)))
    return type(a)(*(_where(mask, x, y) for x, y in zip(a, b)))


class BatchedSim:
    """Constants of E parallel envs of one :class:`TaskConfig` on one device."""

    def __init__(self, cfg: TaskConfig, num_envs: int, device: str | torch.device = "cpu",
                 robot: RobotTable = INDY7, render: bool = True):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.cfg, self.num_envs, self.robot, self.render = cfg, num_envs, robot, render
        self.device = torch.device(device)
        self.kin = TorchKinematics(robot, self.device)
        self.camera = robot.camera
        ws = None if cfg.camera.cull_margin_m is None else (cfg.workspace_lower_m, cfg.workspace_upper_m)
        self.rays = cam.make_rays(self.camera, cfg.camera.stride, self.device, ws, cfg.camera.cull_margin_m or 0.0)
        self.cam_pos0, self.cam_R0 = cam.nominal_pose(self.camera, self.device)
        self.centres = lab.voxel_centres(cfg, self.device)
        self.dims = cfg.grid_dims
        self._build_render_constants()

    # ------------------------------------------------------------------------------------------ constants
    def _build_render_constants(self) -> None:
        kw = dict(device=self.device, dtype=torch.float32)
        cyl, cap = [], []
        for link in self.robot.links:
            li = self.kin.link_names.index(link.name)
            for p in link.primitives:
                T = make_T(rpy_to_matrix(p.rpy), p.xyz)
                if p.kind == "cylinder":
                    cyl.append((li, T, p.radius_m, p.length_m / 2))
                elif p.kind == "capsule":
                    cap.append((li, T, p.radius_m, p.length_m / 2))
        for name, prims in (("cyl", cyl), ("cap", cap)):
            setattr(self, f"_{name}_link", torch.tensor([c[0] for c in prims], device=self.device, dtype=torch.long))
            setattr(self, f"_{name}_T", torch.tensor(np.stack([c[1] for c in prims]), **kw))
            setattr(self, f"_{name}_radius", torch.tensor([c[2] for c in prims], **kw))
            setattr(self, f"_{name}_half", torch.tensor([c[3] for c in prims], **kw))
        g = self.robot.gripper
        y = g.finger_gap_m + g.finger_extents_m[1] / 2 + self.cfg.finger_open_m
        # Palm and the two finger pads, in the TCP frame (fingers slide along tcp y, as in the URDF/MJCF).
        self._grip_centre = torch.tensor([g.palm_center_m, (0.0, y, g.finger_z_m), (0.0, -y, g.finger_z_m)], **kw)
        self._grip_half = torch.tensor([g.palm_extents_m, g.finger_extents_m, g.finger_extents_m], **kw) / 2
        t = self.robot.table
        self._table_centre = torch.tensor([(lo + hi) / 2 for lo, hi in zip(t.lower_m, t.upper_m)], **kw)
        self._table_half = torch.tensor([(hi - lo) / 2 for lo, hi in zip(t.lower_m, t.upper_m)], **kw)

    # ------------------------------------------------------------------------------------------ sampling
    def _uniform(self, shape, lo, hi, gen) -> torch.Tensor:
        lo_t, hi_t = (torch.as_tensor(x, device=self.device, dtype=torch.float32) for x in (lo, hi))
        return lo_t + (hi_t - lo_t) * torch.rand(shape, generator=gen, device=self.device)

    def _sample_targets(self, scene: Scene, gen, candidates: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
        """Target TCP poses (E, 3), (E, 3, 3) from free space: the first of ``candidates`` draws whose ESDF
        exceeds ``target_min_esdf_m`` (else the freest draw)."""
        cfg, E = self.cfg, self.num_envs
        cand = self._uniform((E, candidates, 3), cfg.target_lower_m, cfg.target_upper_m, gen)
        sdf = scene_sdf(scene, cand)
        ok = sdf > cfg.target_min_esdf_m
        idx = torch.where(ok.any(1), ok.float().argmax(1), sdf.argmax(1))
        pos = cand[torch.arange(E, device=self.device), idx]
        rpy = self._uniform((E, 3), cfg.target_rpy_lower, cfg.target_rpy_upper, gen)
        return pos, rpy_to_matrix_t(rpy)

    def reset(self, gen: torch.Generator | None = None) -> State:
        """A fresh episode in every env: scene, tool, mode, camera jitter, start pose near home, target."""
        cfg, E, kin = self.cfg, self.num_envs, self.kin
        n = cfg.init_q_noise_rad
        q = (kin.q_home + self._uniform((E, kin.dof), -n, n, gen)).clamp(kin.q_lower, kin.q_upper)
        T = kin.link_transforms(q)
        tool_size = self._uniform((E, 3), cfg.tool_size_lower_m, cfg.tool_size_upper_m, gen)
        tool_offset = self._uniform((E, 3), cfg.tool_offset_lower_m, cfg.tool_offset_upper_m, gen)
        corners = tool_corners(T[:, -1], tool_size, tool_offset)
        centres, radii = kin.spheres(T)
        scene = clear_robot(sample_scene(cfg, E, gen, self.device), centres, radii, corners)
        target_pos, target_R = self._sample_targets(scene, gen)
        jp = cfg.camera.jitter_pos_m * torch.randn((E, 3), generator=gen, device=self.device)
        jr = cfg.camera.jitter_rot_rad * torch.randn((E, 3), generator=gen, device=self.device)
        zeros = torch.zeros(E, device=self.device)
        state = State(
            q=q, qdot=torch.zeros_like(q), q_des_1=q, q_des_2=q,
            tcp_pos=T[:, -1, :3, 3], tcp_R=T[:, -1, :3, :3],
            tool_size=tool_size, tool_offset=tool_offset,
            tool_fill=self._uniform((E,), *cfg.tool_fill, gen), tool_corners=corners,
            protective=torch.rand(E, generator=gen, device=self.device) < cfg.protective_prob,
            target_pos=target_pos, target_R=target_R, scene=scene,
            cam_pos=self.cam_pos0 + jp, cam_R=self.cam_R0 @ axis_angle_to_matrix(jr),
            t=torch.zeros(E, device=self.device, dtype=torch.long),
            depth=torch.empty(0), voxels=torch.empty(0), esdf=torch.empty(0),
            occupancy=torch.empty(0), occluded=torch.empty(0),
            costs={k: zeros for k in ("collision", "tool_violation", "ee_speed", "joint_speed")},
            rewards={k: zeros for k in ("position_tracking", "orientation_tracking", "smoothness_1", "smoothness_2")},
            done=torch.zeros(E, device=self.device, dtype=torch.bool),
        )
        return self.observe(state, T, gen)

    # ------------------------------------------------------------------------------------------ stepping
    def step(self, state: State, action: torch.Tensor, gen: torch.Generator | None = None,
             auto_reset: bool = True) -> State:
        """Apply residual joint targets ``action`` (E, dof) [rad] for one control step (1 / 50 s).

        With ``auto_reset=False`` the returned state shows the last frame of ended episodes (``done``) and the
        caller calls :meth:`reset_done` itself (the data collector does, to record terminal frames).
        """
        cfg, kin = self.cfg, self.kin
        dt = cfg.control_dt_s
        margin = self.robot.joint_limit_margin_rad
        q_des = (state.q + action).clamp(kin.q_lower + margin, kin.q_upper - margin)
        # First-order lag, exact over one step: q += (1 - exp(-dt / tau)) (q_des - q), then the speed limit.
        alpha = 1.0 - math.exp(-dt / cfg.joint_tau_s)
        dq = torch.maximum(torch.minimum(alpha * (q_des - state.q), kin.vmax * dt), -kin.vmax * dt)
        q, qdot = state.q + dq, dq / dt
        scene = move(state.scene, cfg)
        T = kin.link_transforms(q)
        tcp_pos, tcp_R = T[:, -1, :3, 3], T[:, -1, :3, :3]
        corners = tool_corners(T[:, -1], state.tool_size, state.tool_offset)
        centres, radii = kin.spheres(T)
        costs = cost_fns.cost_indicators(
            scene_sdf(scene, centres) - radii, scene_sdf(scene, corners), state.protective,
            (tcp_pos - state.tcp_pos).norm(dim=-1) / dt, qdot, kin.vmax, self.robot)
        rewards = cost_fns.reward_terms(tcp_pos, state.target_pos, tcp_R, state.target_R,
                                        q_des, state.q_des_1, state.q_des_2)
        t = state.t + 1
        done = t >= cfg.episode_steps
        new = state.replace(q=q, qdot=qdot, q_des_1=q_des, q_des_2=state.q_des_1, tcp_pos=tcp_pos, tcp_R=tcp_R,
                            tool_corners=corners, scene=scene, t=t, costs=costs, rewards=rewards, done=done)
        resample = (t % cfg.target_hold_steps == 0) & ~done
        if bool(resample.any()):
            pos, R = self._sample_targets(scene, gen)
            new = new.replace(target_pos=_where(resample, pos, new.target_pos),
                              target_R=_where(resample, R, new.target_R))
        frame = cfg.camera.period_steps == 1 or bool((t % cfg.camera.period_steps == 0).any())
        new = self.observe(new, T, gen, camera=frame)
        return self.reset_done(new, gen) if auto_reset else new

    def reset_done(self, state: State, gen: torch.Generator | None = None) -> State:
        """Start a new episode in the envs where ``state.done``; ``costs``, ``rewards`` and ``done`` are kept."""
        if not bool(state.done.any()):
            return state
        merged = _where(state.done, self.reset(gen), state)
        return merged.replace(costs=state.costs, rewards=state.rewards, done=state.done)

    # ------------------------------------------------------------------------------------------ observing
    def render_prims(self, state: State, T: torch.Tensor) -> cam.RenderPrims:
        """Primitives the camera sees, in base (E envs): table, obstacles, robot links, gripper, tool."""
        E, sc = self.num_envs, state.scene
        eye = torch.eye(3, device=self.device)
        c, s = sc.box_yaw.cos(), sc.box_yaw.sin()
        z, o = torch.zeros_like(c), torch.ones_like(c)
        R_obs = torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)
        T_tcp = T[:, -1]
        grip_c = T_tcp[:, None, :3, 3] + self._grip_centre @ T_tcp[:, :3, :3].transpose(1, 2)
        box_centre = torch.cat([self._table_centre.expand(E, 1, 3), sc.box_centre, grip_c], 1)
        box_R = torch.cat([eye.expand(E, 1, 3, 3), R_obs, T_tcp[:, None, :3, :3].expand(E, 3, 3, 3)], 1)
        box_half = torch.cat([self._table_half.expand(E, 1, 3), sc.box_half, self._grip_half.expand(E, 3, 3)], 1)
        T_cyl = T[:, self._cyl_link] @ self._cyl_T
        T_cap = T[:, self._cap_link] @ self._cap_T
        C = sc.cyl_centre.shape[1]
        tool_c, tool_R = tool_box_pose(T_tcp, state.tool_offset)
        return cam.RenderPrims(
            box_centre, box_R, box_half,
            torch.cat([T_cyl[..., :3, 3], sc.cyl_centre], 1),
            torch.cat([T_cyl[..., :3, :3], eye.expand(E, C, 3, 3)], 1),
            torch.cat([self._cyl_radius.expand(E, -1), sc.cyl_radius], 1),
            torch.cat([self._cyl_half.expand(E, -1), sc.cyl_half_h], 1),
            T_cap[..., :3, 3], T_cap[..., :3, :3], self._cap_radius.expand(E, -1), self._cap_half.expand(E, -1),
            tool_c.unsqueeze(1), tool_R.unsqueeze(1), (state.tool_size / 2).unsqueeze(1), state.tool_fill,
        )

    def observe(self, state: State, T: torch.Tensor | None = None, gen: torch.Generator | None = None,
                camera: bool = True) -> State:
        """Render the camera and compute the grid labels for ``state`` (``T``: its link transforms, if known).
        With ``camera=False`` (between frames, ``camera.period_steps``) only the labels are recomputed and the
        last frame's depth, voxels and occlusion are kept."""
        if T is None:
            T = self.kin.link_transforms(state.q)
        cfg, cc = self.cfg, self.cfg.camera
        esdf = lab.esdf_grid(state.scene, self.centres, self.dims)
        if not self.render or not camera:
            return state.replace(esdf=esdf, occupancy=lab.occupancy(esdf, cfg.voxel_m))
        prims = self.render_prims(state, T)
        clean = torch.cat([
            cam.cast(state.cam_pos[sl], state.cam_R[sl], self.rays, prims.chunk(sl), gen)
            for sl in (slice(i, i + cc.env_chunk) for i in range(0, self.num_envs, cc.env_chunk))
        ])
        depth = cam.sensor_effects(clean, self.camera, cc.noise_k, cc.dropout, cc.depth_quantum_m, gen)
        E = self.num_envs
        # The point cloud is built with the calibrated (nominal) pose, as on the real system.
        voxels = cam.voxelize(depth, self.cam_pos0.expand(E, 3), self.cam_R0.expand(E, 3, 3), self.rays,
                              cfg.workspace_lower_m, cfg.voxel_m, self.dims)
        occl = lab.occluded(clean, state.cam_pos, state.cam_R, self.centres, self.camera, cc.stride, cfg.voxel_m,
                            self.dims)
        return state.replace(depth=depth, voxels=voxels, esdf=esdf, occupancy=lab.occupancy(esdf, cfg.voxel_m),
                             occluded=occl)
