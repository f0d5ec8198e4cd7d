"""The policy service's core without a bus (``PolicyCore.step(PolicyInputs) -> PolicyOutput``): the observation it
builds is training's layout, the target is the actor's mean residual on the measured joints, nothing is published
on stale or missing inputs (one event per transition), u resets as documented; the ik's Pinocchio FK that it uses
for the TCP pose equals the training sim's torch FK."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from cobotguard.control.kinematics import ArmKinematics  # noqa: E402
from cobotguard.control.observation import CommandState, Stamped, command_from_state  # noqa: E402
from cobotguard.geometry import rpy_to_matrix  # noqa: E402
from cobotguard.interface.commands import Goal, Tool, command_state_json  # noqa: E402
from cobotguard.learn.policy import Actor, PolicyConfig, policy_observation  # noqa: E402
from cobotguard.policy.core import PolicyCore, PolicyCoreConfig, PolicyInputs  # noqa: E402
from cobotguard.robot.table import INDY7  # noqa: E402

DT = 0.02
HOME = np.array(INDY7.q_home_rad)
GOAL = Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0))
LATENT_DIM = 16


@pytest.fixture(scope="module")
def kin():
    return ArmKinematics()


def _actor(seed: int = 0, gain: float = 1.0) -> Actor:
    torch.manual_seed(seed)
    actor = Actor(PolicyConfig(latent_dim=LATENT_DIM, hidden=(32, 16)))
    with torch.no_grad():
        actor.net[-1].weight.mul_(gain)  # the untrained actor starts near u = 0; a gain makes the residual visible
        actor.norm.mean.normal_()
        actor.norm.var.uniform_(0.5, 2.0)
    return actor.eval()


def _watch_previous_action(core: PolicyCore) -> list[np.ndarray]:
    """The previous-action slot of every observation ``core`` builds from now on (after the 3 x 6 joint history)."""
    seen: list[np.ndarray] = []
    orig = core.observation

    def spy(latent, command):
        obs = orig(latent, command)
        seen.append(obs[0, 18:24].numpy().copy())
        return obs

    core.observation = spy
    return seen


class Feed:
    """Scripted inputs, one control tick at a time: joint states and latents arrive at DT each."""

    def __init__(self, core: PolicyCore, command: CommandState | None = None, goal: bool = True):
        self.core = core
        self.command = command if command is not None or not goal else CommandState(GOAL)
        self.joints: list[Stamped] = []
        self.latent: Stamped | None = None
        self.origin = 0
        self.t = 0.0
        self.rng = np.random.default_rng(1)

    def step(self, joint=True, latent=True, q=None, dt=DT, value=None):
        self.t += dt
        if joint:
            q = HOME + 0.01 * self.rng.standard_normal(6) if q is None else np.asarray(q, dtype=float)
            self.joints = [Stamped(q, self.t)] + self.joints[:2]
        if latent:
            self.origin += 1
            self.latent = Stamped(np.linspace(-1, 1, LATENT_DIM).astype(np.float32) if value is None else value,
                                  self.t)
        return self.core.step(PolicyInputs(self.t, self.latent, self.origin, tuple(self.joints), self.command))


def test_tcp_fk_of_the_ik_equals_the_training_sims(kin):
    """The observation's TCP pose comes from the ik's Pinocchio FK; training computes it with TorchKinematics."""
    from cobotguard_train.sim.kinematics import TorchKinematics

    rng = np.random.default_rng(5)
    qs = rng.uniform(INDY7.lower_rad, INDY7.upper_rad, size=(200, 6))
    T_t = TorchKinematics().link_transforms(torch.tensor(qs, dtype=torch.float32))[:, -1].double().numpy()
    for q, T in zip(qs, T_t):
        T_pin = kin.fk(q)
        np.testing.assert_allclose(T[:3, 3], T_pin[:3, 3], atol=1e-5)
        np.testing.assert_allclose(T[:3, :3], T_pin[:3, :3], atol=1e-5)


def test_the_target_is_the_actors_mean_residual_on_the_observation_training_builds(kin):
    actor = _actor(gain=300.0)
    core = PolicyCore(actor, kin.fk, DT, PolicyCoreConfig(previous_action="own"))
    tool = Tool((0.1, 0.15, 0.12), (0.0, 0.01, 0.06))
    feed = Feed(core, CommandState(GOAL, "protective", tool))
    outs = [feed.step() for _ in range(4)]
    assert all(o.q_rad is not None for o in outs)
    # by hand: the history (newest first), the previous u, latent, goal, FK, mode, tool, in training's function
    prev_u = outs[-2].u
    q_hist = np.stack([j.value for j in feed.joints])
    T = kin.fk(q_hist[0])

    def t(a):
        return torch.tensor(np.asarray(a, dtype=np.float32))[None]

    obs = policy_observation(t(q_hist), t(prev_u), t(feed.latent.value), t(GOAL.position), t(rpy_to_matrix(GOAL.rpy)),
                             t(T[:3, 3]), t(T[:3, :3]), torch.tensor([True]), t(tool.size), t(tool.offset))
    with torch.no_grad():
        u = actor(obs)
        a = actor.residual(u)[0].double().numpy()
    np.testing.assert_allclose(outs[-1].u, u[0].double().numpy(), atol=1e-6)
    np.testing.assert_allclose(outs[-1].q_rad, q_hist[0] + a, atol=1e-6)
    np.testing.assert_allclose(outs[-1].residual_rad, a, atol=1e-6)
    bound = actor.cfg.action_scale_rad * actor.cfg.action_clip
    assert np.all(np.abs(outs[-1].residual_rad) <= bound + 1e-9) and np.abs(outs[-1].residual_rad).max() > 0.5 * bound
    assert outs[-1].origin_stamp_ns == feed.origin  # the latent's origin (its depth frame)
    # the mode counts: Engage gives another action from the same inputs
    assert not np.allclose(PolicyCore(actor, kin.fk, DT).step(PolicyInputs(
        feed.t, feed.latent, 1, tuple(feed.joints), CommandState(GOAL, "engage", tool))).u, outs[-1].u)


def test_measured_previous_action_is_the_joint_step_in_actor_units(kin):
    """The default previous action is the one the arm carried out: the last joint step over the action scale,
    clipped to the action range; zeros when the history (re)starts from one repeated state."""
    core = PolicyCore(_actor(gain=300.0), kin.fk, DT)
    assert core.cfg.previous_action == "measured"
    feed = Feed(core, goal=True)
    seen = _watch_previous_action(core)
    scale, clip = core.actor.cfg.action_scale_rad, core.actor.cfg.action_clip
    feed.step(q=HOME)
    assert np.all(seen[-1] == 0)  # one state, repeated: no motion yet
    step = np.array([0.01, -0.02, 0.0, 0.005, 0.15, -0.15])
    out = feed.step(q=HOME + step)
    assert out.q_rad is not None
    np.testing.assert_allclose(seen[-1], np.clip(step / scale, -clip, clip), atol=1e-5)  # 0.15 rad: 3 -> clipped 2
    feed.step(q=HOME + step)
    assert np.all(seen[-1] == 0)  # the arm stood still, whatever the policy had asked for
    with pytest.raises(ValueError, match="previous_action"):
        PolicyCoreConfig(previous_action="teacher")


def test_auto_takes_the_previous_action_the_model_was_trained_on():
    """``auto`` (the default, ``previous_action_for``): a file trained on ``commanded`` or ``measured`` gets it; one
    trained on its executed action (``own``) or recording none (the shipped student) gets ``measured``; an explicit
    choice stands."""
    auto = PolicyCoreConfig()
    assert auto.previous_action == "auto"
    assert auto.for_model({"previous_action": "commanded"}).previous_action == "commanded"
    assert auto.for_model({"previous_action": "measured"}).previous_action == "measured"
    assert auto.for_model({"previous_action": "own"}).previous_action == "measured"
    assert auto.for_model({}).previous_action == "measured"
    assert PolicyCoreConfig(previous_action="own").for_model({"previous_action": "commanded"}).previous_action == "own"


def test_commanded_previous_action_is_the_last_command_residual_while_fresh(kin):
    """``commanded``: the last joint command's residual (against the joints it was computed from) over the action
    scale, clipped; zeros before the first command, when it is stale and on a history restart."""
    core = PolicyCore(_actor(gain=300.0), kin.fk, DT, PolicyCoreConfig(previous_action="commanded"))
    feed = Feed(core)
    seen = _watch_previous_action(core)
    scale, clip = core.actor.cfg.action_scale_rad, core.actor.cfg.action_clip

    def step(commanded, **kw):
        feed.t += DT
        q = HOME if kw.get("q") is None else kw["q"]
        feed.joints = [Stamped(q, feed.t)] + feed.joints[:2]
        feed.origin += 1
        feed.latent = Stamped(np.linspace(-1, 1, LATENT_DIM).astype(np.float32), feed.t)
        return core.step(PolicyInputs(feed.t, feed.latent, feed.origin, tuple(feed.joints), feed.command, commanded))

    step(None)
    assert np.all(seen[-1] == 0)  # no command yet
    r = np.array([0.01, -0.02, 0.0, 0.005, 0.15, -0.15])
    out = step(Stamped(r, feed.t))
    assert out.q_rad is not None
    np.testing.assert_allclose(seen[-1], np.clip(r / scale, -clip, clip), atol=1e-6)  # 0.15 rad: clipped
    step(Stamped(r, feed.t - 4 * DT))  # older than stale_periods (3) control periods
    assert np.all(seen[-1] == 0)
    step(Stamped(r, feed.t), q=HOME + 0.5)  # the joints jumped: the history restarts, as an episode starts
    assert np.all(seen[-1] == 0) and core.restarts == 1
    step(Stamped(-r, feed.t), q=HOME + 0.5)
    np.testing.assert_allclose(seen[-1], np.clip(-r / scale, -clip, clip), atol=1e-6)


def test_a_command_is_paired_with_the_joint_state_it_was_computed_from():
    """The ik stamps its command with the origin of the joint state it stepped on: the residual is against that
    state, not the newest one, when a newer state arrived first; the newest when no recent state has the origin."""
    from cobotguard.policy.core import command_residual

    recent = [(100, HOME), (120, HOME + 0.01), (140, HOME + 0.02)]
    cmd = HOME + 0.05
    np.testing.assert_allclose(command_residual(cmd, 120, recent, HOME + 0.02), 0.04 * np.ones(6))
    np.testing.assert_allclose(command_residual(cmd, 999, recent, HOME + 0.02), 0.03 * np.ones(6))
    np.testing.assert_allclose(command_residual(cmd, 0, recent, HOME + 0.02), 0.03 * np.ones(6))


def test_previous_action_resets_on_start_goal_change_history_restart_and_pauses(kin):
    core = PolicyCore(_actor(gain=300.0), kin.fk, DT, PolicyCoreConfig(previous_action="own"))
    feed = Feed(core)
    seen = _watch_previous_action(core)
    a = feed.step()
    assert np.all(seen[-1] == 0)  # zeros at start
    b = feed.step()
    np.testing.assert_allclose(seen[-1], a.u, atol=1e-6)  # fed back
    feed.command = CommandState(Goal((0.4, -0.2, 0.3), GOAL.rpy))
    feed.step()
    assert np.all(seen[-1] == 0)  # a new goal
    feed.step()
    assert np.any(seen[-1] != 0) and b.q_rad is not None
    feed.step(q=HOME + 0.5)  # a jump no arm makes in 20 ms: the source restarted
    assert np.all(seen[-1] == 0) and core.restarts == 1
    hist = np.stack([j for j in core._hist])
    assert np.array_equal(hist, np.stack([HOME + 0.5] * 3))  # the history starts again from the newest
    feed.step(q=HOME + 0.5)
    assert np.any(seen[-1] != 0)
    feed.step(latent=False, joint=True)  # no new latent: nothing, and no pause
    out = feed.step(latent=False, dt=4 * DT)  # the latent stale: paused
    assert out.q_rad is None
    feed.step(q=HOME + 0.5)
    assert np.all(seen[-1] == 0)  # after a pause


def test_stale_or_missing_inputs_publish_nothing_with_one_event_per_transition(kin):
    core = PolicyCore(_actor(), kin.fk, DT, PolicyCoreConfig(stale_periods=3))
    feed = Feed(core, goal=False)
    out = feed.step()
    assert out.q_rad is None and out.reason == "no goal" and [e[:2] for e in out.events] == [("info", "policy_paused")]
    assert not feed.step().events  # still no goal: no second event
    feed.command = CommandState(GOAL)
    out = feed.step()
    assert out.q_rad is not None and [e[:2] for e in out.events] == [("info", "policy_resumed")]
    # the latent stops: steps within 3 periods publish nothing new (no new latent), then the latent is stale
    outs = [feed.step(latent=False) for _ in range(4)]
    assert all(o.q_rad is None for o in outs)
    assert [e[:2] for o in outs for e in o.events] == [("warn", "policy_paused")]
    assert "no latent for 80 ms" in outs[-1].events[0][2] and not outs[2].events
    assert feed.step().q_rad is not None
    # the joint state stops: the latent alone never makes a step
    outs = [feed.step(joint=False) for _ in range(4)]
    assert [o.q_rad is None for o in outs] == [False, False, False, True]  # 3 periods old is still fresh
    assert "no joint state for 80 ms" in outs[3].events[0][2]
    assert [e[:2] for e in feed.step().events] == [("info", "policy_resumed")]
    # stopped: nothing until the next goal
    feed.command = CommandState(GOAL, stopped=True)
    out = feed.step()
    assert out.q_rad is None and "stopped" in out.reason
    # a latent of the wrong length (a core fed around the shell's decoder) never steps either
    feed.command = CommandState(GOAL)
    out = feed.step(value=np.zeros(LATENT_DIM + 1, np.float32))
    assert out.q_rad is None and "the model takes 16" in out.reason


def test_a_policy_on_the_nominal_step_publishes_its_correction_for_the_ik_to_compose(kin):
    """``on_nominal`` (a file with ``nominal_prior``): no joint target, the correction action_scale * u (cut at
    twice the step limit) and the step limit L = action_scale * action_clip; ``target`` is the
    ``NominalCorrection`` the ik composes. Its previous action cannot be its own output (training fed it the
    executed sum): ``own`` is refused."""
    from cobotguard.control.observation import NominalCorrection

    actor = _actor(gain=3000.0)
    core = PolicyCore(actor, kin.fk, DT, PolicyCoreConfig(previous_action="commanded"), on_nominal=True)
    plain = PolicyCore(actor, kin.fk, DT, PolicyCoreConfig(previous_action="commanded"))
    feed, twin = Feed(core), Feed(plain)
    for _ in range(3):
        out, ref = feed.step(), twin.step()
    L = actor.cfg.action_scale_rad * actor.cfg.action_clip
    assert out.q_rad is None and out.residual_rad is None and out.step_limit_rad == pytest.approx(L)
    np.testing.assert_allclose(out.u, ref.u)  # the same actor on the same inputs
    np.testing.assert_allclose(out.correction_rad, np.clip(actor.cfg.action_scale_rad * ref.u, -2 * L, 2 * L))
    assert np.abs(ref.u).max() > 4 * actor.cfg.action_clip  # the cut mattered on some joint
    assert isinstance(out.target, NominalCorrection) and out.target.step_limit_rad == out.step_limit_rad
    assert isinstance(ref.target, np.ndarray)
    with pytest.raises(ValueError, match="commanded"):
        PolicyCore(actor, kin.fk, DT, PolicyCoreConfig(previous_action="own"), on_nominal=True)


def test_a_non_finite_action_publishes_nothing(kin):
    actor = _actor()
    with torch.no_grad():
        actor.net[-1].bias.fill_(float("nan"))
    out = Feed(PolicyCore(actor, kin.fk, DT)).step()
    assert out.q_rad is None and [e[:2] for e in out.events] == [("error", "bad_model_output")]


def test_the_tool_and_mode_come_from_the_command_state_as_the_ik_accepted_them():
    """An omitted offset is the box starting at the flange (commands.parse_tool); an absent tool the default one."""
    cs = command_state_json(b'{"goal": {"position": [0.5, 0.2, 0.3]}, "mode": "protective", '
                            b'"tool": {"size": [0.1, 0.15, 0.12]}}')
    c = command_from_state(cs)
    assert c.tool == Tool((0.1, 0.15, 0.12), (0.0, 0.0, 0.06)) and c.mode == "protective"
    assert c.goal == Goal((0.5, 0.2, 0.3), (np.pi, 0.0, np.pi))
    assert command_from_state(command_state_json(b'{"goal": null}')).tool == Tool()
