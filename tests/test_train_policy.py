"""Policy training (P3O): GAE and cost-GAE against hand-computed values, the P3O loss on a hand-built batch,
the MDP's observation layout, the model file, and a toy-scale run that resumes and exports."""

import json
import math

import pytest
import torch
from cobotguard.learn.policy import Actor, PolicyConfig, load_policy, obs_dim, policy_observation, save_policy
from cobotguard_train.policy.algorithm import adapt_lr, gae, gaussian_kl, p3o_loss


def test_gae_hand_computed():
    g, lam = 0.9, 0.5
    r = torch.tensor([[1.0], [0.0], [2.0]])  # (T=3, E=1)
    v = torch.tensor([[0.5], [1.0], [0.2]])
    last = torch.tensor([0.4])
    done = torch.zeros(3, 1, dtype=torch.bool)
    adv, ret = gae(r, v, done, last, g, lam)
    d2 = 2.0 + g * 0.4 - 0.2
    d1 = 0.0 + g * 0.2 - 1.0
    d0 = 1.0 + g * 1.0 - 0.5
    a2 = d2
    a1 = d1 + g * lam * a2
    a0 = d0 + g * lam * a1
    assert torch.allclose(adv.flatten(), torch.tensor([a0, a1, a2]))
    assert torch.allclose(ret, adv + v)
    # an episode ending at t = 1: no bootstrap and no advantage flows across it
    done = torch.tensor([[False], [True], [False]])
    adv, _ = gae(r, v, done, last, g, lam)
    assert torch.isclose(adv[1, 0], torch.tensor(0.0 - 1.0))
    assert torch.isclose(adv[0, 0], torch.tensor(d0 + g * lam * (0.0 - 1.0)))


def test_cost_gae_per_head_matches_single():
    """Multi-head costs (T, E, K): each head equals the single-head computation on its column."""
    torch.manual_seed(0)
    c = (torch.rand(5, 3, 4) < 0.3).float()
    v = torch.rand(5, 3, 4)
    last = torch.rand(3, 4)
    done = torch.rand(5, 3) < 0.2
    adv, ret = gae(c, v, done, last, 0.97, 0.95)
    for k in range(4):
        a_k, r_k = gae(c[..., k], v[..., k], done, last[:, k], 0.97, 0.95)
        assert torch.allclose(adv[..., k], a_k) and torch.allclose(ret[..., k], r_k)


def test_p3o_loss_hand_built_batch():
    """Two samples, one cost: the clipped reward surrogate and the ReLU penalty by hand."""
    old = torch.zeros(2)
    logp = torch.log(torch.tensor([1.5, 0.5]))  # ratios 1.5 and 0.5
    adv = torch.tensor([1.0, -1.0])
    cadv = torch.tensor([[2.0], [1.0]])
    J = torch.tensor([10.0])
    eps = torch.tensor([0.0])
    g, clip, kappa = 0.9, 0.2, 2.0
    t = p3o_loss(logp, old, adv, cadv, J, eps, kappa, g, clip)
    # reward: min(r A, clip(r) A): sample 0: min(1.5, 1.2) = 1.2; sample 1: min(-0.5, -0.8) = -0.8
    assert math.isclose(t.surrogate.item(), -(1.2 - 0.8) / 2, rel_tol=1e-6)
    # cost (pessimistic): max(r Ac, clip(r) Ac): sample 0: max(3.0, 2.4) = 3.0; sample 1: max(0.5, 0.8) = 0.8
    cs = (3.0 + 0.8) / 2
    viol = (1 - g) * (10.0 - 0.0)
    assert math.isclose(t.cost_surrogates.item(), cs, rel_tol=1e-6)
    assert math.isclose(t.penalty.item(), kappa * max(0.0, cs + viol), rel_tol=1e-6)
    assert math.isclose(t.loss.item(), t.surrogate.item() + t.penalty.item(), rel_tol=1e-6)
    # a satisfied constraint with a negative surrogate costs nothing (the ReLU), and the delay drops it
    t2 = p3o_loss(logp, old, adv, -cadv, torch.tensor([0.0]), torch.tensor([5.0]), kappa, g, clip)
    assert t2.penalty.item() == 0.0
    t3 = p3o_loss(logp, old, adv, cadv, J, eps, kappa, g, clip, penalize=False)
    assert t3.penalty.item() == 0.0 and math.isclose(t3.loss.item(), t.surrogate.item(), rel_tol=1e-6)


def test_kl_and_adaptive_lr():
    mu = torch.zeros(4, 6)
    std = torch.ones(4, 6)
    assert gaussian_kl(mu, std, mu, std).item() == pytest.approx(0.0, abs=1e-7)
    assert gaussian_kl(mu, std, mu + 1.0, std).item() == pytest.approx(6 * 0.5)
    assert adapt_lr(1e-3, 0.05, 0.01) == pytest.approx(1e-3 / 1.5)
    assert adapt_lr(1e-3, 0.001, 0.01) == pytest.approx(1.5e-3)
    assert adapt_lr(1e-3, 0.01, 0.01) == 1e-3


def test_observation_layout_and_model_file(tmp_path):
    from cobotguard.learn.checkpoint import CheckpointError

    B, L = 3, 128
    R = torch.eye(3).expand(B, 3, 3)
    obs = policy_observation(torch.zeros(B, 3, 6), torch.ones(B, 6), torch.full((B, L), 2.0), torch.zeros(B, 3), R,
                             torch.ones(B, 3), R, torch.tensor([True, False, True]), torch.zeros(B, 3),
                             torch.zeros(B, 3))
    assert obs.shape == (B, obs_dim(L))
    assert torch.all(obs[:, 18:24] == 1.0) and torch.all(obs[:, 24:24 + L] == 2.0)
    assert obs[:, 24 + L + 18].tolist() == [1.0, 0.0, 1.0]  # mode after goal and TCP poses
    actor = Actor(PolicyConfig()).eval()
    actor.norm.update(torch.randn(64, obs_dim(L)))
    save_policy(tmp_path / "p.pt", actor, {"perception_sha256": "x"})
    loaded, info = load_policy(tmp_path / "p.pt")
    assert info["perception_sha256"] == "x"
    x = torch.randn(5, obs_dim(L))
    with torch.no_grad():
        assert torch.allclose(actor(x), loaded(x))
    assert float(loaded.residual(torch.full((1, 6), 100.0)).max()) == pytest.approx(0.05 * 2.0)
    (tmp_path / "bad.pt").write_bytes(b"nope")
    for bad in (tmp_path / "bad.pt", tmp_path / "missing.pt"):
        with pytest.raises(CheckpointError, match=bad.name):
            load_policy(bad)


@pytest.mark.slow
def test_toy_run_with_frozen_perception_resumes_and_exports(tmp_path):
    from cobotguard.learn.perception import PerceptionNet, save_model
    from cobotguard_train.policy.train import PolicyTrainConfig, train

    save_model(tmp_path / "perc.pt", PerceptionNet(), {"camera_stride": 8.0, "camera_period_steps": 3})
    cfg = PolicyTrainConfig(out_dir=tmp_path / "run", perception=tmp_path / "perc.pt", num_envs=4, steps_per_env=4,
                            iterations=2, device="cpu", bc_iterations=2, constraint_delay=1, checkpoint_every=1)
    train(cfg, progress=False)
    rows = [json.loads(x) for x in (tmp_path / "run" / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2]
    assert rows[0]["bc_weight"] > 0 and rows[1]["penalty"] >= 0 and "J_collision" in rows[1]
    train(PolicyTrainConfig(**{**cfg.__dict__, "iterations": 3}), progress=False)  # resumes at 2
    rows = [json.loads(x) for x in (tmp_path / "run" / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    actor, info = load_policy(tmp_path / "run" / "policy.pt")
    assert info["iterations"] == 3 and info["perception_sha256"] and actor.cfg.latent_dim == 128


@pytest.mark.slow
def test_init_from_fine_tunes_a_student_after_the_critic_warmup(tmp_path):
    """``init_from``: the run starts as the given student (same actions), its actor stays put during the critic
    warm-up while the critics learn, then moves; a student of another perception model is refused."""
    from cobotguard.learn.checkpoint import file_sha256
    from cobotguard.learn.perception import PerceptionNet, save_model
    from cobotguard_train.policy.train import PolicyTrainConfig, PolicyTrainer

    torch.manual_seed(0)
    save_model(tmp_path / "perc.pt", PerceptionNet(), {"camera_stride": 8.0, "camera_period_steps": 3})
    student = Actor(PolicyConfig(hidden=(32, 32))).eval()
    student.norm.update(torch.randn(64, obs_dim(128)))
    save_policy(tmp_path / "student.pt", student, {"perception_sha256": file_sha256(tmp_path / "perc.pt")})
    cfg = PolicyTrainConfig(out_dir=tmp_path / "run", perception=tmp_path / "perc.pt", num_envs=4, steps_per_env=4,
                            iterations=3, device="cpu", bc_iterations=0, constraint_delay=0,
                            init_from=tmp_path / "student.pt", critic_warmup_iterations=1)
    tr = PolicyTrainer(cfg)
    assert tr.ac.actor.cfg.hidden == (32, 32)  # the student's architecture, not cfg.policy's
    x = torch.randn(5, obs_dim(128))
    with torch.no_grad():
        assert torch.allclose(tr.ac.actor(x), student(x))
    before = [p.detach().clone() for p in tr.ac.actor.net.parameters()]
    critic = [p.detach().clone() for p in tr.ac.value.parameters()]
    tr.train_iteration()  # warm-up: critics only
    assert all(torch.equal(a, b) for a, b in zip(before, tr.ac.actor.net.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(critic, tr.ac.value.parameters()))
    tr.train_iteration()
    assert not all(torch.equal(a, b) for a, b in zip(before, tr.ac.actor.net.parameters()))
    small = PolicyTrainer(PolicyTrainConfig(**{**cfg.__dict__, "out_dir": tmp_path / "run2", "init_std": 0.3}))
    assert torch.allclose(small.ac.std(cfg.min_std, cfg.max_std), torch.full((6,), 0.3))
    save_policy(tmp_path / "other.pt", student, {"perception_sha256": "0" * 64})
    with pytest.raises(ValueError, match="another perception model"):
        PolicyTrainer(PolicyTrainConfig(**{**cfg.__dict__, "init_from": tmp_path / "other.pt"}))


def test_bc_warm_start_fits_the_nominal_action(tmp_path):
    """No perception (latent_dim 0), empty scenes: repeated updates on one rollout pull the actor's mean toward
    the nominal controller's action at the visited states (a broken sign or a detached term would not)."""
    from cobotguard_train.policy.train import PolicyTrainConfig, PolicyTrainer

    torch.manual_seed(0)
    cfg = PolicyTrainConfig(out_dir=tmp_path, task="empty", perception=None, num_envs=32, steps_per_env=16,
                            iterations=1, device="cpu", bc_iterations=1000, constraint_delay=100)
    tr = PolicyTrainer(cfg)
    d, stats = tr.rollout()
    assert d["u_nominal"].shape == (16, 32, 6) and stats["sim_s"] > 0
    losses = [tr.update(d)["loss_bc"] for _ in range(25)]
    assert losses[-1] < 0.6 * losses[0]


def test_batched_ours_switch_and_rl_only(tmp_path):
    """The batched deployed stack: at threshold 0 every tick passes the policy through (its action is exactly
    the actor's residual), above 1 none does (the IK refines every target); the report names the models."""
    from cobotguard.learn.perception import PerceptionNet, save_model
    from cobotguard_train.eval_batched import BatchedEvalArgs, BatchedOurs, evaluate
    from cobotguard_train.sim.config import TASKS
    from cobotguard_train.sim.env import BatchedSim
    from cobotguard_train.sim.nominal import BatchedNominal

    torch.manual_seed(0)
    save_model(tmp_path / "perc.pt", PerceptionNet(), {"camera_stride": 8.0, "camera_period_steps": 3})
    actor = Actor(PolicyConfig()).eval()
    with torch.no_grad():
        actor.net[-1].bias.fill_(0.5)  # a policy that pulls every joint: the two paths differ
    save_policy(tmp_path / "pol.pt", actor, {})
    reports = {}
    for thr in (0.0, 1.01):
        reports[thr] = evaluate(BatchedEvalArgs(controller="ours", mode="protective", episodes=2, batch=2,
                                                device="cpu", episode_s=0.1, perception=str(tmp_path / "perc.pt"),
                                                policy=str(tmp_path / "pol.pt"), critic_threshold=thr),
                                progress=False)
    assert reports[0.0]["policy_tick_share"] == 1.0 and reports[1.01]["policy_tick_share"] == 0.0
    assert reports[0.0]["perception"] == ["critic", "latent"]
    sim = BatchedSim(TASKS["default"], 2, "cpu")
    perception = PerceptionNet().eval()
    st = sim.reset_aligned(torch.Generator().manual_seed(1))
    a_rl = BatchedOurs(sim, perception, actor, BatchedNominal(sim.kin), 0.0)(sim, st)
    assert torch.allclose(a_rl, actor.residual(torch.full((2, 6), 0.5)), atol=1e-4)
    a_ik = BatchedOurs(sim, perception, actor, BatchedNominal(sim.kin), 1.01)(sim, st)
    assert not torch.allclose(a_ik, a_rl, atol=1e-3)
