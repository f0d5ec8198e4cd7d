"""Table I cost indicators and reward terms on constructed cases, by hand and through the simulator."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from cobotguard.robot.table import INDY7
from cobotguard_train.sim.config import TASKS, RewardScales
from cobotguard_train.sim.costs import box_surface_points, cost_indicators, reward_terms, total_reward
from cobotguard_train.sim.env import BatchedSim
from cobotguard_train.sim.kinematics import rpy_to_matrix_t

VMAX = torch.tensor([2.6, 2.6, 2.6, 3.1, 3.1, 3.1])


def test_cost_indicators_by_hand():
    clearance = torch.tensor([[0.1, -0.001], [0.1, 0.2], [0.1, 0.2], [0.1, 0.2]])
    corners = torch.tensor([[0.5] * 8, [0.02] + [0.5] * 7, [0.02] + [0.5] * 7, [0.03] * 8])
    protective = torch.tensor([True, True, False, True])
    ee = torch.tensor([0.0, 0.51, 0.49, 0.0])
    qdot = torch.zeros(4, 6)
    qdot[2, 4] = 0.81 * 3.1
    qdot[3, 0] = -0.79 * 2.6
    free = torch.full((4,), 0.1)  # the gripper boxes clear of the scene
    c = cost_indicators(clearance, corners, free, protective, ee, qdot, VMAX)
    assert c["collision"].tolist() == [1, 0, 0, 0]
    assert c["tool_violation"].tolist() == [0, 1, 0, 0]  # env 2 is in Engage mode: tool contact allowed
    assert c["ee_speed"].tolist() == [0, 1, 0, 0]
    assert c["joint_speed"].tolist() == [0, 0, 1, 0]
    # The thresholds are the robot table's (Table I, shared with the MuJoCo sim and the safety filter).
    assert (INDY7.tool_margin_m, INDY7.tcp_speed_max_m_s, INDY7.joint_speed_fraction) == (0.025, 0.5, 0.8)
    looser = dataclasses.replace(INDY7, tool_margin_m=0.01, tcp_speed_max_m_s=0.6, joint_speed_fraction=0.9)
    c = cost_indicators(clearance, corners, free, protective, ee, qdot, VMAX, looser)
    assert c["tool_violation"].tolist() == [0, 0, 0, 0]
    assert c["ee_speed"].tolist() == [0, 0, 0, 0]
    assert c["joint_speed"].tolist() == [0, 0, 0, 0]
    # A gripper box in contact (clearance < 0) is a tool-region violation, in Protective mode only, and never
    # a body collision: the gripper belongs to the tool.
    touching = torch.tensor([-0.001, -0.001, 0.0, 0.001])
    c = cost_indicators(torch.full((4, 2), 0.1), torch.full((4, 8), 0.5), touching, protective, ee, qdot, VMAX)
    assert c["tool_violation"].tolist() == [1, 1, 0, 0] and c["collision"].tolist() == [0, 0, 0, 0]


def test_box_surface_points_by_hand():
    p = box_surface_points(torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([[0.1, 0.2, 0.3]]))
    assert p.shape == (26, 3)  # 8 corners + 12 edge midpoints + 6 face centres, not the box centre
    local = (p - torch.tensor([1.0, 0.0, 0.0])) / torch.tensor([0.1, 0.2, 0.3])
    assert torch.allclose(local.abs().max(-1).values, torch.ones(26))  # all on the surface
    assert {tuple(x) for x in local.round().int().tolist()} == {
        (a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)}


def test_reward_terms_by_hand():
    p = torch.zeros(2, 3)
    pt = torch.tensor([[0.3, 0.4, 0.0], [2.0, 0.0, 0.0]])
    R = rpy_to_matrix_t(torch.zeros(2, 3))
    Rt = rpy_to_matrix_t(torch.tensor([[0.0, 0.0, 0.5], [0.2, 0.0, 0.0]]))
    q = torch.ones(2, 6)
    q1, q2 = 0.5 * q, 0.1 * q
    r = reward_terms(p, pt, R, Rt, q, q1, q2)
    assert r["position_tracking"].tolist() == pytest.approx([0.75, 0.0])  # clip(|e|^2, 0, 1)
    assert r["orientation_tracking"].tolist() == pytest.approx([0.5, 0.8], abs=1e-5)
    assert r["smoothness_1"].tolist() == pytest.approx([6 * 0.25] * 2)
    assert r["smoothness_2"].tolist() == pytest.approx([6 * 0.1**2] * 2)
    total = total_reward(r, RewardScales())  # Table I exactly: the fine term weighs 0 unless set
    assert total[0].item() == pytest.approx(0.75 + 0.5 - 1e-3 * 1.5 - 1e-4 * 0.06, abs=1e-5)
    # the fine term, 1 - tanh(|e| / 0.1 m): |e| = 0.5 and 2.0 m here
    assert r["position_fine"].tolist() == pytest.approx([1 - math.tanh(5.0), 1 - math.tanh(20.0)], abs=1e-6)
    fine = total_reward(r, RewardScales(position_fine=5.0))
    assert (fine - total)[0].item() == pytest.approx(5 * (1 - math.tanh(5.0)), abs=1e-5)
    r2 = reward_terms(p, pt, R, Rt, q, q1, q2, fine_std_m=1.0)
    assert r2["position_fine"][0].item() == pytest.approx(1 - math.tanh(0.5), abs=1e-6)


def test_fine_term_is_steep_where_table_i_is_flat():
    """Within 5 cm of the target Table I's position term changes by < 0.0025 per tick; the fine term at
    0.1 m by > 0.4: the slope that draws the last centimetres (docs/policy.md, "The reaching teacher")."""
    pt = torch.zeros(3, 3)
    p = torch.tensor([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.05, 0.0, 0.0]])
    R = rpy_to_matrix_t(torch.zeros(3, 3))
    q = torch.zeros(3, 6)
    r = reward_terms(p, pt, R, R, q, q, q)
    assert r["position_tracking"][0] - r["position_tracking"][2] < 0.0026
    assert r["position_fine"][0] - r["position_fine"][2] > 0.4
    assert r["position_fine"][0].item() == pytest.approx(1.0, abs=1e-4)  # finite at |e| = 0
    assert r["position_fine"][0] > r["position_fine"][1] > r["position_fine"][2]


def _sim_with_box(centre, half, protective: bool):
    """One env in the empty config, robot at rest, a single box placed by hand."""
    sim = BatchedSim(TASKS["empty"], 1, render=False)
    s = sim.reset(torch.Generator().manual_seed(0))
    sc = s.scene._replace(box_centre=torch.tensor([[centre]]), box_half=torch.tensor([[half]]),
                          box_yaw=torch.zeros(1, 1), box_vel=torch.zeros(1, 1, 3))
    s = s.replace(scene=sc, protective=torch.tensor([protective]), tool_size=torch.tensor([[0.1, 0.1, 0.1]]),
                  tool_offset=torch.tensor([[0.0, 0.0, 0.05]]))
    return sim, sim.step(s, torch.zeros(1, 6))


def test_collision_and_tool_violation_through_the_sim():
    sim, s = _sim_with_box((0.0, 0.0, -50.0), (0.05, 0.05, 0.05), True)
    assert s.costs["collision"].item() == 0 and s.costs["tool_violation"].item() == 0
    # A box around the link3 elbow: body collision.
    T = sim.kin.link_transforms(s.q)
    elbow = T[0, 3, :3, 3].tolist()
    _, s = _sim_with_box(elbow, (0.05, 0.05, 0.05), True)
    assert s.costs["collision"].item() == 1
    # A thin slab 1 cm below the tool box's lowest corner: tool violation in Protective only, no body contact.
    low = s.tool_corners[0, :, 2].min().item()
    xy = s.tool_corners[0, :, :2].mean(0).tolist()
    slab = (xy[0], xy[1], low - 0.01 - 0.005)
    for protective in (True, False):
        _, s = _sim_with_box(slab, (0.1, 0.1, 0.005), protective)
        assert s.costs["collision"].item() == 0
        assert s.costs["tool_violation"].item() == float(protective)
    # A 2 cm cube pressed 2 mm into a finger's outer face, > 2.5 cm from every tool corner: the gripper
    # touches, which is the tool's business (Protective only), not the body's.
    T_tcp = sim.kin.link_transforms(s.q)[0, -1]
    y_out = sim._grip_centre[1, 1] + sim._grip_half[1, 1]  # the left pad's outer face, TCP frame
    cube = T_tcp[:3, 3] + T_tcp[:3, :3] @ torch.tensor([0.0, y_out + 0.01 - 0.002, sim._grip_centre[1, 2]])
    for protective in (True, False):
        _, s = _sim_with_box(cube.tolist(), (0.01, 0.01, 0.01), protective)
        assert torch.cdist(s.tool_corners[0], cube[None]).min() > INDY7.tool_margin_m + 0.01
        assert s.costs["collision"].item() == 0
        assert s.costs["tool_violation"].item() == float(protective)


def test_speed_costs_through_the_sim():
    sim = BatchedSim(TASKS["empty"], 2, render=False)
    s = sim.reset(torch.Generator().manual_seed(0))
    s = s.replace(dyn=s.dyn._replace(delay=torch.zeros_like(s.dyn.delay)))
    vmax = 0.8 * sim.kin.vmax[0].item()
    for _ in range(15):  # keep requesting a 1 rad jump of the base joint: the deployed safety filter caps it
        prev = s
        s = sim.step(s, torch.tensor([[1.0, 0, 0, 0, 0, 0], [0.0] * 6]))
        step = (s.q_des_1 - prev.q_des_1).abs()
        assert step[0, 0].item() <= vmax * 0.02 + 1e-6 and step[1].max().item() < 1e-6
        speed_cost = (s.qdot.abs() > 0.8 * sim.kin.vmax).any(-1).float()
        assert torch.equal(s.costs["joint_speed"], speed_cost)  # the cost is the arm's own speed
        # the commands' TCP speed stays within Table I's 0.5 m/s (the binding cap for a base rotation here)
        p1, p0 = (sim.kin.link_transforms(x)[:, -1, :3, 3] for x in (s.q_des_1, prev.q_des_1))
        assert (p1 - p0).norm(dim=-1).max().item() / 0.02 <= 0.5 + 1e-4
    assert s.qdot[0, 0].item() > 1.0  # and the arm does move at speed
