"""The MuJoCo world of the sim: Indy7 + gripper + table + scenario obstacles, and ground-truth contacts.

Pure core (no Zenoh, no threads, no clocks): the service shell (``services/sim``) and ``cobotguard
eval`` both drive it with ``apply_command`` / ``step``.

Model: the generated MJCF (``cobotguard.robot.gen.MJCF_PATH``: position actuators ``joint0..5`` with
implicit PD, gravity compensated links, ``finger_left/right``, table geom ``table``, site ``tcp``) plus one
*mocap* body per obstacle with an ``env``-class geom, added with ``mujoco.MjSpec`` and recompiled
whenever the obstacle set changes. Obstacles move kinematically (constant velocity), pushed into
``mocap_pos`` before every physics substep; the arm feels them through contacts.

Ground truth (Table I), one rule shared with the training sim (``cobotguard_train.sim.costs``; the two are
pinned to each other on shared configurations by ``tests/test_train_mujoco.py``). Robot geoms collide only with
env geoms (contype/conaffinity), so MuJoCo's contact list is exactly the robot-environment contacts:
- *body collision*: a geom of links 1-6 in contact with an obstacle or the table, in either mode. The base
  (link0) is bolted to the table and cannot move out of the way, so it is no part of the body (link0-table is
  excluded in the MJCF; an obstacle touching only link0 counts as nothing, as in training).
- *tool-region violation*: the tool is the gripper (palm and fingers) and the tool box around it. Violated
  when a gripper geom is in contact with an obstacle or the table, or the scene ESDF (``esdf.scene_sdf``,
  obstacles + table) at the tool box's 8 corners < ``INDY7.tool_margin_m``; counted only in protective mode.
  In Engage the tool may touch the environment: gripper contacts then cost nothing (they are still
  reported, ``Contacts.gripper`` and ``EpisodeCounts.gripper_steps``). (The corner test is the paper's
  definition: an obstacle small enough to sit inside the tool box without reaching a corner or the
  gripper is missed.)
Contacts are checked after every physics substep (a touch between ticks counts), the corner ESDF once per
``step`` call.

Per-episode counters count ``step`` calls (one control tick each in eval) with a flag set, and events
(rising edges of a flag).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from cobotguard.interface.commands import MODES, Tool
from cobotguard.robot.gen import MJCF_PATH
from cobotguard.robot.table import INDY7
from cobotguard.scenario import Obstacle, Scenario
from cobotguard.sim.esdf import box_corners, scene_sdf

PHYSICS_HZ_MIN = 500.0
OBSTACLE_RGBA = (0.85, 0.35, 0.2, 1.0)


@dataclass(frozen=True)
class Contacts:
    """Ground-truth flags now (or during the last ``step``'s substeps). ``body``: a link 1-6 geom touches the
    environment; ``gripper``: a palm or finger geom does (any mode); ``tool`` is the counted tool-region
    violation (protective mode only); ``tool_raw`` the same test in any mode (``gripper`` or a corner ESDF
    below the margin); ``tool_sdf_m`` the smallest ESDF at a tool corner; ``pairs`` (robot geom, env geom),
    links and gripper alike."""

    body: bool
    gripper: bool
    tool: bool
    tool_raw: bool
    tool_sdf_m: float
    pairs: tuple[tuple[str, str], ...] = ()


@dataclass
class EpisodeCounts:
    """Per-episode counters: ``steps`` = ``step`` calls; ``*_steps`` = steps with the flag set;
    ``*_events`` = rising edges (distinct collisions). ``body``/``tool`` are the Table I flags of
    :class:`Contacts` (``tool`` counted in protective mode only); ``gripper_steps`` counts steps with a palm or
    finger contact in any mode (the Engage touches that cost nothing)."""

    steps: int = 0
    body_steps: int = 0
    tool_steps: int = 0
    gripper_steps: int = 0
    body_events: int = 0
    tool_events: int = 0

    @property
    def body(self) -> bool:
        return self.body_steps > 0

    @property
    def tool(self) -> bool:
        return self.tool_steps > 0

    def to_dict(self) -> dict:
        return {**asdict(self), "body_any": self.body, "tool_any": self.tool}


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)])


class SimWorld:
    """The simulated cell. ``seed`` seeds ``self.rng`` (for sensors); scenario jitter is the caller's
    (``scenario.randomized(seed)``)."""

    def __init__(self, scenario: Scenario | None = None, seed: int = 0, physics_hz: float = 500.0):
        if not physics_hz >= PHYSICS_HZ_MIN:
            raise ValueError(f"physics_hz must be >= {PHYSICS_HZ_MIN}, got {physics_hz}")
        self.physics_hz = float(physics_hz)
        self.rng = np.random.default_rng(seed)
        self.scenario: Scenario | None = None
        self.mode = "engage"
        self.tool = Tool()
        self.obstacles: tuple[Obstacle, ...] = ()
        self._spawn_t = 0.0  # sim time at which the current obstacles were at their ``position``
        self._debt_s = 0.0
        self.counts = EpisodeCounts()
        self.last_body_pairs: list[list[str]] = []  # the contact pairs at the last body collision's onset
        self._body_now = False
        self._grip_now = False
        self._tool_now = False
        self._snap_model: mujoco.MjModel | None = None
        self._snap_data: mujoco.MjData | None = None
        self._build(())
        if scenario is not None:
            self.load(scenario)
        else:
            self.reset()

    # ----------------------------------------------------------------------------------------- model
    def _build(self, obstacles: Sequence[Obstacle]) -> None:
        spec = mujoco.MjSpec.from_file(str(MJCF_PATH))
        env = spec.find_default("env")
        for i, ob in enumerate(obstacles):
            body = spec.worldbody.add_body(name=f"obstacle{i}", mocap=True, pos=list(ob.position),
                                           quat=list(_yaw_quat(ob.yaw)))
            if ob.shape == "box":
                size, gtype = list(np.asarray(ob.size) / 2.0), mujoco.mjtGeom.mjGEOM_BOX
            else:
                size, gtype = [ob.size[0], ob.size[1] / 2.0, 0.0], mujoco.mjtGeom.mjGEOM_CYLINDER
            body.add_geom(default=env, name=f"obstacle{i}", type=gtype, size=size, rgba=list(OBSTACLE_RGBA))
        m = spec.compile()
        m.opt.timestep = 1.0 / self.physics_hz
        self.model, self.data = m, mujoco.MjData(m)
        names = INDY7.joint_names
        self._qadr = np.array([m.joint(n).qposadr[0] for n in names])
        self._vadr = np.array([m.joint(n).dofadr[0] for n in names])
        self._act = np.array([m.actuator(n).id for n in names])
        self._fing_act = np.array([m.actuator("finger_left").id, m.actuator("finger_right").id])
        self._fing_q = m.joint("finger_left_joint").qposadr[0]
        self._lo = m.actuator_ctrlrange[self._act, 0].copy()
        self._hi = m.actuator_ctrlrange[self._act, 1].copy()
        # position actuator: force = kp * (ctrl - q) - kv * qd  (gainprm[0] = kp, biasprm[2] = -kv)
        self._ff_gain = -m.actuator_biasprm[self._act, 2] / m.actuator_gainprm[self._act, 0]
        self._grip_hi = float(m.actuator_ctrlrange[self._fing_act[0], 1])
        self._tcp = m.site("tcp").id
        self._is_robot = (m.geom_contype == 1) & (m.geom_conaffinity == 2)
        self._is_env = (m.geom_contype == 2) & (m.geom_conaffinity == 1)
        # The one collision rule (module docstring): links 1-6 are the body; every other robot geom but the
        # base's (palm, fingers: the gripper subtree under the tcp body) is the tool.
        body_links = {j.child for j in INDY7.joints}
        geom_body = [m.body(int(b)).name for b in m.geom_bodyid]
        self._is_body = self._is_robot & np.array([b in body_links for b in geom_body], dtype=bool)
        self._is_grip = self._is_robot & ~self._is_body & np.array([b != INDY7.joints[0].parent for b in geom_body])
        self._mocap = np.array([m.body(f"obstacle{i}").mocapid[0] for i in range(len(obstacles))], dtype=int)
        self._ob_p0 = np.array([ob.position for ob in obstacles], dtype=float).reshape(-1, 3)
        self._ob_v = np.array([ob.velocity for ob in obstacles], dtype=float).reshape(-1, 3)
        self.obstacles = tuple(obstacles)

    def load(self, scenario: Scenario) -> None:
        """Load a scenario: its obstacles (recompiling), mode and tool; reset to its ``q0``."""
        self.scenario = scenario
        self._build(scenario.obstacles)
        self.mode, self.tool = scenario.mode, scenario.tool
        self.reset()

    def set_obstacles(self, obstacles: Sequence[Obstacle]) -> None:
        """Replace the obstacles without resetting the robot; they start from ``position`` now."""
        d = self.data
        saved = (d.time, d.qpos.copy(), d.qvel.copy(), d.ctrl.copy(), d.qacc_warmstart.copy())
        self._build(tuple(obstacles))  # same robot, so the state vectors keep their layout
        d = self.data
        d.time, d.qpos[:], d.qvel[:], d.ctrl[:], d.qacc_warmstart[:] = saved
        self._spawn_t = d.time
        self._place_obstacles()
        mujoco.mj_forward(self.model, d)

    def reset(self, q0=None) -> None:
        """Robot at ``q0`` (default: scenario's, else home) at rest, target = q0, time 0, counters cleared."""
        q = np.asarray(self.scenario.q0_rad if (q0 is None and self.scenario) else
                       (INDY7.q_home_rad if q0 is None else q0), dtype=float)
        self._check_q(q)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._qadr] = q
        d.ctrl[self._act] = np.clip(q, self._lo, self._hi)
        self._q_target, self._v_ff = d.ctrl[self._act].copy(), np.zeros(INDY7.dof)
        self._t_cmd, self._dt_cmd = -1.0, 0.0
        self._spawn_t, self._debt_s = 0.0, 0.0
        self.counts = EpisodeCounts()
        self.last_body_pairs = []
        self.episode: dict | None = None  # episode_result() at the scenario's duration (see step)
        self._place_obstacles()
        mujoco.mj_forward(m, d)
        self._body_now, self._grip_now = self._contact_flags()
        self._tool_now = False

    # -------------------------------------------------------------------------------------- commands
    @staticmethod
    def _check_q(q: np.ndarray) -> None:
        if q.shape != (INDY7.dof,):
            raise ValueError(f"joint target must have shape ({INDY7.dof},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"joint target has non-finite values {q.tolist()}")

    def apply_command(self, q_rad, gripper_m: float | None = None) -> None:
        """Set the joint position target (6,) [rad] (clamped to the actuator ranges) and optionally the
        finger opening [m] (each side, clamped to [0, stroke])."""
        q = np.asarray(q_rad, dtype=float)
        self._check_q(q)
        q = np.clip(q, self._lo, self._hi)
        # Velocity feed-forward from consecutive targets: a MuJoCo position actuator damps absolute joint
        # velocity (kv * qd), which alone would make the arm lag a moving target by kv/kp * qd (0.1 s,
        # up to 0.35 rad at full speed); ctrl = q + kv/kp * qd_ref cancels that, as the real arm's
        # 4 kHz joint controller tracks streamed targets closely.
        t = float(self.data.time)
        dt = t - self._t_cmd
        self._v_ff = (q - self._q_target) / dt if 0.005 <= dt <= 0.1 else np.zeros(INDY7.dof)
        self._q_target, self._t_cmd, self._dt_cmd = q.copy(), t, dt
        self.data.ctrl[self._act] = np.clip(q + self._ff_gain * self._v_ff, self._lo, self._hi)
        if gripper_m is not None:
            g = float(gripper_m)
            if not np.isfinite(g):
                raise ValueError(f"gripper opening is non-finite: {g}")
            self.data.ctrl[self._fing_act] = min(max(g, 0.0), self._grip_hi)

    def set_tool(self, tool: Tool) -> None:
        self.tool = tool

    def set_mode(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; expected one of {list(MODES)}")
        self.mode = mode

    # ---------------------------------------------------------------------------------------- physics
    def _place_obstacles(self) -> None:
        if len(self._mocap):
            self.data.mocap_pos[self._mocap] = self._ob_p0 + self._ob_v * (self.data.time - self._spawn_t)
            self.data.mocap_quat[self._mocap] = [_yaw_quat(ob.yaw) for ob in self.obstacles]

    def _contact_flags(self) -> tuple[bool, bool]:
        """(body, gripper): a link 1-6 geom / a palm or finger geom in contact with an env geom now."""
        d = self.data
        if d.ncon == 0:
            return False, False
        g = d.contact.geom[: d.ncon]
        env0, env1 = self._is_env[g[:, 0]], self._is_env[g[:, 1]]
        body = (self._is_body[g[:, 0]] & env1) | (env0 & self._is_body[g[:, 1]])
        grip = (self._is_grip[g[:, 0]] & env1) | (env0 & self._is_grip[g[:, 1]])
        return bool(np.any(body)), bool(np.any(grip))

    def step(self, dt_s: float) -> None:
        """Advance ``dt_s`` of sim time in physics substeps of ``1/physics_hz`` (fractions carry over to the
        next call), moving obstacles before each substep; update the contact flags and counters."""
        m, d = self.model, self.data
        self._debt_s += float(dt_s)
        n = int(self._debt_s * self.physics_hz + 1e-6)
        self._debt_s -= n / self.physics_hz
        body = grip = False
        for _ in range(n):
            if self._v_ff.any() and d.time - self._t_cmd > 1.5 * min(max(self._dt_cmd, 0.005), 0.1):
                self._v_ff = np.zeros(INDY7.dof)  # no new target: stop feeding forward, hold the target
                d.ctrl[self._act] = self._q_target
            self._place_obstacles()
            mujoco.mj_step(m, d)
            b, g = self._contact_flags()
            body, grip = body or b, grip or g
        self._place_obstacles()
        mujoco.mj_forward(m, d)  # positions, site poses and contacts of the state we now report
        b, g = self._contact_flags()
        body, grip = body or b, grip or g
        tool = (grip or self._tool_sdf() < INDY7.tool_margin_m) and self.mode == "protective"
        c = self.counts
        c.steps += 1
        c.body_steps += body
        c.tool_steps += tool
        c.gripper_steps += grip
        c.body_events += body and not self._body_now
        if body and not self._body_now:  # which geoms: the soak's collision log reads it from the status
            self.last_body_pairs = [list(p) for p in self.contacts().pairs]
        c.tool_events += tool and not self._tool_now
        self._body_now, self._grip_now, self._tool_now = body, grip, tool
        if self.episode is None and self.scenario is not None and d.time >= self.scenario.duration_s - 1e-9:
            self.episode = self.episode_result()  # the trial's outcome, frozen at the scenario's end

    # ------------------------------------------------------------------------------------------ state
    @property
    def time_s(self) -> float:
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self._qadr].copy()

    @property
    def qd(self) -> np.ndarray:
        return self.data.qvel[self._vadr].copy()

    @property
    def q_cmd(self) -> np.ndarray:
        """The joint target being tracked (the last command), without the feed-forward term."""
        return self._q_target.copy()

    @property
    def gripper_m(self) -> float:
        return float(self.data.qpos[self._fing_q])

    def tcp_pose(self) -> np.ndarray:
        """(4, 4) T_base_tcp."""
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self._tcp].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self._tcp]
        return T

    def obstacle_positions(self) -> np.ndarray:
        """(K, 3) obstacle centres now [m]."""
        return self._ob_p0 + self._ob_v * (self.data.time - self._spawn_t)

    def current_obstacles(self) -> tuple[Obstacle, ...]:
        """The obstacles as they are now (``position`` = current centre). Not re-validated: a moving obstacle may
        leave the bounds a scenario file must start within (it crashed the sim's physics loop at 17.5 s of
        ``crossing_0.2``); it is still the state of the world, to report and to score."""
        import copy

        out = []
        for ob, p in zip(self.obstacles, self.obstacle_positions()):
            now = copy.copy(ob)
            object.__setattr__(now, "position", tuple(float(v) for v in p))
            out.append(now)
        return tuple(out)

    def tool_corners(self) -> np.ndarray:
        """(8, 3) corners of the tool region in base [m]."""
        return box_corners(self.tcp_pose(), self.tool.size, self.tool.offset)

    def _tool_sdf(self) -> float:
        return float(scene_sdf(self.tool_corners(), self.current_obstacles()).min())

    def contacts(self) -> Contacts:
        d, m = self.data, self.model
        pairs = []
        body, grip = self._body_now, self._grip_now
        for i in range(d.ncon):
            g1, g2 = d.contact.geom[i]
            if self._is_robot[g2]:
                g1, g2 = g2, g1
            if self._is_robot[g1] and self._is_env[g2]:
                pairs.append((m.geom(g1).name, m.geom(g2).name))
                body, grip = body or bool(self._is_body[g1]), grip or bool(self._is_grip[g1])
        sdf = self._tool_sdf()
        raw = grip or sdf < INDY7.tool_margin_m
        return Contacts(body=body, gripper=grip, tool=raw and self.mode == "protective",
                        tool_raw=raw, tool_sdf_m=sdf, pairs=tuple(pairs))

    def status(self) -> dict:
        """JSON-able summary: sim time, scenario, mode, tool, obstacles now, contacts and counters."""
        c = self.contacts()
        out = {
            "time_s": self.time_s,
            "scenario": self.scenario.name if self.scenario else None,
            "mode": self.mode,
            "tool": self.tool.to_json(),
            "obstacles": [ob.to_dict() for ob in self.current_obstacles()],
            "contacts": {"body": c.body, "gripper": c.gripper, "tool": c.tool, "tool_raw": c.tool_raw,
                         "tool_sdf_m": c.tool_sdf_m, "pairs": [list(p) for p in c.pairs],
                         "last_body_pairs": self.last_body_pairs},
            "collisions": {"body": self.counts.body_events, "tool": self.counts.tool_events,
                           **self.counts.to_dict()},
            "q": self.q.tolist(),
            "tcp": self.tcp_pose()[:3, 3].tolist(),
        }
        if self.scenario is not None:
            p, rpy = self.scenario.goal_path.target_at(self.time_s)
            out["goal"] = {"position": p.tolist(), "rpy": rpy.tolist()}
            out["episode"] = self.episode
        return out

    def episode_result(self) -> dict:
        """The issue's trial outcome now: success = TCP within the scenario's ``position_tol_m`` of the final
        target, no body collision (links 1-6) and (protective mode) no tool-region violation (gripper contact
        or a tool corner within the margin) during the episode."""
        if self.scenario is None:
            raise ValueError("episode_result needs a loaded scenario")
        target, _ = self.scenario.goal_path.final_target()
        err = float(np.linalg.norm(self.tcp_pose()[:3, 3] - target))
        c = self.counts
        ok = err <= self.scenario.position_tol_m and not c.body and not c.tool
        return {"scenario": self.scenario.name, "success": ok, "final_error_m": err, "body_collision": c.body,
                "tool_violation": c.tool, "time_s": self.time_s, **{f"counts_{k}": v for k, v in
                                                                    asdict(c).items()}}

    def snapshot(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        """A copy of the current geometry (model, data with kinematics) for a sensor thread to read while
        physics goes on. Call it under the same lock as ``step``; read the result outside it."""
        if self._snap_model is not self.model or self._snap_data is None:
            self._snap_model, self._snap_data = self.model, mujoco.MjData(self.model)
        s = self._snap_data
        s.time = self.data.time
        s.qpos[:] = self.data.qpos
        s.mocap_pos[:] = self.data.mocap_pos
        s.mocap_quat[:] = self.data.mocap_quat
        mujoco.mj_kinematics(self.model, s)
        return self.model, s
