"""A privileged teacher driving the MuJoCo arm (a diagnostic: never deployed, no robot has its input).

The teacher (``cobotguard train policy --privileged``) reads ground-truth clearances. Its Table III rows come from
the training sim it learnt in; this runs it on MuJoCo through the ik's pipeline (``cobotguard.eval``'s trials,
the safety filter last), its features computed as training computes them (``sim.clearance.privileged_features``
on the sim's obstacles now, ``camera_check.scene_from_obstacles``), so that its avoidance can be told apart from
what distillation loses: an upper bound for the students on the same scenes, beside APF on ground truth.

Per tick (:meth:`TeacherController.act`, the registry controller protocol): the joint history of the measured
joints (newest first, the first state repeated at the start, as an episode starts), the previous action the
teacher was trained on (its own last executed action, clipped: ``own``), the features, goal, TCP pose, mode and
tool of the command; the target ``q + residual(u)``, or with ``nominal_prior`` ``q + residual(u_nominal + u)`` with
``u_nominal`` the pipeline's own nominal law from its previous safe command (as training and as the ik's
:class:`~cobotguard.control.observation.NominalCorrection` compose it).
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from cobotguard.control.arbiter import critic_value
from cobotguard.control.nominal import NominalIk
from cobotguard.control.observation import NominalCorrection, Observation
from cobotguard.geometry import rpy_to_matrix
from cobotguard.learn.policy import DOF, JOINT_HISTORY, actor_units, load_policy

from ..sim.camera_check import scene_from_obstacles
from ..sim.clearance import CameraRateFeatures, oracle_critic, privileged_features, teacher_feature_view
from ..sim.kinematics import TorchKinematics, tool_corners
from .task import actor_observation


class TeacherController:
    """The registry controller protocol (``name``, ``active``, ``needs``, ``requires_policy``, ``reset``, ``act``)
    over a privileged teacher's policy file; ``nominal``: the pipeline's own law (``ControlPipeline.nominal``)."""

    name = "teacher"
    active = "policy"  # with the oracle switch, "ik" on the ticks it refines
    needs: frozenset[str] = frozenset({"ground_truth"})
    requires_policy = False

    def __init__(self, policy: Path, nominal: NominalIk, oracle_switch_m: float = 0.0,
                 feature_period_ticks: float | None = None, feature_delay_ticks: int | None = None):
        """``oracle_switch_m`` > 0: the deployed switch with a perfect critic, as the batched evaluator's
        ``--oracle-switch-m``: the teacher's target passes through only while a collision link (link 1, which
        turns in place on the mount, left out) or, in Protective mode, a tool-box corner is within this of the
        collidable world; otherwise it seeds the nominal law's IK (the arbiter's refinement).

        ``feature_period_ticks`` > 0 refreshes the features only every this many control ticks and holds them in
        between (50 / 15 = 3.33: a depth camera at 15 Hz, as the deployed perception sees the world), and
        ``feature_delay_ticks`` feeds those of that many ticks before: a probe of how much of a student's loss is
        the camera's rate and latency alone, with exact features (the switch, if any, stays on the exact ones).
        None: the file's own (``teacher_feature_*_ticks`` of a teacher trained so, else 0)."""
        if oracle_switch_m < 0:
            raise ValueError(f"oracle_switch_m must be >= 0, got {oracle_switch_m}")
        self.oracle_switch_m = oracle_switch_m
        self.actor, self.info = load_policy(policy, allow_privileged=True)
        own = teacher_feature_view(self.info) or CameraRateFeatures()
        self._view = CameraRateFeatures(own.period_ticks if feature_period_ticks is None else feature_period_ticks,
                                        own.delay_ticks if feature_delay_ticks is None else feature_delay_ticks)
        if not self.info.get("privileged"):
            raise ValueError(f"{policy}: not a privileged teacher (train policy --privileged)")
        prev = self.info.get("previous_action") or "own"
        if prev != "own":
            raise ValueError(f"{policy}: trained on the previous action {prev!r}; this runs teachers trained on "
                             "their own executed action")
        self.prior = bool(self.info.get("nominal_prior"))
        self.nominal = nominal
        self.kin = TorchKinematics()
        self.sim = SimpleNamespace(kin=self.kin)  # what privileged_features reads of the training sim
        self.reset()

    def reset(self) -> None:
        self._hist: list[np.ndarray] = []
        self._prev_clearance: torch.Tensor | None = None
        self._prev_u = torch.zeros(1, DOF)
        self._view.reset()
        self._tick = 0

    @property
    def feature_period_ticks(self) -> float:
        return self._view.period_ticks

    @property
    def feature_delay_ticks(self) -> int:
        return self._view.delay_ticks

    def _seen(self, feats: torch.Tensor) -> torch.Tensor:
        """The features the teacher is fed this tick (:class:`CameraRateFeatures`)."""
        fed = self._view(feats, self._tick)
        self._tick += 1
        return fed

    def _state(self, q: np.ndarray, obs: Observation, obstacles) -> SimpleNamespace:
        c = obs.command
        t = torch.tensor(q, dtype=torch.float32)[None]
        T = self.kin.link_transforms(t)[:, -1]
        size = torch.tensor(c.tool.size, dtype=torch.float32)[None]
        offset = torch.tensor(c.tool.offset, dtype=torch.float32)[None]
        return SimpleNamespace(
            q=t, q_hist=torch.tensor(np.stack(self._hist), dtype=torch.float32)[None],
            scene=scene_from_obstacles([tuple(obstacles)]), tool_corners=tool_corners(T, size, offset),
            target_pos=torch.tensor(c.goal.position, dtype=torch.float32)[None],
            target_R=torch.tensor(rpy_to_matrix(c.goal.rpy), dtype=torch.float32)[None],
            tcp_pos=T[:, :3, 3], tcp_R=T[:, :3, :3], protective=torch.tensor([c.mode == "protective"]),
            tool_size=size, tool_offset=offset)

    @torch.no_grad()
    def act(self, obs: Observation, q_ref_rad: np.ndarray) -> np.ndarray | None:
        gt = obs.input("ground_truth")
        if gt is None or obs.command.goal is None:
            return None  # hold: no ground truth yet
        q = np.asarray(obs.q_rad, dtype=float)
        self._hist = [q] * JOINT_HISTORY if not self._hist else [q] + self._hist[:JOINT_HISTORY - 1]
        st = self._state(q, obs, gt.value)
        fresh = torch.tensor([self._prev_clearance is None])
        feats, self._prev_clearance = privileged_features(self.sim, st, self._prev_clearance, fresh)
        cfg = self.actor.cfg
        u = self.actor(actor_observation(st, self._prev_u, self._seen(feats))).double()  # composed in float64
        if self.prior:  # composed as the ik composes a student's correction
            correction = NominalCorrection(cfg.action_scale_rad * u[0].numpy(), cfg.action_scale_rad * cfg.action_clip)
            q_teacher = correction.joints(q, self.nominal.solve(q_ref_rad, q_ref_rad))
        else:
            q_teacher = q + self.actor.residual(u)[0].numpy()
        self._prev_u = actor_units(cfg, torch.from_numpy(q_teacher - q)[None]).float()  # the executed action
        if self.oracle_switch_m > 0:
            v = oracle_critic(self._prev_clearance, self.oracle_switch_m)[0]
            near = critic_value((float(v[0]), float(v[1])), obs.command.mode) > 0  # Eq. 3's V, as the arbiter's
            self.active = "policy" if near else "ik"
            if not near:
                return self.nominal.solve(q_teacher, q_ref_rad)
        return q_teacher
