"""The batched simulator's functional API: ``state = sim.reset(gen)``, ``state = sim.step(state, action, gen)``.

:class:`BatchedSim` holds only constants (robot tensors, rays, config); everything that changes lives in the
immutable :class:`State`. Randomness comes from the ``torch.Generator`` passed in (or torch's global one).

It models the deployed system (train-deploy parity, docs/training_sim.md): the action is the residual joint
target of Section III-C-2, ``q_req = q + a`` (rad); it passes the deployed safety filter against the previous
safe command (``safety.py``), waits 0-2 ticks (the episode's action delay), and drives MuJoCo's joint physics
(``dynamics.py``, randomized per episode), at 50 Hz. Each env runs its own episodes: finished envs are reset
inside ``step`` one by one (only they are re-rendered; the returned state then shows the new episode, while
``costs``/``rewards``/``done`` describe the transition that ended the old one), and the first reset starts
every env at a random point of its episode so that they never reset in lockstep. The camera renders every
``camera.period_steps`` ticks on one clock for all envs (16.7 Hz at period 3: the deployed camera's rate).
Shapes: E = num_envs, dof = 6, grid (X, Y, Z).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from cobotguard.geometry import make_T, rpy_to_matrix
from cobotguard.robot.table import INDY7, RobotTable

from . import camera as cam
from . import costs as cost_fns
from . import labels as lab
from .config import TaskConfig
from .dynamics import ArmDynamics, DynamicsParams
from .kinematics import TorchKinematics, axis_angle_to_matrix, rpy_to_matrix_t, tool_box_pose, tool_corners
from .safety import BatchedSafetyFilter
from .scene import Scene, add_crossing, clear_robot, move, sample_scene, scene_sdf


@dataclass(frozen=True)
class State:
    """Everything that changes, batched over E envs (a frozen value; ``step`` returns a new one).

    q, qdot (E, dof) [rad, rad/s]; q_des_1, q_des_2 (E, dof): the safe joint commands of the last two steps;
    q_hist (E, 3, dof): measured joints of the last 3 steps, newest first; cmd_hist (E, D + 2, dof): safe commands,
    newest first (the arm acts on ``cmd_hist[delay]``); dyn: the episode's physics (mass scale, gains, delay);
    target_vel (E, 3) [m/s]: the moving target's velocity (0 when static); clock (), a CPU tensor: steps since reset;
    tcp_pos (E, 3), tcp_R (E, 3, 3): T_base_tcp; tool_size, tool_offset (E, 3) [m, TCP frame]; tool_fill (E,);
    tool_corners (E, 8, 3) [base]; protective (E,) bool (else Engage); target_pos (E, 3), target_R (E, 3, 3);
    scene: obstacles; cam_pos (E, 3), cam_R (E, 3, 3): the true (jittered) camera pose; cam_noise: the episode's
    depth sensor model (``camera.SensorNoise``, (E,) each); t (E,) step in episode;
    depth (E, H', W') measured depth [m] (0 = no return); voxels (E, X, Y, Z) uint8 observed point cloud (the
    last frame delivered); voxels_next: a frame rendered and not yet delivered (``camera.latency_steps`` > 0);
    esdf (E, X, Y, Z) [m], occupancy (E, X, Y, Z) bool, occluded (E, X, Y, Z) bool: labels;
    costs / rewards: dicts of (E,) float (Table I, rewards unscaled); done (E,) bool.
    Costs are evaluated on the state after the step (the speeds over the step), so they belong to this frame.
    With ``render=False`` the camera fields (depth, voxels, occluded) are empty placeholders.
    """

    q: torch.Tensor
    qdot: torch.Tensor
    q_des_1: torch.Tensor
    q_des_2: torch.Tensor
    q_hist: torch.Tensor
    cmd_hist: torch.Tensor
    dyn: DynamicsParams
    tcp_pos: torch.Tensor
    tcp_R: torch.Tensor
    tool_size: torch.Tensor
    tool_offset: torch.Tensor
    tool_fill: torch.Tensor
    tool_corners: torch.Tensor
    protective: torch.Tensor
    target_pos: torch.Tensor
    target_R: torch.Tensor
    target_vel: torch.Tensor
    scene: Scene
    cam_pos: torch.Tensor
    cam_R: torch.Tensor
    cam_noise: cam.SensorNoise
    t: torch.Tensor
    depth: torch.Tensor
    voxels: torch.Tensor
    voxels_next: torch.Tensor
    esdf: torch.Tensor
    occupancy: torch.Tensor
    occluded: torch.Tensor
    costs: dict[str, torch.Tensor]
    rewards: dict[str, torch.Tensor]
    done: torch.Tensor
    clock: torch.Tensor

    def replace(self, **kw) -> State:
        return dataclasses.replace(self, **kw)


_MOVED = ("box_centre", "box_vel", "cyl_centre", "cyl_vel")  # the scene fields a tick changes (scene.move)
_COST_KEYS = ("collision", "tool_violation", "ee_speed", "joint_speed")
_REWARD_KEYS = ("position_tracking", "position_fine", "orientation_tracking", "smoothness_1", "smoothness_2")
_COMPILE: dict = {"arm": False, "backend": "inductor", "fullgraph": False}


def use_compiled(camera: bool = True, arm: bool = True, backend: str = "inductor", fullgraph: bool = False) -> None:
    """Hand the simulator's hot paths to ``torch.compile`` (for GPUs, where the step is launch-bound: it fuses
    thousands of small kernels): the camera's ray tests (``camera.use_compiled``) and, in every
    :class:`BatchedSim` built after this call, the tick's fixed-shape part (:meth:`BatchedSim._arm_tick`).
    The compiled paths compute what the eager ones do (``tests/test_train_compile.py``)."""
    cam.use_compiled(camera)
    _COMPILE.update(arm=arm, backend=backend, fullgraph=fullgraph)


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


def _put(full, idx: torch.Tensor, sub, E: int):
    """``full`` (E envs) with the envs ``idx`` replaced by ``sub`` (len(idx) envs), over the State's tree."""
    if isinstance(full, torch.Tensor):
        if full.dim() == 0 or full.shape[0] != E or sub.dim() == 0 or sub.shape[0] != idx.shape[0]:
            return full  # scalars and placeholders of unrendered observations
        return full.index_copy(0, idx, sub.to(full.dtype))
    if isinstance(full, dict):
        return {k: _put(full[k], idx, sub[k], E) for k in full}
    if isinstance(full, State):
        return State(*(_put(getattr(full, f.name), idx, getattr(sub, f.name), E) for f in dataclasses.fields(State)))
    return type(full)(*(_put(x, idx, y, E) for x, y in zip(full, sub)))


def _rows(full, start: int, stop: int, E: int):
    """Envs ``start:stop`` of ``full`` (E envs), over the State's tree (scalars and placeholders kept)."""
    if isinstance(full, torch.Tensor):
        return full if full.dim() == 0 or full.shape[0] != E else full[start:stop]
    if isinstance(full, dict):
        return {k: _rows(v, start, stop, E) for k, v in full.items()}
    if isinstance(full, State):
        return State(*(_rows(getattr(full, f.name), start, stop, E) for f in dataclasses.fields(State)))
    return type(full)(*(_rows(x, start, stop, E) for x in full))


class BatchedSim:
    """Constants of E parallel envs of one :class:`TaskConfig` on one device."""

    def __init__(self, cfg: TaskConfig, num_envs: int, device: str | torch.device = "cpu",
                 robot: RobotTable = INDY7, render: bool = True, labels: bool = True, reset_pool: int | None = None):
        """``render=False``: no camera (depth, voxels stay empty); ``labels=False``: no grid labels (esdf,
        occupancy, occluded stay empty; the costs never read them): a policy's rollouts and the evaluator need
        neither, only the perception trainer and the data collector do.

        ``reset_pool``: :meth:`reset_done` takes its new episodes from a pool of this many, drawn (and rendered)
        together ahead of time, instead of drawing the few that end each tick on their own: a fresh episode does
        not depend on when it is drawn (nothing has moved yet), and one draw of a few hundred costs about what
        one of a few costs in kernel launches (~1 300 operators). The pool is the one thing a sim holds that
        changes. None: on CUDA ``32 num_envs / episode_steps`` (16 .. num_envs), ticks' worth of resets; on the
        CPU 0 (no pool), where the work, not the launches, costs."""
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.cfg, self.num_envs, self.robot, self.render = cfg, num_envs, robot, render
        self.labels = labels
        self.device = torch.device(device)
        self.kin = TorchKinematics(robot, self.device)
        self.safety = BatchedSafetyFilter(self.kin, cfg.control_dt_s)
        self.dynamics = ArmDynamics(self.kin, cfg.dynamics)
        self.camera = robot.camera
        ws = None if cfg.camera.cull_margin_m is None else (cfg.workspace_lower_m, cfg.workspace_upper_m)
        self.rays = cam.make_rays(self.camera, cfg.camera.stride, self.device, ws, cfg.camera.cull_margin_m or 0.0)
        self.cam_pos0, self.cam_R0 = cam.nominal_pose(self.camera, self.device)
        self.centres = lab.voxel_centres(cfg, self.device)
        self.dims = cfg.grid_dims
        lower, upper = robot.tool_range.box_limits_m(robot.gripper)
        self._tool_lower = torch.tensor(lower, device=self.device, dtype=torch.float32)  # (3, 2): per axis min, max
        self._tool_upper = torch.tensor(upper, device=self.device, dtype=torch.float32)
        self._build_render_constants()
        if reset_pool is None:
            auto = min(num_envs, max(16, -(-32 * num_envs // cfg.episode_steps)))
            reset_pool = auto if self.device.type == "cuda" else 0
        if reset_pool < 0:
            raise ValueError(f"reset_pool must be >= 0, got {reset_pool}")
        self.reset_pool = reset_pool
        self.sample_targets_every_tick = self.device.type == "cuda"
        """draw the next targets of every env each tick, kept where one is due, instead of asking the device
        whether one is due (a read-back that stalls a GPU's queue; at thousands of envs some env is due on
        nearly every tick anyway, and the draw is for all envs either way)"""
        self._pool: State | None = None
        self._pool_next = 0
        self._arm = (torch.compile(self._arm_tick, dynamic=False, backend=_COMPILE["backend"],
                                   fullgraph=_COMPILE["fullgraph"]) if _COMPILE["arm"] else self._arm_tick)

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

    def _sample_tool(self, n: int, gen) -> tuple[torch.Tensor, torch.Tensor]:
        """Tool boxes (n, 3) size and offset [m, TCP frame] from the robot table's tool range: each contains
        the gripper, its lower and upper corner drawn uniformly in their allowed intervals."""
        lo = self._uniform((n, 3), self._tool_lower[:, 0], self._tool_lower[:, 1], gen)
        hi = self._uniform((n, 3), self._tool_upper[:, 0], self._tool_upper[:, 1], gen)
        return hi - lo, (hi + lo) / 2

    def _sample_targets(self, scene: Scene, tool_size: torch.Tensor, tool_offset: torch.Tensor, gen,
                        candidates: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
        """Target TCP poses (n, 3), (n, 3, 3) from free space: the first of ``candidates`` draws whose ESDF exceeds
        ``target_min_esdf_m`` at the TCP and at the 8 corners of the tool box there (else the freest draw)."""
        cfg = self.cfg
        n = tool_size.shape[0]
        cand = self._uniform((n, candidates, 3), cfg.target_lower_m, cfg.target_upper_m, gen)
        R = rpy_to_matrix_t(self._uniform((n, candidates, 3), cfg.target_rpy_lower, cfg.target_rpy_upper, gen))
        T = torch.eye(4, device=self.device).repeat(n * candidates, 1, 1)
        T[:, :3, :3], T[:, :3, 3] = R.reshape(-1, 3, 3), cand.reshape(-1, 3)
        corners = tool_corners(T, tool_size.repeat_interleave(candidates, 0),
                               tool_offset.repeat_interleave(candidates, 0))
        pts = torch.cat([cand.reshape(-1, 1, 3), corners], 1).reshape(n, candidates * 9, 3)
        sdf = scene_sdf(scene, pts).reshape(n, candidates, 9).min(-1).values
        ok = sdf > cfg.target_min_esdf_m
        idx = torch.where(ok.any(1), ok.float().argmax(1), sdf.argmax(1))
        ar = torch.arange(n, device=self.device)
        return cand[ar, idx], R[ar, idx]

    def _sample_target_vel(self, n: int, gen) -> torch.Tensor:
        """Velocities (n, 3) [m/s] of moving targets (a random horizontal direction), 0 for static ones."""
        heading = self._uniform((n,), 0.0, 2 * torch.pi, gen)
        moving = torch.rand(n, generator=gen, device=self.device) < self.cfg.moving_target_prob
        v = torch.stack([heading.cos(), heading.sin(), torch.zeros_like(heading)], -1)
        return v * (self.cfg.target_speed_m_s * moving.float())[:, None]

    def reset(self, gen: torch.Generator | None = None) -> State:
        """A fresh episode in every env, each started at a random step of it (envs then reset one by one)."""
        state = self._fresh(self.num_envs, gen)
        t0 = torch.randint(0, self.cfg.episode_steps, (self.num_envs,), generator=gen, device=self.device)
        return state.replace(t=t0)

    def reset_aligned(self, gen: torch.Generator | None = None) -> State:
        """A fresh episode in every env, all starting at step 0 together (evaluation protocols)."""
        return self._fresh(self.num_envs, gen)

    def _fresh(self, n: int, gen: torch.Generator | None) -> State:
        """n new episodes, rendered: scene, tool, mode, physics, camera jitter, start pose near home, target."""
        cfg, kin = self.cfg, self.kin
        noise = cfg.init_q_noise_rad
        q = (kin.q_home + self._uniform((n, kin.dof), -noise, noise, gen)).clamp(kin.q_lower, kin.q_upper)
        T = kin.link_transforms(q)
        tool_size, tool_offset = self._sample_tool(n, gen)
        corners = tool_corners(T[:, -1], tool_size, tool_offset)
        centres, radii = kin.spheres(T)
        scene = sample_scene(cfg, n, gen, self.device)
        target_pos, target_R = self._sample_targets(scene, tool_size, tool_offset, gen)
        scene = add_crossing(scene, cfg, target_pos, gen)
        scene = clear_robot(scene, centres, radii, corners)
        jp = cfg.camera.jitter_pos_m * torch.randn((n, 3), generator=gen, device=self.device)
        jr = cfg.camera.jitter_rot_rad * torch.randn((n, 3), generator=gen, device=self.device)
        zeros = torch.zeros(n, device=self.device)
        hist = self.cfg.dynamics.max_delay_ticks + 2
        state = State(
            q=q, qdot=torch.zeros_like(q), q_des_1=q.clone(), q_des_2=q.clone(),  # no aliases: compile guards on them
            q_hist=q.unsqueeze(1).repeat(1, 3, 1), cmd_hist=q.unsqueeze(1).repeat(1, hist, 1),
            dyn=self.dynamics.sample_params(n, gen),
            tcp_pos=T[:, -1, :3, 3].contiguous(), tcp_R=T[:, -1, :3, :3].contiguous(),  # as a tick returns them
            tool_size=tool_size, tool_offset=tool_offset,
            tool_fill=self._uniform((n,), *cfg.tool_fill, gen), tool_corners=corners,
            protective=torch.rand(n, generator=gen, device=self.device) < cfg.protective_prob,
            target_pos=target_pos, target_R=target_R, target_vel=self._sample_target_vel(n, gen), scene=scene,
            cam_pos=self.cam_pos0 + jp, cam_R=self.cam_R0 @ axis_angle_to_matrix(jr),
            t=torch.zeros(n, device=self.device, dtype=torch.long),
            depth=torch.empty(0), voxels=torch.empty(0), voxels_next=torch.empty(0), esdf=torch.empty(0),
            occupancy=torch.empty(0), occluded=torch.empty(0),
            costs={k: zeros for k in _COST_KEYS}, rewards={k: zeros for k in _REWARD_KEYS},
            done=torch.zeros(n, device=self.device, dtype=torch.bool),
            clock=torch.zeros((), dtype=torch.long),  # on the CPU: read every tick, never a device sync
            cam_noise=cam.sample_noise(cfg.camera, n, gen, self.device),
        )
        return self.observe(state, T, gen)

    # ------------------------------------------------------------------------------------------ stepping
    def step(self, state: State, action: torch.Tensor, gen: torch.Generator | None = None,
             auto_reset: bool = True) -> State:
        """Apply residual joint targets ``action`` (E, dof) [rad] for one control step (1 / 50 s).

        With ``auto_reset=False`` the returned state shows the last frame of ended episodes (``done``) and the
        caller calls :meth:`reset_done` itself (the data collector does, to record terminal frames).
        """
        cfg = self.cfg
        E = state.q.shape[0]
        (q_des, cmd_hist, q, qdot, moved, T, tcp_pos, tcp_R, corners, costs, rewards, target_pos,
         target_vel) = self._arm(state, action)
        scene = state.scene._replace(**dict(zip(_MOVED, moved)))
        costs, rewards = dict(zip(_COST_KEYS, costs)), dict(zip(_REWARD_KEYS, rewards))
        t = state.t + 1
        done = t >= cfg.episode_steps
        new = state.replace(q=q, qdot=qdot, q_des_1=q_des, q_des_2=state.q_des_1,
                            q_hist=torch.cat([q.unsqueeze(1), state.q_hist[:, :-1]], 1), cmd_hist=cmd_hist,
                            tcp_pos=tcp_pos, tcp_R=tcp_R, tool_corners=corners, scene=scene, t=t, costs=costs,
                            rewards=rewards, done=done, target_pos=target_pos, target_vel=target_vel,
                            clock=state.clock + 1)
        resample = (t % cfg.target_hold_steps == 0) & ~done
        if self.sample_targets_every_tick or bool(resample.any()):
            pos, R = self._sample_targets(scene, state.tool_size, state.tool_offset, gen)
            vel = self._sample_target_vel(E, gen)
            new = new.replace(target_pos=_where(resample, pos, new.target_pos),
                              target_R=_where(resample, R, new.target_R),
                              target_vel=_where(resample, vel, new.target_vel))
        cc = cfg.camera
        phase = int(new.clock) % cc.period_steps
        new = self.observe(new, T, gen, camera=cc.period_steps == 1 or phase == 0, deliver=cc.latency_steps == 0)
        if cc.latency_steps and phase == cc.latency_steps and new.voxels_next.numel():
            new = new.replace(voxels=new.voxels_next)  # the frame rendered latency_steps ago arrives
        return self.reset_done(new, gen) if auto_reset else new

    def _arm_tick(self, state: State, action: torch.Tensor):
        """The tick's fixed-shape part, a pure function of the state and the action (what :func:`use_compiled`
        hands to ``torch.compile``): the deployed chain (safety filter against the previous safe command, the
        episode's action delay, the joint physics), the obstacles' and the target's motion, the new link frames,
        the Table I costs and reward terms."""
        cfg, kin = self.cfg, self.kin
        dt = cfg.control_dt_s
        E = state.q.shape[0]
        q_des, _ = self.safety(state.q_des_1, state.q + action)
        cmd_hist = torch.cat([q_des.unsqueeze(1), state.cmd_hist[:, :-1]], 1)
        ar = torch.arange(E, device=self.device)
        applied, applied_prev = cmd_hist[ar, state.dyn.delay], cmd_hist[ar, state.dyn.delay + 1]
        q, qdot = self.dynamics.step(state.q, state.qdot, applied, applied_prev, state.dyn, dt)
        scene = move(state.scene, cfg)
        T = kin.link_transforms(q)
        tcp_pos, tcp_R = T[:, -1, :3, 3].contiguous(), T[:, -1, :3, :3].contiguous()  # the strides of a reset's
        corners = tool_corners(T[:, -1], state.tool_size, state.tool_offset)
        centres, radii = kin.spheres(T)
        costs = cost_fns.cost_indicators(
            scene_sdf(scene, centres) - radii, scene_sdf(scene, corners),
            cost_fns.gripper_clearance(scene, T[:, -1], self._grip_centre, self._grip_half), state.protective,
            (tcp_pos - state.tcp_pos).norm(dim=-1) / dt, qdot, kin.vmax, self.robot)
        rewards = cost_fns.reward_terms(tcp_pos, state.target_pos, tcp_R, state.target_R,
                                        q_des, state.q_des_1, state.q_des_2,
                                        fine_std_m=cfg.rewards.position_fine_std_m)
        target_pos, target_vel = self._move_target(state.target_pos, state.target_vel)
        # plain tensors out (no NamedTuple, no dict): what every torch.compile version hands back faithfully
        return (q_des, cmd_hist, q, qdot, tuple(getattr(scene, k) for k in _MOVED), T, tcp_pos, tcp_R, corners,
                tuple(costs[k] for k in _COST_KEYS), tuple(rewards[k] for k in _REWARD_KEYS), target_pos,
                target_vel)

    def _move_target(self, pos: torch.Tensor, vel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Moving targets advance one step and bounce off the target box."""
        lo = torch.tensor(self.cfg.target_lower_m, device=self.device)
        hi = torch.tensor(self.cfg.target_upper_m, device=self.device)
        pos = pos + vel * self.cfg.control_dt_s
        out = ((pos < lo) & (vel < 0)) | ((pos > hi) & (vel > 0))
        return pos.clamp(lo, hi), torch.where(out, -vel, vel)

    def reset_done(self, state: State, gen: torch.Generator | None = None) -> State:
        """New episodes in the envs where ``state.done`` (only they are sampled and rendered); ``costs``,
        ``rewards`` and ``done`` of the ended transition are kept."""
        idx = state.done.nonzero().squeeze(-1)  # the one read-back of a tick that resets must make: how many
        if idx.numel() == 0:
            return state
        fresh = self._take_fresh(idx.shape[0], gen)
        merged = _put(state, idx, fresh, state.q.shape[0])
        return merged.replace(costs=state.costs, rewards=state.rewards, done=state.done, clock=state.clock)

    def _take_fresh(self, n: int, gen: torch.Generator | None) -> State:
        """n new episodes: the pool's next n (refilled when it runs out), or drawn now without a pool."""
        P = self.reset_pool
        if n > P:
            return self._fresh(n, gen)
        if self._pool is None or self._pool_next + n > P:
            self._pool, self._pool_next = self._fresh(P, gen), 0
        i = self._pool_next
        self._pool_next += n
        return _rows(self._pool, i, i + n, P)

    # ------------------------------------------------------------------------------------------ observing
    def render_prims(self, state: State, T: torch.Tensor) -> cam.RenderPrims:
        """Primitives the camera sees, in base (E envs): table, obstacles, robot links, gripper, tool."""
        E, sc = state.q.shape[0], state.scene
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
                camera: bool = True, deliver: bool = True) -> State:
        """Render the camera and compute the grid labels for ``state`` (``T``: its link transforms, if known).
        With ``camera=False`` (between frames, ``camera.period_steps``) only the labels are recomputed and the
        last frame's depth, voxels and occlusion are kept. ``deliver=False`` (``camera.latency_steps``): the new
        frame's voxels wait in ``voxels_next`` and ``voxels`` keeps the last delivered frame (:meth:`step`
        delivers it ``latency_steps`` later); a new episode's first frame is delivered at once."""
        if T is None:
            T = self.kin.link_transforms(state.q)
        cfg, cc = self.cfg, self.cfg.camera
        if self.labels:
            esdf = lab.esdf_grid(state.scene, self.centres, self.dims)
            grid = dict(esdf=esdf, occupancy=lab.occupancy(esdf, cfg.voxel_m))
        else:
            grid = {}
        if not self.render or not camera:
            return state.replace(**grid)
        prims = self.render_prims(state, T)
        subset = state.q.shape[0] != self.num_envs  # resetting envs or a reset pool: sizes vary, cast eagerly,
        chunk = min(cc.env_chunk, 64) if subset else cc.env_chunk  # in chunks whose temporaries stay small
        clean = torch.cat([
            cam.cast(state.cam_pos[sl], state.cam_R[sl], self.rays, prims.chunk(sl), gen, eager=subset)
            for sl in (slice(i, i + chunk) for i in range(0, state.q.shape[0], chunk))
        ])
        depth = cam.sensor_effects(clean, self.camera, state.cam_noise, cc.depth_quantum_m, gen)
        E = state.q.shape[0]
        # The point cloud is built with the calibrated (nominal) pose, as on the real system.
        voxels = cam.voxelize(depth, self.cam_pos0.expand(E, 3), self.cam_R0.expand(E, 3, 3), self.rays,
                              cfg.workspace_lower_m, cfg.voxel_m, self.dims)
        if self.labels:
            grid["occluded"] = lab.occluded(clean, state.cam_pos, state.cam_R, self.centres, self.camera, cc.stride,
                                            cfg.voxel_m, self.dims)
        if not cc.latency_steps:
            return state.replace(depth=depth, voxels=voxels, **grid)
        if not deliver:
            return state.replace(depth=depth, voxels_next=voxels, **grid)
        return state.replace(depth=depth, voxels=voxels, voxels_next=voxels, **grid)
