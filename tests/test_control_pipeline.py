"""The controller pipeline without Zenoh, stage by stage and together: nominal IK convergence, the safety
filter's limits, hold, the arbiter's switch (Eq. 3), the observation builder, the registry."""

import numpy as np
import pytest
from cobotguard.control import registry
from cobotguard.control.arbiter import Arbiter, ArbiterConfig, Decision, critic_unknown, critic_value
from cobotguard.control.hold import HoldConfig
from cobotguard.control.kinematics import ArmKinematics
from cobotguard.control.nominal import NominalConfig, NominalIk
from cobotguard.control.observation import (
    CommandState,
    NominalCorrection,
    ObservationBuilder,
    Stamped,
    UndeclaredInput,
)
from cobotguard.control.pipeline import ControlPipeline, PipelineConfig, make_pipeline
from cobotguard.control.safety import SafetyFilter, SafetyLimits
from cobotguard.interface.commands import Goal
from cobotguard.robot.table import INDY7

DT = 0.02
HOME = np.array(INDY7.q_home_rad)


@pytest.fixture(scope="module")
def kin():
    return ArmKinematics()


class Core:
    """The pipeline with a command state, driven like the ik service drives it (test helper)."""

    def __init__(self, cfg: PipelineConfig | None = None, controller: str = "nominal"):
        self.pipe = make_pipeline(controller, cfg)
        self.observe = ObservationBuilder(self.pipe.controller.needs)
        self.command = CommandState()

    def set_goal(self, goal):
        self.command = CommandState(goal, self.command.mode, self.command.tool, False)

    def stop(self):
        self.command = CommandState(self.command.goal, self.command.mode, self.command.tool, True)

    @property
    def q_cmd(self):
        return self.pipe.q_cmd

    def check_goal(self, goal, q):
        return self.pipe.nominal.check_goal(goal, q)

    def step(self, now, q=None, q_stamp=None, policy=None, policy_stamp=None, critic=None, critic_stamp=None):
        obs = self.observe.build(
            now, self.command,
            None if q is None or q_stamp is None else Stamped((np.asarray(q), None), q_stamp),
            None if policy is None else Stamped(policy, policy_stamp),
            None if critic is None else Stamped(critic, critic_stamp))
        return self.pipe.step(obs)


def run_ideal(core: Core, q0, ticks, t0=0.0, **inp):
    """Closed loop with a perfect position-controlled arm (q_meas = last command)."""
    q, outs = np.array(q0, dtype=float), []
    for k in range(ticks):
        t = t0 + k * DT
        out = core.step(t, q, t, **inp)
        outs.append(out)
        if out.q_cmd_rad is not None:
            q = out.q_cmd_rad
    return q, outs


def test_ik_solve_converges_sub_micron(kin):
    T = kin.fk(np.array([0.3, -0.2, -1.4, 0.1, -1.2, 0.4]))
    r = kin.solve(HOME, T, max_iters=100, pos_tol_m=1e-7, rot_tol_rad=1e-6)
    assert r.position_error_m < 1e-6 and r.rotation_error_rad < 1e-5


@pytest.mark.parametrize("position", [(0.5, 0.2, 0.3), (0.35, -0.4, 0.15), (0.6, 0.0, 0.55)])
def test_nominal_reaches_goal_within_1mm(kin, position):
    core = Core()
    goal = Goal(position, (np.pi, 0.0, 0.0))
    assert core.check_goal(goal, HOME) is None
    core.set_goal(goal)
    q, outs = run_ideal(core, HOME, 250)
    assert np.linalg.norm(kin.fk(q)[:3, 3] - position) < 1e-3
    assert outs[-1].controller == "ik"


def test_unreachable_goal_rejected():
    core = Core()
    reason = core.check_goal(Goal((0.9, 0.7, 0.95), (np.pi, 0.0, 0.0)), HOME)
    assert reason is not None and "unreachable" in reason


def test_commands_respect_joint_and_tcp_speed(kin):
    core = Core(PipelineConfig(nominal=NominalConfig(cartesian_speed_m_s=0.5)))
    core.set_goal(Goal((0.3, 0.45, 0.1), (np.pi, 0.0, 0.0)))
    q, outs = run_ideal(core, HOME, 200)
    qs = np.array([HOME] + [o.q_cmd_rad for o in outs])
    vmax = 0.8 * INDY7.vmax_rad_s
    assert np.all(np.abs(np.diff(qs, axis=0)) / DT <= vmax + 1e-9)
    p = np.array([kin.tcp_position(x) for x in qs])
    assert np.all(np.linalg.norm(np.diff(p, axis=0), axis=1) / DT <= 0.5 + 1e-6)


def test_safety_filter_clamps_positions_speeds_and_rejects_nan(kin):
    lim = SafetyLimits.from_robot(INDY7, DT)
    f = SafetyFilter(lim, kin.tcp_position)
    q0 = HOME.copy()
    # a huge jump: scaled to the joint speed limit, direction kept
    q, rep = f.apply(q0, q0 + np.array([1.0, 0, 0, 0, 0, 0]))
    assert rep.joint_speed_scaled or rep.tcp_speed_scaled
    assert abs(q[0] - q0[0]) <= 0.8 * INDY7.vmax_rad_s[0] * DT + 1e-12
    # beyond the joint limit: clamped inside the limits (minus margin)
    near = INDY7.upper_rad - 0.005
    q, rep = f.apply(near, near + 0.01)
    assert rep.position_clamped and np.all(q <= INDY7.upper_rad - INDY7.joint_limit_margin_rad + 1e-12)
    # TCP speed: a wrist-free shoulder move that would exceed 0.5 m/s is cut to exactly the limit
    q, rep = f.apply(q0, q0 + np.array([0.0, 0.04, 0, 0, 0, 0]))
    v = np.linalg.norm(kin.tcp_position(q) - kin.tcp_position(q0)) / DT
    assert rep.tcp_speed_scaled and v <= 0.5 + 1e-6 and v > 0.45
    # NaN / wrong shape -> hold the previous command
    for bad in (np.full(6, np.nan), np.zeros(5), np.array([0, 0, np.inf, 0, 0, 0.0])):
        q, rep = f.apply(q0, bad)
        assert rep.rejected and np.array_equal(q, q0)


def test_stale_joint_state_holds():
    core = Core()
    core.set_goal(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0)))
    q, _ = run_ideal(core, HOME, 10)
    q_last = core.q_cmd.copy()
    # joint state stamped 3 ticks ago -> hold with the last command
    out = core.step(1.0, q, 1.0 - 3 * DT)
    assert out.controller == "hold" and np.array_equal(out.q_cmd_rad, q_last)
    assert any(kind == "stale_joint_state" for _, kind, _ in out.events)
    out = core.step(2.5, q, 1.0 - 3 * DT)
    assert any(kind == "joint_state_lost" and lvl == "error" for lvl, kind, _ in out.events)
    # exactly 2 ticks old is still fresh
    out = core.step(2.0, q, 2.0 - 2 * DT)
    assert out.controller == "ik"


def test_no_command_before_first_joint_state():
    out = Core().step(0.0)
    assert out.q_cmd_rad is None and out.controller == "hold"


def test_stop_holds_until_next_goal():
    core = Core()
    core.set_goal(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0)))
    q, _ = run_ideal(core, HOME, 5)
    core.stop()
    q2, outs = run_ideal(core, q, 5, t0=1.0)
    assert all(o.controller == "hold" for o in outs) and np.array_equal(q2, q)
    core.set_goal(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0)))
    _, outs = run_ideal(core, q2, 2, t0=2.0)
    assert outs[-1].controller == "ik"


def test_resync_after_large_tracking_error():
    core = Core()
    core.set_goal(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0)))
    run_ideal(core, HOME, 3)
    q_far = HOME + 0.5
    out = core.step(1.0, q_far, 1.0)
    assert any(kind == "resync" for _, kind, _ in out.events)
    assert np.abs(out.q_cmd_rad - q_far).max() <= 0.8 * INDY7.vmax_rad_s.max() * DT + 1e-9


def test_policy_switching_on_critic_threshold(kin):
    core = Core(PipelineConfig(arbiter=ArbiterConfig(release_ticks=0)))  # the paper's memoryless switch (the
    # release: test_the_release_keeps_the_policy_until_v_stays_under_the_threshold)
    goal = Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0))
    core.set_goal(goal)
    q, _ = run_ideal(core, HOME, 3)
    policy_q = q + np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    # high risk -> the policy target passes through (within the safety filter)
    out = core.step(1.0, q, 1.0, policy_q, 1.0, (0.9, 0.1), 1.0)
    assert out.controller == "policy" and np.allclose(out.q_cmd_rad, policy_q)
    # low risk -> the policy target seeds the iterative IK: the result tracks the goal line, not the policy
    out = core.step(1.02, out.q_cmd_rad, 1.02, policy_q, 1.02, (0.1, 0.79), 1.02)
    assert out.controller == "ik"
    # stale policy -> nominal
    out = core.step(2.0, out.q_cmd_rad, 2.0, policy_q, 1.0, (0.95, 0.95), 1.0)
    assert out.controller == "ik"


def test_a_correction_on_the_nominal_step_is_composed_with_the_laws_target_of_the_tick(kin):
    """A policy on the nominal law's step (``NominalCorrection``, docs/policy.md "A correction on the nominal
    step"): a zero correction passed through drives exactly as the nominal controller does, tick for tick, from
    the same state (the law's target from the previous safe command); a correction moves the target by itself,
    within the step limit, before the safety filter; refined (V < threshold) it seeds the IK, which lands on the
    nominal line as with any seed."""
    goal = Goal((0.45, -0.25, 0.3), (np.pi, 0.0, 0.0))
    limit = 0.1
    nominal, ours = Core(), Core(PipelineConfig(arbiter=ArbiterConfig(release_ticks=0)), controller="ours")
    for c in (nominal, ours):
        c.set_goal(goal)
    zero = NominalCorrection(np.zeros(6), limit)
    qn = qo = HOME.copy()
    for k in range(40):
        t = k * DT
        a = nominal.step(t, qn, t)
        b = ours.step(t, qo, t, zero, t, (0.9, 0.0), t)
        assert b.controller == "policy" and a.controller == "ik"
        np.testing.assert_allclose(b.q_cmd_rad, a.q_cmd_rad, atol=1e-12)
        qn, qo = a.q_cmd_rad, b.q_cmd_rad
    assert np.linalg.norm(kin.fk(qo)[:3, 3] - kin.fk(HOME)[:3, 3]) > 0.1  # it went toward the goal
    # a correction on joint 0 only, from a measured state 0.03 rad behind the command on joint 1
    q_meas = qo + np.array([0.0, -0.03, 0.0, 0.0, 0.0, 0.0])
    law = ours.pipe.nominal.solve(qo, qo)
    c = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    out = ours.step(1.0, q_meas, 1.0, NominalCorrection(c, limit), 1.0, (0.9, 0.0), 1.0)
    want = q_meas + np.clip(np.clip(law - q_meas, -limit, limit) + c, -limit, limit)
    np.testing.assert_allclose(NominalCorrection(c, limit).joints(q_meas, law), want)
    np.testing.assert_allclose(out.q_cmd_rad, want, atol=1e-12)  # within the filter's limits: unchanged
    # a huge correction is cut to the step limit around the measured joints, then to the filter's speed limit
    out = ours.step(1.02, out.q_cmd_rad, 1.02, NominalCorrection(np.full(6, 5.0), limit), 1.02, (0.9, 0.0), 1.02)
    assert out.report.joint_speed_scaled or out.report.tcp_speed_scaled
    # refined: the composed target seeds the IK, and the IK lands on the law's intermediate pose
    q = out.q_cmd_rad
    T_step = ours.pipe.nominal.intermediate_target(q)
    out = ours.step(1.04, q, 1.04, NominalCorrection(c, limit), 1.04, (0.1, 0.0), 1.04)
    assert out.controller == "ik"
    assert np.linalg.norm(kin.fk(out.q_cmd_rad)[:3, 3] - T_step[:3, 3]) < 1e-5


def test_config_validation():
    with pytest.raises(ValueError, match="Table I"):
        NominalConfig(cartesian_speed_m_s=0.8)
    with pytest.raises(ValueError):
        ArbiterConfig(critic_threshold=1.5)
    with pytest.raises(ValueError):
        PipelineConfig(rate_hz=0.5)
    with pytest.raises(ValueError):
        HoldConfig(stale_ticks=0)


# ------------------------------------------------------------------ stages on their own
def _obs(now, mode="engage", policy=None, critic=None, stamp=None):
    stamp = now if stamp is None else stamp
    return ObservationBuilder().build(
        now, CommandState(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0)), mode),
        Stamped((HOME, None), now),
        None if policy is None else Stamped(policy, stamp), None if critic is None else Stamped(critic, stamp))


def test_arbiter_eq3_tool_counts_only_in_protective_mode():
    assert critic_value((0.3, 0.95), "engage") == 0.3
    assert critic_value((0.3, 0.95), "protective") == 0.95
    arb = Arbiter(ArbiterConfig(critic_threshold=0.8, release_ticks=0), DT)  # memoryless: each tick on its own
    target = HOME + 0.01
    # the same critic: refine in Engage (the tool may touch), pass the policy through in Protective
    assert arb.decide(_obs(1.0, "engage", target, (0.3, 0.95)))[0] is Decision.REFINE
    d, q, v = arb.decide(_obs(1.0, "protective", target, (0.3, 0.95)))
    assert d is Decision.POLICY and np.array_equal(q, target) and v == 0.95
    # the threshold itself switches to the policy (V >= threshold)
    assert arb.decide(_obs(1.0, "engage", target, (0.8, 0.0)))[0] is Decision.POLICY
    assert arb.decide(_obs(1.0, "engage", target, (0.7999, 0.0)))[0] is Decision.REFINE


def test_the_release_keeps_the_policy_until_v_stays_under_the_threshold():
    """``release_ticks``: the policy, once given the arm, keeps it until V has been under the threshold that many
    ticks in a row; V back over the threshold restarts the count; a stale input forgets it; 0 is memoryless."""
    target = HOME + 0.01
    vs = [0.7, 0.6, 0.6, 0.7, 0.6, 0.6, 0.6, 0.6, 0.6]
    want = {0: "PRRPRRRRR", 2: "PPPPPPRRR"}
    for ticks, expected in want.items():
        arb = Arbiter(ArbiterConfig(critic_threshold=0.65, release_ticks=ticks), DT)
        got = "".join(arb.decide(_obs(1.0, "engage", target, (v, 0.0)))[0].value[0].upper() for v in vs)
        assert got == expected, (ticks, got)
    arb = Arbiter(ArbiterConfig(critic_threshold=0.65, release_ticks=5), DT)
    assert arb.decide(_obs(1.0, "engage", target, (0.7, 0.0)))[0] is Decision.POLICY
    assert arb.decide(_obs(1.0, "engage", None, (0.6, 0.0)))[0] is Decision.CONTROLLER  # no policy target
    assert arb.decide(_obs(1.0, "engage", target, (0.6, 0.0)))[0] is Decision.REFINE  # forgotten
    arb.decide(_obs(1.0, "engage", target, (0.7, 0.0)))
    arb.reset()
    assert arb.decide(_obs(1.0, "engage", target, (0.6, 0.0)))[0] is Decision.REFINE
    with pytest.raises(ValueError, match="release_ticks"):
        ArbiterConfig(release_ticks=-1)


def test_arbiter_needs_both_policy_and_critic_fresh():
    arb = Arbiter(ArbiterConfig(policy_stale_ticks=3), DT)
    target = HOME + 0.01
    assert arb.decide(_obs(1.0, policy=target))[0] is Decision.CONTROLLER  # no critic
    assert arb.decide(_obs(1.0, critic=(0.9, 0.9)))[0] is Decision.CONTROLLER  # no policy
    assert arb.decide(_obs(1.0, policy=target, critic=(0.9, 0.9), stamp=1.0 - 3 * DT))[0] is Decision.POLICY
    assert arb.decide(_obs(1.0, policy=target, critic=(0.9, 0.9), stamp=1.0 - 4 * DT))[0] is Decision.CONTROLLER


def test_an_unknown_critic_counts_as_one(kin):
    """No depth: perception reports (1.0, 1.0, unknown). The policy passes through if one runs; without one the
    arm holds (default) or the controller drives (unknown_critic="controller"); a stale unknown is no critic."""
    unknown = (1.0, 1.0, True)
    assert critic_value(unknown, "engage") == 1.0 and critic_value((0.1, 0.2, True), "engage") == 1.0
    assert critic_unknown(unknown) and not critic_unknown((1.0, 1.0)) and not critic_unknown((0.2, 0.3, False))
    arb = Arbiter(ArbiterConfig(), DT)
    target = HOME + 0.01
    d, q, v = arb.decide(_obs(1.0, "engage", target, unknown))
    assert d is Decision.POLICY and np.array_equal(q, target) and v == 1.0
    assert arb.decide(_obs(1.0, "engage", None, unknown)) == (Decision.HOLD, None, 1.0)
    assert arb.decide(_obs(1.0, critic=unknown, stamp=1.0 - 4 * DT))[0] is Decision.CONTROLLER  # stale
    lenient = Arbiter(ArbiterConfig(unknown_critic="controller"), DT)
    assert lenient.decide(_obs(1.0, "engage", None, unknown))[0] is Decision.CONTROLLER
    with pytest.raises(ValueError, match="unknown_critic"):
        ArbiterConfig(unknown_critic="ignore")
    # the whole pipeline: with a goal and no policy, an unknown critic holds the last command; a known one resumes
    core = Core()
    core.set_goal(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0)))
    q, _ = run_ideal(core, HOME, 3)
    held = core.step(1.0, q, 1.0, critic=unknown, critic_stamp=1.0)
    assert held.controller == "hold" and np.array_equal(held.q_cmd_rad, q)
    assert [e[:2] for e in held.events] == [("warn", "critic_unknown_hold")]
    again = core.step(1.02, q, 1.02, critic=unknown, critic_stamp=1.02)
    assert again.controller == "hold" and np.array_equal(again.q_cmd_rad, q) and not again.events
    moving = core.step(1.04, q, 1.04, critic=(0.1, 0.1, False), critic_stamp=1.04)
    assert moving.controller == "ik" and not np.allclose(moving.q_cmd_rad, q)
    assert [e[:2] for e in moving.events] == [("info", "critic_unknown_resume")]
    policy_q = moving.q_cmd_rad + np.array([0.01, 0, 0, 0, 0, 0])
    out = core.step(1.06, moving.q_cmd_rad, 1.06, policy_q, 1.06, unknown, 1.06)
    assert out.controller == "policy" and np.allclose(out.q_cmd_rad, policy_q)


def test_refine_seeds_the_ik_with_the_policy_and_lands_on_the_nominal_line(kin):
    """V < threshold: the result is the nominal law's intermediate pose, whatever (nearby) seed the policy gave."""
    nominal = NominalIk(NominalConfig(), DT, kin=kin)
    nominal.set_goal(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0)))
    T_step = nominal.intermediate_target(HOME)
    seed = HOME + np.array([0.02, -0.01, 0.01, 0.0, 0.01, 0.0])
    assert np.linalg.norm(kin.fk(seed)[:3, 3] - T_step[:3, 3]) > 5e-3  # the seed alone is off by mm
    q_refined = nominal.solve(seed, HOME)
    assert np.linalg.norm(kin.fk(q_refined)[:3, 3] - T_step[:3, 3]) < 1e-5


def test_observation_holds_only_declared_inputs():
    calls = []

    def ground_truth():
        calls.append(1)
        return Stamped(("box",), 0.0)

    plain = ObservationBuilder().build(0.0, CommandState(), sources={"ground_truth": ground_truth})
    with pytest.raises(UndeclaredInput, match="ground_truth"):
        plain.input("ground_truth")
    assert calls == []  # an undeclared input is never even computed
    privileged = ObservationBuilder({"ground_truth"}).build(0.0, CommandState(), sources={"ground_truth": ground_truth})
    assert privileged.input("ground_truth").value == ("box",) and calls == [1]
    assert ObservationBuilder({"voxels"}).build(0.0, CommandState()).input("voxels") is None  # not arrived
    with pytest.raises(ValueError, match="unknown perception input"):
        ObservationBuilder({"x-ray"})


def test_registry_names_real_controllers_only():
    assert registry.names() == ["apf", "mppi", "nominal", "ours"]
    assert registry.spec("nominal").needs == frozenset() and not registry.spec("nominal").requires_policy
    assert registry.spec("apf").needs == {"ground_truth"} and not registry.spec("apf").requires_policy
    ours = registry.spec("ours")
    assert ours.needs == {"latent", "critic"} and ours.requires_policy
    with pytest.raises(ValueError, match="known: \\['apf', 'mppi', 'nominal', 'ours'\\]"):
        registry.spec("end_to_end")
    for name in registry.names():
        pipe = make_pipeline(name)
        assert isinstance(pipe, ControlPipeline) and pipe.controller.name == name
        assert pipe.arbiter.requires_policy == registry.spec(name).requires_policy
        assert set(registry.ACTIVE_LABELS) >= {"ik", "policy", "hold", pipe.controller.active}


def test_ours_holds_unless_policy_target_and_critic_are_fresh(kin):
    """``ours`` (requires_policy): the arbiter's switch with both fresh; without either the arm holds (never the
    nominal law blindly, never a policy step without a critic), one event on the way in and one on the way out."""
    core = Core(controller="ours")
    core.set_goal(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0)))
    q = HOME.copy()
    out = core.step(0.0, q, 0.0)  # the first tick: a command to hold at, nothing else
    assert out.controller == "hold" and np.array_equal(out.q_cmd_rad, HOME)
    assert ("warn", "policy_stale_hold") in [e[:2] for e in out.events]
    assert "no policy target" in next(m for _, k, m in out.events if k == "policy_stale_hold")

    def tick(t, policy=True, critic=(0.1, 0.1), p_stamp=None, c_stamp=None):
        nonlocal q
        o = core.step(t, q, t, q + 0.002 if policy else None, t if p_stamp is None else p_stamp,
                      critic, t if c_stamp is None else c_stamp)
        q = o.q_cmd_rad
        return o

    out = tick(0.02)
    assert out.controller == "ik" and not np.array_equal(q, HOME)  # V < 0.8: refined toward the goal
    assert [e[:2] for e in out.events] == [("info", "policy_stale_resume")]
    assert tick(0.04, critic=(0.95, 0.1)).controller == "policy"
    assert tick(0.06, critic=(1.0, 1.0, True)).controller == "policy"  # unknown = 1.0: the policy passes
    for t, kw, why in ((0.08, dict(policy=False), "no policy target"),
                       (0.10, dict(p_stamp=0.10 - 4 * DT), "policy target 80 ms old"),
                       (0.12, dict(critic=None), "no critic"),
                       (0.14, dict(c_stamp=0.14 - 4 * DT), "critic 80 ms old"),
                       (0.16, dict(policy=False, critic=(1.0, 1.0, True)), "no policy target")):
        held = q.copy()
        out = tick(t, **kw)
        assert out.controller == "hold" and np.array_equal(out.q_cmd_rad, held), (t, kw)
        assert [e[:2] for e in out.events] == [("warn", "policy_stale_hold")], out.events
        assert why in out.events[0][2]
        assert [e[:2] for e in tick(t + 0.01).events] == [("info", "policy_stale_resume")]
    assert not tick(0.2).events  # fresh and moving: no event
    # "nominal" keeps driving without a policy, as before
    nominal = Core()
    nominal.set_goal(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0)))
    _, outs = run_ideal(nominal, HOME, 3)
    assert [o.controller for o in outs] == ["ik"] * 3


def test_switching_every_tick_between_refine_and_policy_keeps_the_limits(kin):
    """The critic crossing 0.8 every tick, the policy pulling elsewhere (0.1 rad residuals, of random sign): the
    commands alternate between the IK refinement and the raw policy target, and the safety filter (the last
    stage) still bounds joint speed by 0.8 x the limit and TCP speed by 0.5 m/s at every tick."""
    core = Core(PipelineConfig(arbiter=ArbiterConfig(release_ticks=0)), controller="ours")  # memoryless: a switch
    core.set_goal(Goal((0.35, -0.4, 0.15), (np.pi, 0.0, 0.0)))  # every tick (with the release it stays policy)
    rng = np.random.default_rng(3)
    q, qs, active = HOME.copy(), [HOME.copy()], []
    for k in range(150):
        t = k * DT
        policy = q + rng.choice([-0.1, 0.1], 6)
        out = core.step(t, q, t, policy, t, (0.9, 0.0) if k % 2 else (0.1, 0.0), t)
        q = out.q_cmd_rad
        qs.append(q.copy())
        active.append(out.controller)
    assert active == ["ik", "policy"] * 75
    qs = np.array(qs)
    dq = np.abs(np.diff(qs, axis=0)) / DT
    assert np.all(dq <= 0.8 * INDY7.vmax_rad_s + 1e-9), dq.max(axis=0)
    p = np.array([kin.tcp_position(x) for x in qs])
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / DT
    assert np.all(v <= INDY7.tcp_speed_max_m_s + 1e-6), v.max()
    assert v.max() > 0.1  # it did move (a test that cannot pass by holding)


def test_controller_returning_none_holds():
    core = Core()
    core.set_goal(Goal((0.5, 0.2, 0.3), (np.pi, 0.0, 0.0)))
    run_ideal(core, HOME, 3)
    q_last = core.q_cmd.copy()
    core.pipe.controller.act = lambda obs, q_ref: None  # e.g. a perception input it needs is stale
    out = core.step(1.0, q_last, 1.0)
    assert out.controller == "hold" and np.array_equal(out.q_cmd_rad, q_last)
