"""The policy's constrained MDP on the batched simulator (Section III-C-2, Table I): observations, the reward,
the four cost indicators, episode bookkeeping, and the frozen perception model in the loop.

Per control step (50 Hz), for E envs:
1. the frozen perception model (``cobotguard.learn.perception``) runs on the current voxels, its own previous
   occupancy and the proprioception, exactly as the perception service does (recurrent state advanced every
   tick, zeroed when an episode starts); its latent goes into the policy observation;
2. the actor's output u becomes the residual ``a = scale * clip(u)`` and ``q_des = q + a`` passes the
   deployed chain of the simulator (safety filter, action delay, joint physics);
3. reward = the scaled Table I terms; costs (K = 4): body collision, tool-region violation (Protective only),
   EE speed > 0.5 m/s, joint speed > 0.8 limit.
Episodes end by time-out only; the caller bootstraps them. The critics see a few privileged values beside the
actor's observation (asymmetric actor-critic: they exist only in training): the body's and the tool's true
clearance and the perception critic's V_body, V_tool.
Without a perception model (``perception=None``) the latent is absent (latent_dim 0): the blind ablation
and the CPU smoke tests.

A *privileged teacher* (``actor_input="privileged"``) reads, in the latent's slot, the ground-truth clearance
features of :func:`privileged_features` instead of the perception latent: no camera is rendered and no network
runs, so it trains several times faster, on the GPU or the CPU. ``teacher_obs=True`` computes that teacher's
observation beside the student's, for distillation (``distill.py``, docs/policy.md).

``previous_action``: the observation's previous action. ``own``: the action executed last tick (zeros when an
episode starts), as the first runs trained; ``measured``: the last joint step over the action scale
(``cobotguard.learn.policy.measured_action``), what the deployed policy service feeds (its default), where the IK
drives most ticks and the policy's own output is seldom what the arm did. A teacher's observation always takes
the executed action, which it was trained on.
"""

from __future__ import annotations

import dataclasses
import time

import torch
from cobotguard.learn.perception import PerceptionNet
from cobotguard.learn.policy import (
    DOF,
    PolicyConfig,
    actor_units,
    check_previous_action,
    measured_action,
    policy_observation,
    residual,
)

from ..perception.representation import SceneInput, perception_proprio
from ..sim import costs as cost_fns
from ..sim.clearance import (  # noqa: F401  (re-exported: the teacher's features are this task's)
    CLEARANCE_CLIP_M,
    N_CORNERS,
    ClearanceWindow,
    privileged_feature_dim,
    privileged_features,
    split_clearance,
)
from ..sim.config import TASKS, TaskConfig
from ..sim.env import BatchedSim, State
from ..sim.nominal import BatchedNominal, nominal_action
from ..sim.scene import scene_sdf

COSTS = ("collision", "tool_violation", "ee_speed", "joint_speed")
PRIVILEGED_DIM = 4
def perceive(perception: PerceptionNet, st: State, prev_occ: torch.Tensor, scene_input: SceneInput | None = None,
             fresh: torch.Tensor | None = None):
    """One tick of the frozen perception model as the service runs it: (latent (E, L), the memory carried to the
    next tick (E, X, Y, Z): the recurrent occupancy in [0, 1] of a ``collidable`` model, critic (E, 2)).
    ``scene_input`` (for a model of another representation, ``perception.representation``) builds what it reads
    from ``st`` and its memory; ``fresh`` (E,) bool: envs whose episode just started."""
    prop = perception_proprio(st)
    if scene_input is None:
        latent, logits, v = perception(st.voxels, prev_occ, prop)
        return latent, torch.sigmoid(logits), v
    grid, second, memory = scene_input.inputs(st, prev_occ, fresh)
    latent, logits, v = perception(grid, second, prop)
    return latent, scene_input.after(memory, logits), v


def actor_observation(st: State, prev_u: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
    """The actor's observation (``cobotguard.learn.policy.policy_observation``) of a simulator state."""
    return policy_observation(st.q_hist, prev_u, latent, st.target_pos, st.target_R, st.tcp_pos, st.tcp_R,
                              st.protective, st.tool_size, st.tool_offset)


def previous_input(kind: str, cfg: PolicyConfig, st: State, own: torch.Tensor) -> torch.Tensor:
    """The observation's previous action (``PREVIOUS_ACTIONS``): ``measured``, the last joint step of ``st``
    (zeros on an episode's first tick, whose history repeats one state); ``own`` or ``commanded``, the given
    executed action (in training the policy computed every command)."""
    return measured_action(cfg, st.q_hist[:, 0], st.q_hist[:, 1]) if kind == "measured" else own


class PolicyTask:
    def __init__(self, task: TaskConfig, num_envs: int, device: torch.device, policy_cfg: PolicyConfig,
                 perception: PerceptionNet | None, gen: torch.Generator, actor_input: str = "latent",
                 teacher_obs: bool = False, previous_action: str = "own", nominal_prior: bool = False,
                 teacher_previous_action: str = "own", feature_view=None):
        if actor_input not in ("latent", "privileged"):
            raise ValueError(f"actor_input must be 'latent' or 'privileged', got {actor_input!r}")
        self.previous_action = check_previous_action(previous_action)
        self.teacher_previous_action = check_previous_action(teacher_previous_action)
        # the actor's u is a residual on the nominal law's action (a privileged teacher's option, ``train
        # policy --nominal-prior``): the executed action is clip(u_nominal + u)
        self.nominal_prior = bool(nominal_prior)
        if self.nominal_prior and actor_input != "privileged":
            raise ValueError("nominal_prior is a privileged teacher's: the deployed policy is q + a alone")
        self.sim = BatchedSim(task, num_envs, device, render=perception is not None, labels=False)
        self.priv_dim = privileged_feature_dim(self.sim.kin)
        self.actor_input, self.with_teacher_obs = actor_input, teacher_obs
        if actor_input == "privileged":
            if perception is not None:
                raise ValueError("a privileged teacher reads ground truth, not a perception model")
            if policy_cfg.latent_dim != self.priv_dim:
                raise ValueError(f"a privileged teacher's latent_dim must be {self.priv_dim}")
        elif policy_cfg.occupancy_input:  # a student on the decoded occupancy's features (learn.clearance)
            if perception is None or perception.cfg.representation != "collidable":
                raise ValueError("an occupancy student needs a perception model of the collidable occupancy")
            if policy_cfg.latent_dim != self.priv_dim:
                raise ValueError(f"an occupancy student's latent_dim must be {self.priv_dim}")
        elif perception is not None and perception.cfg.latent_dim != policy_cfg.latent_dim:
            raise ValueError(f"policy latent_dim {policy_cfg.latent_dim} != perception's {perception.cfg.latent_dim}")
        elif perception is None and policy_cfg.latent_dim != 0:
            raise ValueError("without a perception model the policy's latent_dim must be 0")
        self.prev_clearance: torch.Tensor | None = None
        # an occupancy student's clearances, for its change feature (PolicyConfig.occupancy_change_ticks)
        self.occ_window = ClearanceWindow(policy_cfg.occupancy_change_ticks)
        # a privileged actor's view of its features (sim.clearance.CameraRateFeatures; None: exact every tick)
        self.feature_view = feature_view
        self._fresh: torch.Tensor | None = None
        self.teacher_obs: torch.Tensor | None = None
        self.cfg, self.policy_cfg, self.perception, self.gen = task, policy_cfg, perception, gen
        self.device, self.E = device, num_envs
        self.nominal = BatchedNominal(self.sim.kin, dt_s=task.control_dt_s)
        self.state: State = self.sim.reset(gen)
        self.prev_occ = torch.zeros(num_envs, *self.sim.dims, device=device) if perception is not None else None
        self.scene_input = SceneInput(perception.cfg.representation, self.sim) if perception is not None else None
        self.prev_u = torch.zeros(num_envs, DOF, device=device)
        self.v_perception = torch.zeros(num_envs, 2, device=device)
        self._ep = {k: torch.zeros(num_envs, dtype=torch.bool, device=device) for k in ("collision", "tool")}
        self._ep_return = torch.zeros(num_envs, device=device)
        self.obs, self.critic_obs = self._observe()

    @property
    def critic_obs_dim(self) -> int:
        return self.policy_cfg.obs_dim + PRIVILEGED_DIM

    # ------------------------------------------------------------------------------------ observation
    @torch.no_grad()
    def _observe(self) -> tuple[torch.Tensor, torch.Tensor]:
        st = self.state
        priv = None
        if self.actor_input == "privileged" or self.with_teacher_obs:
            priv, self.prev_clearance = privileged_features(self.sim, st, self.prev_clearance, self._fresh)
        if self.actor_input == "privileged":
            latent = priv if self.feature_view is None else self.feature_view(priv, int(st.clock), self._fresh)
        elif self.perception is not None:
            latent, self.prev_occ, self.v_perception = perceive(self.perception, st, self.prev_occ, self.scene_input,
                                                                self._fresh)
            if self.policy_cfg.occupancy_input:  # the features of this tick's decoded occupancy, as deployed
                latent, _ = privileged_features(
                    self.sim, st, None, self._fresh, window=self.occ_window,
                    occupied=self.prev_occ >= self.policy_cfg.occupancy_threshold,
                    cube_half_m=self.policy_cfg.occupancy_cube_half_m)
        else:
            latent = st.q.new_zeros(self.E, 0)
        obs = actor_observation(st, previous_input(self.previous_action, self.policy_cfg, st, self.prev_u), latent)
        if self.with_teacher_obs:  # the teacher reads the previous action it was trained on
            self.teacher_obs = actor_observation(
                st, previous_input(self.teacher_previous_action, self.policy_cfg, st, self.prev_u), priv)
        return obs, torch.cat([obs, self._privileged(st, self.prev_clearance if priv is not None else None)], -1)

    def _privileged(self, st: State, clearance: torch.Tensor | None = None) -> torch.Tensor:
        """The critics' extra values; ``clearance``: this tick's from :func:`privileged_features`, if computed
        (the same body and tool minima, without evaluating the scene again)."""
        if clearance is not None:
            links, corners = split_clearance(clearance)
            body, tool = links.min(-1).values, corners.min(-1).values
        else:
            kin = self.sim.kin
            centres, radii = kin.spheres(kin.link_transforms(st.q))
            body = (scene_sdf(st.scene, centres) - radii).min(-1).values
            tool = scene_sdf(st.scene, st.tool_corners).min(-1).values
        return torch.stack([body.clamp(-0.1, 0.5), tool.clamp(-0.1, 0.5), self.v_perception[:, 0],
                            self.v_perception[:, 1]], -1)

    # ------------------------------------------------------------------------------------ stepping
    @torch.no_grad()
    def nominal_u(self) -> torch.Tensor:
        """The nominal controller's action at the current state, in actor units (the BC warm start's label)."""
        return actor_units(self.policy_cfg, nominal_action(self.sim, self.state, self.nominal))

    @torch.no_grad()
    def teacher_action(self, teacher, prior: bool, u_nominal: torch.Tensor | None = None) -> torch.Tensor:
        """A privileged teacher's mean action on ``self.teacher_obs`` in actor units, clipped: with ``prior``
        (its file's ``nominal_prior``) added to the nominal law's (``u_nominal``, this tick's
        :meth:`nominal_u` if already computed), as it acted in its training."""
        clip = self.policy_cfg.action_clip
        u = teacher(self.teacher_obs)
        if prior:
            u = (self.nominal_u() if u_nominal is None else u_nominal) + u
        return u.clamp(-clip, clip)

    @torch.no_grad()
    def step(self, u: torch.Tensor) -> dict[str, torch.Tensor]:
        """Apply actor outputs u (E, 6); returns the transition: reward (E,), costs (E, K), done (E,), and the
        finished episodes' outcomes (masks over envs: ``ended``, ``ep_success``, ``ep_collision``, ``ep_tool``,
        ``ep_return``). ``self.obs`` / ``self.critic_obs`` then hold the next observation. With
        ``nominal_prior`` the executed action is clip(u_nominal + u)."""
        if self.nominal_prior:
            u = self.nominal_u() + u
        st = self.sim.step(self.state, residual(self.policy_cfg, u), self.gen, auto_reset=False)
        reward = cost_fns.total_reward(st.rewards, self.cfg.rewards)
        costs = torch.stack([st.costs[k] for k in COSTS], -1)
        self._ep["collision"] |= st.costs["collision"] > 0
        self._ep["tool"] |= st.costs["tool_violation"] > 0
        self._ep_return += reward
        done = st.done
        err = (st.tcp_pos - st.target_pos).norm(dim=-1)
        out = {"reward": reward, "costs": costs, "done": done, "ended": done.clone(),
               "ep_success": done & (err <= 0.01) & ~self._ep["collision"] & ~self._ep["tool"],
               "ep_collision": done & self._ep["collision"], "ep_tool": done & self._ep["tool"],
               "ep_return": torch.where(done, self._ep_return, torch.zeros_like(reward)),
               "ep_final_error": torch.where(done, err, torch.zeros_like(err))}
        self.prev_u = torch.where(done[:, None], torch.zeros_like(u), u.clamp(-self.policy_cfg.action_clip,
                                                                              self.policy_cfg.action_clip))
        for v in self._ep.values():
            v &= ~done
        self._ep_return = torch.where(done, torch.zeros_like(reward), self._ep_return)
        if self.prev_occ is not None:
            self.prev_occ = torch.where(done[:, None, None, None], torch.zeros_like(self.prev_occ), self.prev_occ)
        self._fresh = done
        self.state = self.sim.reset_done(st, self.gen)
        self.obs, self.critic_obs = self._observe()
        return out


class EpisodeTally:
    """The finished episodes of a rollout, from :meth:`PolicyTask.step`'s outcome masks, summed on the device
    (``sums``: episodes, successes, collisions, tool violations, return, final error): adding one step reads
    nothing back, which on a GPU would stall the launch queue every tick; :meth:`rates` reads the sums once (the
    curve rows' rates, NaN when no episode ended)."""

    FIELDS = ("ended", "ep_success", "ep_collision", "ep_tool", "ep_return", "ep_final_error")

    def __init__(self) -> None:
        self.sums: torch.Tensor | None = None

    def add(self, tr: dict[str, torch.Tensor]) -> None:
        step = torch.stack([tr[k].sum(dtype=torch.float64) for k in self.FIELDS])
        self.sums = step if self.sums is None else self.sums + step

    def rates(self) -> dict[str, float]:
        n, success, collision, tool, ret, err = [0.0] * 6 if self.sums is None else self.sums.tolist()

        def rate(x: float) -> float:
            return x / n if n else float("nan")

        return {"episodes": int(n), "success_rate": rate(success), "collision_episode_rate": rate(collision),
                "tool_episode_rate": rate(tool), "episode_return": rate(ret), "final_error_m": rate(err)}


class StepTimer:
    """Seconds spent in a repeated section (the simulator's step in a rollout) without a device sync each time:
    on CUDA a pair of events around each section, read once by :meth:`total_s` (stream time between them); on the
    CPU the wall clock."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.pairs: list = []
        self.wall = 0.0

    def __enter__(self) -> StepTimer:
        if self.cuda:
            self.pairs.append((torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)))
            self.pairs[-1][0].record()
        else:
            self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        if self.cuda:
            self.pairs[-1][1].record()
        else:
            self.wall += time.perf_counter() - self._t0

    def total_s(self) -> float:
        if not self.cuda:
            return self.wall
        torch.cuda.synchronize()
        return sum(a.elapsed_time(b) for a, b in self.pairs) / 1e3


def check_run_sizes(cfg, min_iterations: int = 1) -> None:
    """The checks every policy-side run config shares: a known task and positive batch sizes (``iterations`` at
    least ``min_iterations``)."""
    if cfg.task not in TASKS:
        raise ValueError(f"unknown task {cfg.task!r}; known: {sorted(TASKS)}")
    if min(cfg.num_envs, cfg.steps_per_env, cfg.epochs, cfg.minibatches) < 1 or cfg.iterations < min_iterations:
        raise ValueError(f"num_envs, steps_per_env, epochs, minibatches must be >= 1, iterations >= {min_iterations}")


def task_for(task: TaskConfig, perception_info: dict) -> TaskConfig:
    """The task with the camera the perception model was trained with (its model file's train info: stride,
    period and latency of frames)."""
    cam = task.camera
    if perception_info.get("camera_stride"):
        cam = dataclasses.replace(cam, stride=float(perception_info["camera_stride"]))
    if perception_info.get("camera_period_steps"):
        cam = dataclasses.replace(cam, period_steps=int(perception_info["camera_period_steps"]))
    cam = dataclasses.replace(cam, latency_steps=int(perception_info.get("camera_latency_steps", 0)))
    return dataclasses.replace(task, camera=cam)
