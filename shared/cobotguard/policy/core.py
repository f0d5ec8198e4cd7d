"""The policy service's core: the perception latent, the measured joints and the accepted command -> the P3O
actor's joint target, once per new latent. Pure and synchronous like ``PerceptionCore``: time comes in the inputs,
events go out as data, no bus; ``services/policy/main.py`` is its shell.

Per step (:meth:`PolicyCore.step`, driven by each new latent: perception publishes one per control tick, 50 Hz):

1. **Inputs, or nothing.** The latest latent and the newest joint state must each be at most ``stale_periods``
   control periods old (by their arrival), and the command must hold a goal and not be stopped; otherwise the core
   publishes nothing (the ik's ``ours`` controller then holds: never a blind policy step) and says why once per
   transition: a ``policy_paused`` event (``warn`` for stale or missing streams, ``info`` for no goal / stopped),
   ``policy_resumed`` when it steps again. No new latent since the last step: nothing either (the latent drives).
2. **Joint history** (``JOINT_HISTORY`` = 3, newest first): every joint state the shell received, in order. A gap of
   more than ``stale_periods`` or a jump of more than ``joint_jump_rad`` between two of them (the sim or the robot
   restarted) starts it again from the newest, repeated (as an episode starts in training).
3. **Observation** (:func:`cobotguard.learn.policy.policy_observation`, its layout is training's): the history; the
   previous action (``PolicyCoreConfig.previous_action``: by default the one the arm carried out, from the last two
   joint states; ``commanded``, the residual of the last joint command the ik sent, zeros without a fresh one or
   after a history restart; or the previous output u, zeros at start, after a history restart, when the goal
   changes and after any pause); the latent; the goal position and rotation
   (``geometry.rpy_to_matrix`` of the accepted rpy); the TCP pose of the newest joints by the ik's own Pinocchio FK
   (:meth:`cobotguard.control.kinematics.ArmKinematics.fk`, pinned to the training sim's torch FK by a test);
   Protective -> 1.0; the accepted tool box (size, offset: ``command_from_state``, the ik's defaults).
   A policy with ``occupancy_input`` (``learn.policy.PolicyConfig``) reads in the latent's place the clearance
   features of the latest ``perception/occupancy`` grid (:class:`cobotguard.learn.clearance.OccupancyFeatures`:
   its occupied cells less the robot's own at the newest joints and the accepted tool box's, the table exact);
   the grid then drives the steps, is checked for staleness and shape as the latent is, and the features'
   clearance change starts again after a pause or a history restart.
4. **Action**: u = the actor's mean (no sampling); the target ``q_rad = q_newest + actor.residual(u)`` (scaled and
   clipped: within ``action_scale_rad * action_clip`` of the measured joints). A policy trained on the nominal
   law's step (``on_nominal``: its file's ``nominal_prior``, ``train distill --on-nominal``) gives instead the
   correction ``action_scale_rad * u`` (clipped to twice the step limit, beyond which the composition cannot tell)
   and the step limit ``L = action_scale_rad * action_clip``: the ik composes it with the law's target of its tick
   (``control.observation.NominalCorrection``), which only the ik has (it starts from the ik's previous safe
   command). A non-finite u publishes nothing (``bad_model_output`` error) and resets u.

Imports torch (through the actor): import this module lazily (the policy service does).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from cobotguard.control.observation import CommandState, NominalCorrection, Stamped
from cobotguard.geometry import rpy_to_matrix
from cobotguard.interface.commands import Goal
from cobotguard.learn.policy import (
    DOF,
    JOINT_HISTORY,
    Actor,
    actor_units,
    check_previous_action,
    measured_action,
    policy_observation,
    previous_action_for,
)
from cobotguard.perception.grid import occupancy_probability

Event = tuple[str, str, str]  # (level, kind, message), as the control pipeline's


@dataclass(frozen=True)
class PolicyCoreConfig:
    """When the inputs count as stale, and what restarts the joint history."""

    stale_periods: float = 3.0
    """A latent or a joint state older than this many control periods is stale: nothing is published (the ik's
    arbiter ignores a policy target older than 3 ticks too)."""
    joint_jump_rad: float = 0.2
    """Two consecutive joint states further apart than this (any joint) restart the history: the arm cannot move
    that far in one tick (0.8 x its speed limit is at most 0.07 rad per 20 ms), so the source restarted."""
    previous_action: str = "auto"
    """What the observation's previous action is. ``auto`` (the default): the one the model file was trained on where
    that is ``measured`` or ``commanded``, else ``measured`` (``learn.policy.previous_action_for``;
    :meth:`for_model` resolves it, a core built without the file's info takes ``measured``). ``measured``: the
    action the arm carried out, read off the last two joint states, (q_newest - q_before) / action_scale_rad,
    clipped to the action range. In training the previous action is always the executed one (the policy drives every
    tick); deployed, the IK drives most ticks, and the policy's own last output was then never executed. ``own``:
    that last output anyway (reset to zeros on a new goal). Measured on MuJoCo with the goal streamed at 10 Hz as
    the live system gets it (crossing_0.2 and static_center, 10 trials each, seeds 1000-1009, switch 0.65): ``own``
    0 % success / 100 % collision on the crossing, ``measured`` 100 % / 0 % on both (docs/policy.md, "The previous
    action"). ``commanded``: the last joint command the ik sent (``control/joint_command``, whoever computed it)
    less the joints it was computed from, over the action scale, clipped: where the policy drove that is its own
    output, the value training feeds, where the joint step lags it through the arm's dynamics."""

    def __post_init__(self) -> None:
        if not (self.stale_periods > 0 and self.joint_jump_rad > 0):
            raise ValueError("stale_periods and joint_jump_rad must be > 0")
        check_previous_action(self.previous_action, allow_auto=True)

    def for_model(self, info: dict) -> PolicyCoreConfig:
        """This config with ``auto`` resolved for a model file's train info."""
        return replace(self, previous_action=previous_action_for(self.previous_action, info))


def command_residual(q_command: np.ndarray, origin_ns: int, recent: Sequence[tuple[int, np.ndarray]],
                     newest: np.ndarray) -> np.ndarray:
    """The ik's joint command less the joints it was computed from (``PolicyInputs.commanded``'s value): the ik
    stamps a command with the origin of the joint state it stepped on, so that state is the one of ``recent``
    ((origin_ns, q) of the last joint states received) with the command's ``origin_ns``; ``newest`` if none has it
    (an origin of 0, or a state older than ``recent`` holds)."""
    q_then = next((q for o, q in reversed(recent) if origin_ns and o == origin_ns), newest)
    return np.asarray(q_command, dtype=np.float64) - np.asarray(q_then, dtype=np.float64)


@dataclass(frozen=True)
class PolicyInputs:
    """One step's inputs. ``now_s``: monotonic [s] (the arrival stamps' clock). ``latent``: the latest valid latent
    (value: (latent_dim,) float32, stamp_s: its arrival); ``latent_origin_ns``: its header's origin (the depth frame
    it derives from). ``joints``: the last joint states received (value: (6,) q_rad), newest first, up to
    ``JOINT_HISTORY``. ``command``: the accepted command (``state/command``), None before the first.
    ``commanded``: the last joint command's residual (value: (6,) :func:`command_residual` [rad], stamp_s: its
    arrival), None before the first (``previous_action = "commanded"`` reads it). ``occupancy``: the latest
    ``perception/occupancy`` grid (value: (X, Y, Z) uint8 bytes, ``perception.grid``; stamp_s: its arrival) with
    its origin ``occupancy_origin_ns``, which a policy with ``occupancy_input`` reads in the latent's place."""

    now_s: float
    latent: Stamped | None = None
    latent_origin_ns: int = 0
    joints: Sequence[Stamped] = ()
    command: CommandState | None = None
    commanded: Stamped | None = None
    occupancy: Stamped | None = None
    occupancy_origin_ns: int = 0


@dataclass(frozen=True)
class PolicyOutput:
    """``q_rad`` (6,) absolute joint target [rad] and ``residual_rad`` (6,) = q_rad - q_newest; or, from a policy on
    the nominal law's step, ``correction_rad`` (6,) [rad] with ``step_limit_rad``; or none of them: publish nothing
    (``reason`` says why when paused). ``u``: the actor's raw output (6,). ``origin_stamp_ns``: the latent's
    origin."""

    q_rad: np.ndarray | None = None
    residual_rad: np.ndarray | None = None
    u: np.ndarray | None = None
    origin_stamp_ns: int = 0
    reason: str = ""
    events: tuple[Event, ...] = field(default=())
    correction_rad: np.ndarray | None = None
    step_limit_rad: float = 0.0

    @property
    def target(self) -> np.ndarray | NominalCorrection | None:
        """What the ik takes: the joint target, the correction to compose, or None (nothing to publish)."""
        if self.correction_rad is not None:
            return NominalCorrection(self.correction_rad, self.step_limit_rad)
        return self.q_rad


class PolicyCore:
    """One robot's deployed policy. ``actor``: from ``load_policy`` (eval mode, on ``device``); ``fk``: (6,) q_rad ->
    (4, 4) T_base_tcp (``ArmKinematics().fk``); ``dt_s``: the control period; ``on_nominal``: the actor gives a
    correction on the nominal law's step (its file's ``nominal_prior``). Not thread-safe: one thread steps it."""

    def __init__(self, actor: Actor, fk: Callable[[np.ndarray], np.ndarray], dt_s: float,
                 cfg: PolicyCoreConfig = PolicyCoreConfig(), device: torch.device | str = "cpu",
                 on_nominal: bool = False):
        if dt_s <= 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        cfg = cfg.for_model({})  # "auto" without the file's info: measured
        if on_nominal and cfg.previous_action == "own":
            # in training its previous action was the executed sum, which only the ik knows: "commanded" reads it
            raise ValueError("a policy on the nominal law's step takes previous_action 'commanded' or 'measured' "
                             "(its own output is only the correction; training fed it the executed action)")
        self.on_nominal = bool(on_nominal)
        self.actor, self.fk, self.dt_s, self.cfg = actor, fk, dt_s, cfg
        self.device = torch.device(device)
        self.latent_dim = actor.cfg.latent_dim
        # a policy on the decoded occupancy (PolicyConfig.occupancy_input): its features are the latent slot and
        # the grid drives the steps (module docstring, step 3)
        self.features = None
        if actor.cfg.occupancy_input:
            from cobotguard.learn.clearance import OccupancyFeatures

            self.features = OccupancyFeatures(device=self.device, cube_half_m=actor.cfg.occupancy_cube_half_m,
                                              change_ticks=actor.cfg.occupancy_change_ticks)
            if self.features.dim != self.latent_dim:
                raise ValueError(f"an occupancy policy reads {self.latent_dim} features; the robot table gives "
                                 f"{self.features.dim}")
        self.input_name = "occupancy" if self.features is not None else "latent"
        self._hist: list[np.ndarray] = []  # newest first, JOINT_HISTORY entries once started
        self._joint_s: float | None = None  # arrival of the newest joint state taken into the history
        self._latent_s: float | None = None  # arrival of the last latent stepped on
        self._goal: Goal | None = None
        self._u: np.ndarray | None = None  # the previous output; None = zeros (module docstring)
        self._commanded: np.ndarray | None = None  # this step's last-command residual [rad]; None = zeros
        self._paused: tuple[str, str] | None = ("start", "")  # (what, reason) while publishing nothing
        self._features_fresh = True  # an occupancy policy's next features have no previous clearance
        self.steps = self.restarts = 0

    @property
    def stale_s(self) -> float:
        return self.cfg.stale_periods * self.dt_s + 1e-9

    # ------------------------------------------------------------------------------------------ inputs
    def _take_joints(self, joints: Sequence[Stamped]) -> None:
        """Append the joint states not seen yet (oldest first) to the history, restarting it on a gap or a jump."""
        new = [j for j in reversed(joints) if self._joint_s is None or j.stamp_s > self._joint_s]
        for j in new:
            q = np.asarray(j.value, dtype=np.float64).reshape(DOF)
            gap = self._joint_s is not None and j.stamp_s - self._joint_s > self.stale_s
            if not self._hist or gap or float(np.abs(q - self._hist[0]).max()) > self.cfg.joint_jump_rad:
                if self._hist:
                    self.restarts += 1
                self._hist, self._u = [q] * JOINT_HISTORY, None
            else:
                self._hist = [q] + self._hist[:JOINT_HISTORY - 1]
            self._joint_s = j.stamp_s

    def _why_paused(self, inp: PolicyInputs) -> tuple[str, str] | None:
        """(what, reason) when nothing may be published, else None."""
        ms = 1e3 * self.dt_s
        name, driver = self.input_name, self._driver(inp)
        if driver is None:
            return name, f"no {name} yet"
        if inp.now_s - driver.stamp_s > self.stale_s:
            return name, (f"no {name} for {1e3 * (inp.now_s - driver.stamp_s):.0f} ms (stale_periods "
                          f"{self.cfg.stale_periods:g} x {ms:.0f} ms)")
        if self.features is None:
            n = np.asarray(driver.value).size
            if n != self.latent_dim:  # the shell's decoder refuses these; a core fed otherwise refuses them too
                return name, f"a latent of {n} values; the model takes {self.latent_dim}"
        elif np.shape(driver.value) != tuple(self.features.dims):
            return name, f"an occupancy grid of {np.shape(driver.value)} cells; the workspace is {self.features.dims}"
        if self._joint_s is None:
            return "joint_state", "no joint state yet"
        if inp.now_s - self._joint_s > self.stale_s:
            return "joint_state", (f"no joint state for {1e3 * (inp.now_s - self._joint_s):.0f} ms (stale_periods "
                                   f"{self.cfg.stale_periods:g} x {ms:.0f} ms)")
        if inp.command is None or inp.command.goal is None:
            return "goal", "no goal"
        if inp.command.stopped:
            return "goal", "stopped (until the next goal)"
        return None

    def _driver(self, inp: PolicyInputs) -> Stamped | None:
        """The input whose arrival drives the steps: the occupancy grid for an occupancy policy, else the latent."""
        return inp.occupancy if self.features is not None else inp.latent

    def _occupancy_features(self, cells: np.ndarray, command: CommandState) -> np.ndarray:
        """The occupancy policy's latent slot: :class:`OccupancyFeatures` of the grid's cells whose probability is at
        least the file's ``occupancy_threshold``, at the newest
        joints and the accepted tool box; the clearance's change starts again after a pause or a restart."""
        assert self.features is not None
        t = torch.as_tensor
        occ = t(occupancy_probability(cells) >= self.actor.cfg.occupancy_threshold, device=self.device)[None]
        kw = dict(device=self.device, dtype=torch.float32)
        feats = self.features(occ, t(self._hist[0], **kw)[None], t(command.tool.size, **kw)[None],
                              t(command.tool.offset, **kw)[None],
                              fresh=torch.tensor([self._features_fresh], device=self.device))
        self._features_fresh = False
        return feats[0].cpu().numpy()

    def _transition(self, paused: tuple[str, str] | None, events: list[Event]) -> None:
        was = self._paused
        if paused is not None and (was is None or was[0] != paused[0]):
            level = "info" if paused[0] == "goal" else "warn"
            events.append((level, "policy_paused", f"policy publishes nothing: {paused[1]}"))
        elif paused is None and was is not None and was[0] != "start":
            events.append(("info", "policy_resumed", f"policy stepping again (was paused: {was[1]})"))
        self._paused = paused

    # ------------------------------------------------------------------------------------------ the step
    def observation(self, latent: np.ndarray, command: CommandState) -> torch.Tensor:
        """(1, obs_dim) for the history held, the previous output, ``latent`` and ``command`` (module docstring)."""
        goal = command.goal
        assert goal is not None and self._hist
        T = self.fk(self._hist[0])

        def t(a) -> torch.Tensor:
            return torch.as_tensor(np.asarray(a, dtype=np.float32), device=self.device)[None]

        if self.cfg.previous_action == "measured":  # a restarted history repeats one state: zeros
            u = measured_action(self.actor.cfg, torch.as_tensor(self._hist[0]), torch.as_tensor(self._hist[1])).numpy()
        elif self.cfg.previous_action == "commanded":
            u = np.zeros(DOF) if self._commanded is None else actor_units(self.actor.cfg,
                                                                          torch.as_tensor(self._commanded)).numpy()
        else:
            u = np.zeros(DOF) if self._u is None else self._u
        protective = torch.tensor([command.mode == "protective"], device=self.device)
        return policy_observation(t(np.stack(self._hist)), t(u), t(latent), t(goal.position),
                                  t(rpy_to_matrix(goal.rpy)), t(T[:3, 3]), t(T[:3, :3]), protective,
                                  t(command.tool.size), t(command.tool.offset))

    @torch.inference_mode()
    def step(self, inp: PolicyInputs) -> PolicyOutput:
        events: list[Event] = []
        restarts = self.restarts
        self._take_joints(inp.joints)
        c = inp.commanded
        fresh = c is not None and inp.now_s - c.stamp_s <= self.stale_s and self.restarts == restarts
        self._commanded = np.asarray(c.value, dtype=np.float64).reshape(DOF) if fresh else None
        paused = self._why_paused(inp)
        self._transition(paused, events)
        if self.restarts != restarts:
            self._features_fresh = True
        if paused is not None:
            self._u, self._features_fresh = None, True
            return PolicyOutput(reason=paused[1], events=tuple(events))
        driver = self._driver(inp)
        assert driver is not None and inp.command is not None
        if driver.stamp_s == self._latent_s:  # no new latent (or grid): it drives the steps
            return PolicyOutput(events=tuple(events))
        self._latent_s = driver.stamp_s
        origin = inp.latent_origin_ns if self.features is None else inp.occupancy_origin_ns
        if inp.command.goal != self._goal:
            self._goal, self._u = inp.command.goal, None
        latent = driver.value if self.features is None else self._occupancy_features(driver.value, inp.command)
        u_t = self.actor(self.observation(latent, inp.command))
        u = u_t[0].double().cpu().numpy()
        if not all(math.isfinite(x) for x in u):  # a broken model: nothing, never a target from NaN
            self._u = None
            events.append(("error", "bad_model_output", "the actor gave a non-finite action: nothing published"))
            return PolicyOutput(events=tuple(events))
        self._u = u
        self.steps += 1
        if self.on_nominal:
            cfg = self.actor.cfg
            limit = cfg.action_scale_rad * cfg.action_clip
            correction = np.clip(cfg.action_scale_rad * u, -2.0 * limit, 2.0 * limit)
            return PolicyOutput(correction_rad=correction, step_limit_rad=limit, u=u,
                                origin_stamp_ns=origin, events=tuple(events))
        residual = self.actor.residual(u_t)[0].double().cpu().numpy()
        return PolicyOutput(self._hist[0] + residual, residual, u, origin, events=tuple(events))
