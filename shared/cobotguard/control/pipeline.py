"""The controller pipeline, one call per 50 Hz tick: controller -> arbiter -> safety filter -> hold.

``ControlPipeline.step(Observation) -> TickOutput``: pure and synchronous (time comes in the observation),
so the ik service and ``cobotguard eval`` run the same code, and it is tested with scripted inputs.

Per tick:
1. hold: no fresh joint state -> repeat the last safe command (none before the first state);
   re-seed the command stream from the measurement after a large tracking error;
   stopped or no goal -> hold;
2. arbiter (Eq. 3): a fresh policy target + critic -> pass the policy through (V >= the threshold, 0.65) or seed the
   nominal IK with it (V < 0.65); a target given as a correction on the nominal law's step
   (``observation.NominalCorrection``) is first composed with this tick's law target (``NominalIk.solve`` from the
   previous safe command, as ``NominalController`` drives); otherwise the pipeline's controller (registry) proposes
   the target;
   an unknown critic (no depth) counts as V = 1.0: the policy passes through, or without one the arm holds;
   a controller that requires the policy (``ours``) holds while the policy target or the critic is stale;
3. safety filter (the last stage before the robot): joint limits, joint and TCP speed, non-finite -> hold.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cobotguard.control.arbiter import Arbiter, ArbiterConfig, Decision
from cobotguard.control.hold import Event, Hold, HoldConfig
from cobotguard.control.kinematics import ArmKinematics
from cobotguard.control.nominal import NominalConfig, NominalIk
from cobotguard.control.observation import NominalCorrection, Observation
from cobotguard.control.registry import requires_policy
from cobotguard.control.safety import FilterReport, SafetyFilter, SafetyLimits
from cobotguard.geometry import matrix_to_rpy
from cobotguard.robot.table import INDY7, RobotTable

# Names reported as the active controller (JointCommand.controller, status, dashboard), besides the
# registry controllers' own ``active`` names.
HOLD, POLICY = "hold", "policy"
REFINE = "ik"  # the policy target refined by the nominal IK


@dataclass(frozen=True)
class PipelineConfig:
    rate_hz: float = 50.0
    nominal: NominalConfig = field(default_factory=NominalConfig)
    arbiter: ArbiterConfig = field(default_factory=ArbiterConfig)
    hold: HoldConfig = field(default_factory=HoldConfig)

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 1000.0:
            raise ValueError(f"rate_hz must be in [1, 1000], got {self.rate_hz}")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class TickOutput:
    q_cmd_rad: np.ndarray | None  # (6,) safe command to publish, None before the first joint state
    controller: str  # the active one: a controller's ``active`` name, "policy", or "hold"
    report: FilterReport = field(default_factory=FilterReport)
    events: tuple[Event, ...] = ()  # (level, kind, message)
    critic_value: float | None = None  # V of Eq. 3 when the arbiter had a fresh critic


class ControlPipeline:
    """One robot's pipeline. ``controller`` is built by the registry (``registry.build``)."""

    def __init__(self, cfg: PipelineConfig, controller, nominal: NominalIk, robot: RobotTable = INDY7):
        self.cfg, self.robot = cfg, robot
        self.controller = controller
        self.nominal = nominal
        self.arbiter = Arbiter(cfg.arbiter, cfg.dt_s, requires_policy(controller))
        self.hold = Hold(cfg.hold, cfg.dt_s)
        self.filter = SafetyFilter(SafetyLimits.from_robot(robot, cfg.dt_s), nominal.kin.tcp_position)
        self.q_cmd: np.ndarray | None = None
        self.active = HOLD
        self.blind = False  # holding for an unknown critic (events on the way in and out)
        self.waiting = False  # holding for the policy a controller requires (events on the way in and out)

    def reset(self) -> None:
        self.controller.reset()
        self.arbiter.reset()
        self.hold = Hold(self.cfg.hold, self.cfg.dt_s)
        self.q_cmd, self.active, self.blind, self.waiting = None, HOLD, False, False

    def step(self, obs: Observation) -> TickOutput:
        events: list[Event] = []
        stamp = None if obs.joints is None else obs.joints.stamp_s
        if not self.hold.fresh(obs.now_s, stamp, self.q_cmd is not None, events):
            return self._hold(events)
        self.q_cmd = self.hold.reseed(self.q_cmd, np.asarray(obs.q_rad, dtype=float), events)
        command = obs.command
        if command.stopped or command.goal is None:
            return self._hold(events)
        self.nominal.set_goal(command.goal)
        decision, q_policy, v = self.arbiter.decide(obs)
        if (decision is Decision.HOLD) != self.blind:
            self.blind = decision is Decision.HOLD
            events.append(("warn", "critic_unknown_hold", "perception reports the critic unknown (no depth) and "
                           "no policy runs: holding the arm until it sees again") if self.blind else
                          ("info", "critic_unknown_resume", "the critic is known again (or a policy runs): "
                           "resuming"))
        if (decision is Decision.NO_POLICY) != self.waiting:
            self.waiting = decision is Decision.NO_POLICY
            events.append(("warn", "policy_stale_hold", f"controller {self.controller.name!r} moves only on the "
                           f"policy: {', '.join(self.arbiter.stale_inputs(obs))}; holding the arm") if self.waiting
                          else ("info", "policy_stale_resume", "policy target and critic fresh again: resuming"))
        if decision in (Decision.HOLD, Decision.NO_POLICY):
            return self._hold(events)
        if isinstance(q_policy, NominalCorrection):  # the policy's correction on the law's step of this tick
            q_policy = q_policy.joints(obs.q_rad, self.nominal.solve(self.q_cmd, self.q_cmd))
        if decision is Decision.POLICY:
            active, q_req = POLICY, q_policy
        elif decision is Decision.REFINE:
            active, q_req = REFINE, self.nominal.solve(q_policy, self.q_cmd)
        else:
            active, q_req = self.controller.active, self.controller.act(obs, self.q_cmd)
            if q_req is None:  # the controller has no answer this tick (e.g. an input it needs is stale)
                return self._hold(events)
        q_safe, report = self.filter.apply(self.q_cmd, q_req)
        self.q_cmd, self.active = q_safe, active
        return TickOutput(q_safe.copy(), active, report, tuple(events), v)

    def _hold(self, events: list[Event]) -> TickOutput:
        self.active = HOLD
        return TickOutput(None if self.q_cmd is None else self.q_cmd.copy(), HOLD, FilterReport(), tuple(events))

    def tcp(self, q_rad: np.ndarray) -> dict:
        T = self.nominal.kin.fk(q_rad)
        return {"position": T[:3, 3].tolist(), "rpy": matrix_to_rpy(T[:3, :3]).tolist()}


def make_pipeline(controller_name: str = "nominal", cfg: PipelineConfig | None = None,
                  kin: ArmKinematics | None = None, robot: RobotTable = INDY7, perception: str | None = None
                  ) -> ControlPipeline:
    """The pipeline with a registry controller (its own kinematics unless ``kin`` is given; ``perception``: one
    of its perception variants, ``registry.perceptions``)."""
    from cobotguard.control import registry

    cfg = cfg or PipelineConfig()
    nominal = NominalIk(cfg.nominal, cfg.dt_s, kin=kin, robot=robot)
    return ControlPipeline(cfg, registry.build(controller_name, nominal, perception), nominal, robot)
