"""The robot side's command guards (``cobotguard.robot.guards``): jump guard and reset grace, no bus."""

import numpy as np
import pytest
from cobotguard.robot.guards import CommandGuard, GuardConfig

Q0 = np.array([0.0, -0.3, 1.2, 0.0, 1.5, 0.0])


def test_small_steps_pass_and_a_jump_is_refused_with_its_size():
    g = CommandGuard(GuardConfig(max_jump_rad=0.2, reset_grace_s=1.0), now_s=0.0)
    assert g.check(Q0 + 0.2, Q0, now_s=5.0).accept  # at the limit: accepted
    v = g.check(Q0 + [0, 0, 0.35, 0, 0, 0], Q0, now_s=5.0)
    assert not v.accept and not v.quiet
    assert "jumps 0.350 rad" in v.reason and "limit 0.2 rad" in v.reason
    assert not g.check(Q0 - [0.21, 0, 0, 0, 0, 0], Q0, now_s=5.0).accept  # either direction, any joint


def test_refusals_are_quiet_only_within_the_grace_after_a_reset():
    g = CommandGuard(GuardConfig(reset_grace_s=1.0), now_s=10.0)
    far = Q0 + 0.5
    assert g.check(far, Q0, now_s=10.9).quiet  # just after the start
    assert not g.check(far, Q0, now_s=11.1).quiet
    g.reset(now_s=20.0)  # an episode reset moved the robot
    v = g.check(far, Q0, now_s=20.5)
    assert not v.accept and v.quiet  # still refused: quiet does not mean accepted
    assert not g.check(far, Q0, now_s=21.0).quiet


def test_config_is_validated():
    with pytest.raises(ValueError, match="max_jump_rad"):
        GuardConfig(max_jump_rad=0.0)
    with pytest.raises(ValueError, match="reset_grace_s"):
        GuardConfig(reset_grace_s=-1.0)


def test_a_target_outside_the_joint_limits_is_refused_never_clamped_and_never_quiet():
    from cobotguard.robot.table import INDY7

    g = CommandGuard(GuardConfig(reset_grace_s=10.0), now_s=0.0)
    near = INDY7.upper_rad - 0.01
    assert g.check(near, near - 0.05, now_s=0.5).accept  # inside, within the jump limit
    beyond = near.copy()
    beyond[5] = INDY7.upper_rad[5] + 0.005  # 5 mrad past joint5's +215 deg: a small step, still refused
    v = g.check(beyond, near, now_s=0.5)
    assert not v.accept and not v.quiet and v.kind == "joint_limit" and "joint5" in v.reason
    low = INDY7.lower_rad.copy()
    low[0] -= 1e-6
    assert g.check(low, INDY7.lower_rad, now_s=5.0).kind == "joint_limit"
    assert g.check(INDY7.lower_rad, INDY7.lower_rad + 0.1, now_s=5.0).accept  # the limit itself is inside
    assert g.check(Q0 + 0.5, Q0, now_s=5.0).kind == "joint_command_jump"
