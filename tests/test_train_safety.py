"""Train-deploy parity of the safety filter: the batched torch filter equals the ik service's on random
requests (inside and beyond the joint, joint-speed and TCP-speed limits, and non-finite ones)."""

import numpy as np
import torch
from cobotguard.control.kinematics import ArmKinematics
from cobotguard.control.safety import SafetyFilter, SafetyLimits
from cobotguard.robot.table import INDY7
from cobotguard_train.sim.kinematics import TorchKinematics
from cobotguard_train.sim.safety import BatchedSafetyFilter

DT = 0.02


def test_batched_filter_equals_the_deployed_filter():
    rng = np.random.default_rng(11)
    kin = ArmKinematics()
    ref = SafetyFilter(SafetyLimits.from_robot(INDY7, DT), kin.tcp_position)
    n = 200
    q_prev = np.clip(np.asarray(INDY7.q_home_rad) + rng.uniform(-1.0, 1.0, (n, 6)), kin.lower, kin.upper)
    scale = rng.choice([0.005, 0.03, 0.2, 1.0], size=(n, 1))  # within, around and far beyond one tick's limits
    q_req = q_prev + scale * rng.uniform(-1, 1, (n, 6))
    q_req[::17] = INDY7.upper_rad + 0.1  # beyond the joint limits
    q_req[5::23, 2] = np.nan  # non-finite -> hold
    batched = BatchedSafetyFilter(TorchKinematics(dtype=torch.float64), DT)
    q_t, flags = batched(torch.tensor(q_prev), torch.tensor(q_req))
    kinds = {"joint": 0, "tcp": 0, "rejected": 0}
    for i in range(n):
        q_ref, rep = ref.apply(q_prev[i], q_req[i])
        assert np.abs(q_ref - q_t[i].numpy()).max() < 1e-9, i
        assert bool(flags["rejected"][i]) == rep.rejected
        if not rep.rejected:
            assert bool(flags["joint_speed_scaled"][i]) == rep.joint_speed_scaled
            assert bool(flags["tcp_speed_scaled"][i]) == rep.tcp_speed_scaled
        kinds["joint"] += rep.joint_speed_scaled
        kinds["tcp"] += rep.tcp_speed_scaled
        kinds["rejected"] += rep.rejected
    assert all(v > 0 for v in kinds.values()), kinds  # every branch was exercised


def test_batched_levels_equal_plain_bisection_bit_for_bit():
    """The level-batched bisection replays the deployed one exactly: same lo to the bit, for any split of the
    20 halvings into passes, on large random steps where the TCP test need not be monotone in the scale."""
    import torch
    from cobotguard_train.sim.kinematics import TorchKinematics
    from cobotguard_train.sim.safety import BatchedSafetyFilter

    kin = TorchKinematics()
    g = torch.Generator().manual_seed(3)
    q_prev = kin.q_home + 0.8 * (torch.rand(512, 6, generator=g) - 0.5)
    q_req = q_prev + 3.0 * (torch.rand(512, 6, generator=g) - 0.5)
    ref = BatchedSafetyFilter(kin, 0.02, levels_per_pass=1)  # one halving per pass: the plain loop
    out_ref, flags = ref(q_prev, q_req)
    assert int(flags["tcp_speed_scaled"].sum()) > 100
    for levels in (2, 5, 7):
        out, _ = BatchedSafetyFilter(kin, 0.02, levels_per_pass=levels)(q_prev, q_req)
        assert torch.equal(out, out_ref), levels
