"""The privileged teacher and its distillation (docs/policy.md): the teacher's ground-truth clearance features
against the scene SDF, a toy teacher run, its refusal by the deployed loader, a toy DAgger run that exports a
deployable student, the batched evaluator's teacher row, and the chunk driver resuming a distillation."""

import json
from pathlib import Path

import pytest
import torch
from cobotguard.learn.checkpoint import CheckpointError
from cobotguard.learn.perception import PerceptionNet, save_model
from cobotguard.learn.policy import _LATENT_AT, load_policy
from cobotguard_train.policy.task import (
    CLEARANCE_CLIP_M,
    N_CORNERS,
    privileged_feature_dim,
    privileged_features,
)
from cobotguard_train.sim.config import TASKS
from cobotguard_train.sim.env import BatchedSim
from cobotguard_train.sim.scene import scene_sdf


def test_privileged_features_match_the_scene_sdf():
    sim = BatchedSim(TASKS["default"], 6, "cpu", render=False, labels=False)
    gen = torch.Generator().manual_seed(3)
    st = sim.reset(gen)
    feats, clear = privileged_features(sim, st, None)
    kin = sim.kin
    links = kin.sphere_link.unique()
    L = links.numel()
    assert feats.shape == (6, privileged_feature_dim(kin)) == (6, 5 * (L + N_CORNERS))
    # Each link's clearance is its closest sphere's SDF minus the radius; each corner's is the SDF there.
    centres, radii = kin.spheres(kin.link_transforms(st.q))
    d = scene_sdf(st.scene, centres) - radii
    for i, link in enumerate(links):
        want = d[:, kin.sphere_link == link].min(-1).values.clamp(*CLEARANCE_CLIP_M)
        assert torch.allclose(clear[:, i], want, atol=1e-6)
    want_c = scene_sdf(st.scene, st.tool_corners).clamp(*CLEARANCE_CLIP_M)
    assert torch.allclose(clear[:, L:], want_c, atol=1e-6)
    # The gradients are the SDF's (autograd at the corners; central differences of 1 cm agree off edges).
    corners = st.tool_corners.clone().requires_grad_(True)
    (g_auto,) = torch.autograd.grad(scene_sdf(st.scene, corners).sum(), corners)
    g_feat = feats[:, (L + N_CORNERS) + 3 * L: 4 * (L + N_CORNERS)].reshape(6, N_CORNERS, 3)
    agree = (g_feat - g_auto).norm(dim=-1) < 0.05
    assert agree.float().mean() > 0.8
    assert ((g_feat.norm(dim=-1) - 1).abs() < 0.05).float().mean() > 0.8  # unit length off the SDF's kinks
    # The change since the last tick: zero without one, zero where an episode starts, else the difference.
    assert torch.all(feats[:, -(L + N_CORNERS):] == 0)
    st2 = sim.step(st, torch.full((6, 6), 0.02), gen, auto_reset=False)
    fresh = torch.tensor([True, False, False, False, False, True])
    feats2, clear2 = privileged_features(sim, st2, clear, fresh)
    change = feats2[:, -(L + N_CORNERS):]
    assert torch.all(change[fresh] == 0)
    assert torch.allclose(change[~fresh], (clear2 - clear)[~fresh])
    assert change[~fresh].abs().max() > 0


@pytest.mark.slow
def test_teacher_then_student_then_teacher_row(tmp_path):
    from cobotguard_train.eval_batched import BatchedEvalArgs, evaluate
    from cobotguard_train.policy.distill import DistillConfig, distill
    from cobotguard_train.policy.train import PolicyTrainConfig, train

    torch.manual_seed(0)
    train(PolicyTrainConfig(out_dir=tmp_path / "teacher", privileged=True, perception=tmp_path / "unused.pt",
                            num_envs=4, steps_per_env=4, iterations=2, device="cpu", bc_iterations=1,
                            constraint_delay=1), progress=False)
    teacher_file = tmp_path / "teacher" / "policy.pt"
    with pytest.raises(CheckpointError, match="privileged"):
        load_policy(teacher_file)  # the deployed loader never takes a teacher
    teacher, info = load_policy(teacher_file, allow_privileged=True)
    assert info["privileged"] and info["perception"] is None and teacher.cfg.latent_dim == privileged_feature_dim()

    save_model(tmp_path / "perc.pt", PerceptionNet(), {"camera_stride": 8.0, "camera_period_steps": 3})
    cfg = DistillConfig(teacher=teacher_file, perception=tmp_path / "perc.pt", out_dir=tmp_path / "student",
                        num_envs=4, steps_per_env=4, iterations=2, beta_iterations=1, device="cpu")
    distill(cfg, progress=False)
    rows = [json.loads(x) for x in (tmp_path / "student" / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2] and rows[0]["beta"] == 1.0 and rows[1]["beta"] == 0.0
    assert all(r["action_mse"] >= 0 for r in rows)
    student, sinfo = load_policy(tmp_path / "student" / "policy.pt")  # deployable
    assert student.cfg.latent_dim == 128 and sinfo["method"] == "dagger" and sinfo["teacher_sha256"]
    assert not sinfo.get("privileged")

    r = evaluate(BatchedEvalArgs(controller="ours", mode="protective", episodes=2, batch=2, device="cpu",
                                 episode_s=0.1, perception=str(tmp_path / "missing.pt"), policy=str(teacher_file),
                                 critic_threshold=0.0), progress=False)
    assert r["privileged_teacher"] and r["perception_model"] is None and r["policy_tick_share"] == 1.0
    # The ground-truth switch (a diagnostic): the policy drives only near obstacles, the IK elsewhere.
    r = evaluate(BatchedEvalArgs(controller="ours", mode="protective", episodes=4, batch=4, device="cpu",
                                 episode_s=0.3, perception=str(tmp_path / "missing.pt"), policy=str(teacher_file),
                                 oracle_switch_m=0.1), progress=False)
    assert r["oracle_switch_m"] == 0.1 and r["perception_model"] is None and r["policy_tick_share"] < 1.0
    with pytest.raises(ValueError, match="oracle_switch_m"):
        BatchedEvalArgs(controller="ours", oracle_switch_m=-1.0)


@pytest.mark.slow
def test_distill_chunks_resume_with_the_saved_teacher(tmp_path):
    """A resumed chunk given neither --teacher nor --perception trains on with the ones its chunk.json saved."""
    from cobotguard_train import device_chunk
    from cobotguard_train.policy.train import PolicyTrainConfig, train

    train(PolicyTrainConfig(out_dir=tmp_path / "teacher", privileged=True, num_envs=2, steps_per_env=2,
                            iterations=1, device="cpu", bc_iterations=1), progress=False)
    save_model(tmp_path / "perc.pt", PerceptionNet(), {"camera_stride": 8.0, "camera_period_steps": 3})
    a, b = tmp_path / "d1", tmp_path / "d2"
    tiny = json.dumps({"num_envs": 2, "steps_per_env": 2})
    assert device_chunk.main(["distill", "--minutes", "1e-6", "--out", str(a), "--device", "cpu", "--teacher",
                              str(tmp_path / "teacher" / "policy.pt"), "--perception", str(tmp_path / "perc.pt"),
                              "--set", tiny]) == 0
    assert device_chunk.main(["distill", "--minutes", "1e-6", "--resume", str(a), "--out", str(b),
                              "--device", "cpu"]) == 0
    saved = json.loads((b / "chunk.json").read_text())
    assert saved["teacher"] == str(tmp_path / "teacher" / "policy.pt") and saved["num_envs"] == 2
    rows = [json.loads(x) for x in (b / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2]


def test_critic_values_from_the_teacher_features_equal_the_direct_ones():
    """With the teacher's features computed, the critics' body and tool clearances come from them: the same
    numbers as evaluating the scene again."""
    from cobotguard.learn.policy import PolicyConfig
    from cobotguard_train.policy.task import PolicyTask

    gen = torch.Generator().manual_seed(5)
    task = PolicyTask(TASKS["default"], 6, torch.device("cpu"), PolicyConfig(latent_dim=privileged_feature_dim()),
                      None, gen, actor_input="privileged")
    for _ in range(3):
        task.step(torch.randn(6, 6, generator=gen))
        from_features = task.critic_obs[:, -4:-2]
        direct = task._privileged(task.state)[:, :2]
        assert torch.equal(from_features, direct)


def test_previous_action_input_is_the_measured_joint_step_or_the_executed_action():
    """``measured``: the actor's previous-action slot holds the last joint step over the action scale (what the
    policy service feeds), zeros on an episode's first tick; ``own`` and ``commanded``: the executed (clipped)
    action. A teacher's
    observation takes the executed action either way."""
    from cobotguard.learn.policy import DOF, JOINT_HISTORY, PolicyConfig, measured_action
    from cobotguard_train.policy.task import PolicyTask

    cfg = PolicyConfig(latent_dim=privileged_feature_dim())
    sl = slice(JOINT_HISTORY * DOF, (JOINT_HISTORY + 1) * DOF)
    gen = torch.Generator().manual_seed(3)
    measured = PolicyTask(TASKS["default"], 4, torch.device("cpu"), cfg, None, gen, actor_input="privileged",
                          previous_action="measured")
    assert torch.equal(measured.obs[:, sl], torch.zeros(4, DOF))  # the first tick repeats one state
    u = 3.0 * torch.randn(4, DOF, generator=gen)  # beyond the clip
    measured.step(u)
    st = measured.state
    step = measured_action(cfg, st.q_hist[:, 0], st.q_hist[:, 1])
    assert step.abs().max() > 1e-3 and torch.allclose(measured.obs[:, sl], step)
    assert not torch.allclose(step, u.clamp(-cfg.action_clip, cfg.action_clip), atol=1e-3)

    own = PolicyTask(TASKS["default"], 4, torch.device("cpu"), cfg, None, torch.Generator().manual_seed(3),
                     actor_input="privileged", previous_action="own", teacher_obs=True)
    own.step(u)
    assert torch.equal(own.obs[:, sl], u.clamp(-cfg.action_clip, cfg.action_clip))
    assert torch.equal(own.teacher_obs[:, sl], own.obs[:, sl])
    # commanded: the last command's residual; in training the policy computed every command, so it is the
    # executed action
    commanded = PolicyTask(TASKS["default"], 4, torch.device("cpu"), cfg, None, torch.Generator().manual_seed(3),
                           actor_input="privileged", previous_action="commanded")
    commanded.step(u)
    assert torch.equal(commanded.obs[:, sl], own.obs[:, sl])
    with pytest.raises(ValueError, match="previous_action"):
        PolicyTask(TASKS["default"], 2, torch.device("cpu"), cfg, None, gen, actor_input="privileged",
                   previous_action="teacher")


def _toy_teacher_and_perception():
    from cobotguard.learn.perception import PerceptionConfig
    from cobotguard.learn.policy import Actor, PolicyConfig

    torch.manual_seed(1)
    n = privileged_feature_dim()
    teacher = Actor(PolicyConfig(latent_dim=n, hidden=(32, 16)))
    with torch.no_grad():  # a teacher whose output depends on its input (a fresh actor's last layer is ~0)
        teacher.net[-1].weight.normal_()
        teacher.norm.mean.normal_()
        teacher.norm.var.uniform_(0.5, 2.0)
    perception = PerceptionNet(PerceptionConfig(clearance_dim=n, latent_dim=16, critic_hidden=24)).eval()
    return teacher, perception


def test_clearance_student_is_the_teacher_on_the_predicted_features(tmp_path):
    """The student's front feeds the teacher's MLP what the perception model's clearance head predicts from the
    latent and the proprioception (taken from the observation itself): the student equals the teacher on the
    observation whose latent slot holds those features, survives the policy file, and its front is frozen."""
    from cobotguard.learn.perception import proprio_vector
    from cobotguard.learn.policy import obs_dim, policy_observation, save_policy
    from cobotguard_train.policy.distill import clearance_student
    from cobotguard_train.sim.clearance import feature_scale

    teacher, perception = _toy_teacher_and_perception()
    student = clearance_student(teacher, perception)
    assert student.cfg.obs_dim == obs_dim(16) and student.cfg.clearance_input == teacher.cfg.latent_dim
    assert not any(p.requires_grad for p in student.front.parameters())
    B = 5
    g = torch.Generator().manual_seed(2)
    q = torch.randn(B, 3, 6, generator=g)
    u, latent = torch.randn(B, 6, generator=g), torch.randn(B, 16, generator=g)
    goal_p, tcp_p = torch.randn(B, 3, generator=g), torch.randn(B, 3, generator=g)
    goal_R = torch.linalg.qr(torch.randn(B, 3, 3, generator=g))[0]
    tcp_R = torch.linalg.qr(torch.randn(B, 3, 3, generator=g))[0]
    prot = torch.tensor([True, False, True, False, True])
    size, off = torch.rand(B, 3, generator=g), torch.rand(B, 3, generator=g)
    with torch.no_grad():
        feats = perception.clearance(latent, proprio_vector(q, goal_p, goal_R, prot, size, off))
        feats = feats * feature_scale(teacher.cfg.latent_dim // 5)
        want = teacher(policy_observation(q, u, feats, goal_p, goal_R, tcp_p, tcp_R, prot, size, off))
        got = student(policy_observation(q, u, latent, goal_p, goal_R, tcp_p, tcp_R, prot, size, off))
    assert want.abs().max() > 0.1
    assert torch.allclose(got, want, atol=1e-5)
    save_policy(tmp_path / "s.pt", student, {"student_input": "clearance"})
    loaded, _ = load_policy(tmp_path / "s.pt")
    with torch.no_grad():
        again = loaded(policy_observation(q, u, latent, goal_p, goal_R, tcp_p, tcp_R, prot, size, off))
    assert loaded.cfg == student.cfg and torch.allclose(again, want, atol=1e-5)


def test_clearance_student_needs_a_head_of_the_teachers_input_size():
    from cobotguard.learn.perception import PerceptionConfig
    from cobotguard_train.policy.distill import clearance_student

    teacher, _ = _toy_teacher_and_perception()
    for cfg in (PerceptionConfig(latent_dim=16), PerceptionConfig(latent_dim=16, clearance_dim=10)):
        with pytest.raises(ValueError, match="clearance head predicts"):
            clearance_student(teacher, PerceptionNet(cfg))


@pytest.mark.slow
def test_clearance_student_distils_without_touching_its_front(tmp_path):
    """A toy DAgger run of a clearance student: zero iterations export the teacher on the predicted features
    as built; two more train the MLP and leave the copied clearance head as it was."""
    from cobotguard.learn.policy import save_policy
    from cobotguard_train.policy.distill import DistillConfig, distill

    teacher, perception = _toy_teacher_and_perception()
    save_policy(tmp_path / "teacher.pt", teacher, {"privileged": True})
    save_model(tmp_path / "perc.pt", perception, {"camera_stride": 8.0, "camera_period_steps": 3}, half=False)
    base = dict(teacher=tmp_path / "teacher.pt", perception=tmp_path / "perc.pt", num_envs=4, steps_per_env=4,
                beta_iterations=0, device="cpu", student_input="clearance")
    distill(DistillConfig(out_dir=tmp_path / "zero", iterations=0, **base), progress=False)
    zero, info = load_policy(tmp_path / "zero" / "policy.pt")
    assert info["student_input"] == "clearance" and info["iterations"] == 0
    assert torch.equal(zero.net[0].weight, teacher.net[0].weight)
    distill(DistillConfig(out_dir=tmp_path / "two", iterations=2, **base), progress=False)
    two, _ = load_policy(tmp_path / "two" / "policy.pt")
    assert not torch.equal(two.net[0].weight, teacher.net[0].weight)  # the MLP learnt
    for a, b in zip(two.front.state_dict().values(), zero.front.state_dict().values()):
        assert torch.equal(a, b)  # the front did not


@pytest.mark.slow
def test_end_to_end_student_learns_its_own_network_and_exports_the_pair(tmp_path):
    """``student_input="e2e"`` (Table III's End-to-End row): an untrained network of the perception model's
    architecture learns from the student's loss alone, resumes from its checkpoint, and is exported beside the
    policy (its sha256 in the policy file), a pair the batched evaluator scores RL only."""
    from cobotguard.learn.checkpoint import file_sha256
    from cobotguard.learn.perception import load_model
    from cobotguard_train.eval_batched import BatchedEvalArgs, evaluate
    from cobotguard_train.policy.distill import DistillConfig, Distiller, distill
    from cobotguard_train.policy.train import PolicyTrainConfig, train

    torch.manual_seed(0)
    train(PolicyTrainConfig(out_dir=tmp_path / "teacher", privileged=True, num_envs=4, steps_per_env=4,
                            iterations=1, device="cpu", bc_iterations=1, constraint_delay=1), progress=False)
    cfg = DistillConfig(teacher=tmp_path / "teacher" / "policy.pt", perception=tmp_path / "none.pt",
                        out_dir=tmp_path / "e2e", task="static", num_envs=2, steps_per_env=4, iterations=1,
                        beta_iterations=1, device="cpu", student_input="e2e")
    d = Distiller(cfg)
    before = [p.detach().clone() for p in d.perception.encoder.parameters()]
    d.train_iteration()
    assert not all(torch.equal(a, b) for a, b in zip(before, d.perception.encoder.parameters()))  # it learnt
    distill(cfg, progress=False)
    # the checkpoint in four files, each under what one device call brings back (in one, 23 MB: 2026-12-22)
    parts = [tmp_path / "e2e" / f"checkpoint{n}.pt" for n in ("", "-e2e", "-e2e-exp_avg", "-e2e-exp_avg_sq")]
    assert all(p.stat().st_size < 12 * 2**20 for p in parts), [p.stat().st_size for p in parts]
    saved = Distiller(cfg)
    saved.load(parts[0])  # every parameter's Adam moments come back, the network's from the second file
    ck, part = (torch.load(p, weights_only=False) for p in parts[:2])
    assert part["steps"] and len(saved.opt.state) == len(ck["opt"]["state"]) + len(part["steps"])
    assert not all(torch.equal(a, b) for a, b in zip(saved.perception.state_dict().values(),
                                                     Distiller(cfg).perception.state_dict().values()))
    distill(DistillConfig(**{**cfg.__dict__, "iterations": 2}), progress=False)  # resumes network and all
    net, ninfo = load_model(tmp_path / "e2e" / "perception.pt")
    actor, info = load_policy(tmp_path / "e2e" / "policy.pt")
    assert net.cfg.representation == "input" and ninfo["method"] == "e2e" and ninfo["iterations"] == 2
    assert info["perception_sha256"] == file_sha256(tmp_path / "e2e" / "perception.pt")
    r = evaluate(BatchedEvalArgs(controller="ours", mode="engage", episodes=2, batch=2, seed=0, device="cpu",
                                 task="static", perception=str(tmp_path / "e2e" / "perception.pt"),
                                 policy=str(tmp_path / "e2e" / "policy.pt"), critic_threshold=0.0, episode_s=0.2),
                 progress=False)
    assert r["episodes"] == 2


def test_a_rollout_reads_back_only_the_ended_envs(read_backs):
    """On a GPU a value read back to Python each step stalls the launch queue. A DAgger rollout (sim + camera +
    perception + teacher + student; the policy trainer's loop shares its tally and step timer) reads back per
    step only which envs ended (the resets' ``nonzero``) and the clock, a CPU tensor; the episode tally stays
    on the device until the rollout's end. The targets are drawn as on CUDA (every tick, kept where due)."""
    from cobotguard_train.policy.distill import DistillConfig, Distiller

    cfg = DistillConfig(teacher=Path("models/candidates/policy-teacher-it616.pt"),
                        perception=Path("models/perception.pt"), out_dir=Path("unused"), num_envs=4, steps_per_env=5,
                        iterations=1, beta_iterations=2, device="cpu")
    d = Distiller(cfg)
    d.env.sim.sample_targets_every_tick = True
    with read_backs() as r:
        d.rollout()
    assert sorted(r.calls) == sorted([("aten.nonzero.default", torch.bool),
                                      ("aten._local_scalar_dense.default", torch.long)] * cfg.steps_per_env), r.calls


def test_near_obstacles_marks_links_by_obstacles_and_the_tool_box_by_anything_in_protective_mode():
    from dataclasses import replace

    from cobotguard_train.policy.distill import near_obstacles
    from cobotguard_train.sim.scene import park, table_sdf

    sim = BatchedSim(TASKS["default"], 4, "cpu", render=False, labels=False)
    st = sim.reset(torch.Generator().manual_seed(5))
    sc = st.scene
    empty = park(sc, torch.zeros(sc.box_centre.shape[:2], dtype=torch.bool),
                 torch.zeros(sc.cyl_centre.shape[:2], dtype=torch.bool))
    protective = torch.tensor([False, True, False, True])
    st = replace(st, scene=empty, protective=protective)
    # No obstacle: the links are never near (the table is left out for them: the first link sits on it); the
    # tool box is near where the table is within reach of a corner, and only in Protective mode.
    tool_table = table_sdf(st.tool_corners).min(-1).values < 0.1
    assert torch.equal(near_obstacles(sim, st, 0.1), protective & tool_table)
    # A box on the wrist of envs 0 and 1 (Engage and Protective) makes both near; a far one does not.
    kin = sim.kin
    centres, _ = kin.spheres(kin.link_transforms(st.q))
    wrist = centres[:, -1]
    box_centre = empty.box_centre.clone()
    box_centre[:2, 0] = wrist[:2] + torch.tensor([0.0, 0.0, 0.12])
    box_centre[2:, 0] = wrist[2:] + torch.tensor([0.0, 0.0, 0.6])
    half = empty.box_half.clone()
    half[:, 0] = 0.05
    st = replace(st, scene=empty._replace(box_centre=box_centre, box_half=half))
    got = near_obstacles(sim, st, 0.1)
    assert got[0] and got[1]
    assert torch.equal(got[2:], (protective & tool_table)[2:])


def test_the_distillation_weights_near_samples_by_near_weight():
    """Two samples with one input and opposite labels: the weighted mean's minimiser is (w - 1) / (w + 1) with w
    = 1 + near_weight, so the near label pulls as hard as near_weight says; unweighted it is 0."""
    from types import SimpleNamespace

    from cobotguard_train.policy.distill import DistillConfig, Distiller

    def fit(near_weight):
        torch.manual_seed(0)
        d = object.__new__(Distiller)
        d.cfg = DistillConfig(epochs=400, minibatches=1, lr=0.05, near_weight=near_weight)
        d.policy_cfg = SimpleNamespace(action_clip=3.0)
        d.device, d.e2e = torch.device("cpu"), False
        d.gen = torch.Generator().manual_seed(0)
        d.student = torch.nn.Linear(1, 6)
        d.opt = torch.optim.Adam(d.student.parameters(), lr=d.cfg.lr)
        d._near = torch.tensor([True, False])
        errors = d.update(torch.ones(2, 1), torch.stack([torch.ones(6), -torch.ones(6)]))
        return d.student(torch.ones(1, 1)).detach(), errors

    out0, e0 = fit(0.0)
    out9, e9 = fit(9.0)
    assert torch.allclose(out0, torch.zeros(6), atol=0.02)
    assert torch.allclose(out9, torch.full((6,), 9 / 11), atol=0.02)
    # The logged errors are unweighted: over both samples, and over the near one alone.
    assert e9["action_mse_near"] < e0["action_mse_near"] and e9["action_mse"] > e0["action_mse"]
    assert e0["action_mse"] == pytest.approx(6.0, abs=0.5)


def test_nominal_prior_teacher_acts_as_the_nominal_law_plus_its_residual(tmp_path):
    """``nominal_prior`` (docs/policy.md, "The reaching teacher"): the executed action is clip(u_nominal + u),
    in training (``PolicyTask.step``), in the batched evaluator (from the file's flag) and as the distillation's
    label (``PolicyTask.teacher_action``); u = 0 is the nominal law itself, the BC warm start's label is 0, and
    only a privileged teacher may have it."""
    from cobotguard.learn.policy import DOF, JOINT_HISTORY, Actor, PolicyConfig, measured_action, save_policy
    from cobotguard_train.eval_batched import BatchedEvalArgs, BatchedOurs, evaluate
    from cobotguard_train.policy.task import PolicyTask
    from cobotguard_train.policy.train import PolicyTrainConfig, PolicyTrainer
    from cobotguard_train.sim.nominal import BatchedNominal, nominal_action

    cfg = PolicyConfig(latent_dim=privileged_feature_dim())
    sl = slice(JOINT_HISTORY * DOF, (JOINT_HISTORY + 1) * DOF)

    def task(prior: bool, **kw) -> PolicyTask:
        return PolicyTask(TASKS["default"], 4, torch.device("cpu"), cfg, None, torch.Generator().manual_seed(5),
                          actor_input="privileged", nominal_prior=prior, **kw)

    prior, plain = task(True, teacher_obs=True), task(False)
    for u in (torch.zeros(4, DOF), torch.full((4, DOF), 0.3), torch.full((4, DOF), -5.0)):
        u_exec = (plain.nominal_u() + u).clamp(-cfg.action_clip, cfg.action_clip)
        assert torch.equal(prior.nominal_u(), plain.nominal_u())
        prior.step(u)
        plain.step(u_exec)
        assert torch.equal(prior.state.q, plain.state.q) and torch.equal(prior.obs[:, sl], u_exec)
    zero = Actor(cfg).eval()
    with torch.no_grad():
        zero.net[-1].weight.zero_()
        zero.net[-1].bias.zero_()
    assert torch.equal(prior.teacher_action(zero, True), prior.nominal_u())
    assert torch.equal(prior.teacher_action(zero, False), torch.zeros(4, DOF))
    # the teacher reads the previous action it was trained on
    meas = task(True, teacher_obs=True, teacher_previous_action="measured")
    meas.step(torch.full((4, DOF), 0.3))
    assert torch.equal(meas.teacher_obs[:, sl],
                       measured_action(cfg, meas.state.q_hist[:, 0], meas.state.q_hist[:, 1]))
    assert not torch.allclose(meas.teacher_obs[:, sl], meas.obs[:, sl], atol=1e-4)  # measured vs executed

    # the batched evaluator: a zero residual on the prior is the nominal law (RL only: no IK after it)
    sim = BatchedSim(TASKS["default"], 3, "cpu", render=False)
    st = sim.reset_aligned(torch.Generator().manual_seed(2))
    nominal = BatchedNominal(sim.kin)
    a = BatchedOurs(sim, None, zero, nominal, 0.0, privileged=True, nominal_prior=True)(sim, st)
    assert a.abs().max() > 1e-4 and torch.allclose(a, nominal_action(sim, st, nominal), atol=1e-6)
    save_policy(tmp_path / "t.pt", zero, {"privileged": True, "nominal_prior": True})
    r = evaluate(BatchedEvalArgs(controller="ours", task="empty", mode="engage", episodes=2, batch=2, device="cpu",
                                 episode_s=3.0, perception=str(tmp_path / "missing.pt"), policy=str(tmp_path / "t.pt"),
                                 critic_threshold=0.0, previous_action="own"), progress=False)
    n = evaluate(BatchedEvalArgs(controller="nominal", task="empty", mode="engage", episodes=2, batch=2, device="cpu",
                                 episode_s=3.0), progress=False)
    assert r["median_final_error_mm"] == pytest.approx(n["median_final_error_mm"], abs=1e-3)

    # training: the BC label is the zero residual; the flag travels in the exported file
    tr = PolicyTrainer(PolicyTrainConfig(out_dir=tmp_path / "run", privileged=True, nominal_prior=True,
                                         num_envs=4, steps_per_env=3, iterations=1, device="cpu", bc_iterations=5))
    d, _ = tr.rollout()
    assert torch.equal(d["u_nominal"], torch.zeros_like(d["u_nominal"]))
    tr.export(tmp_path / "run.pt")
    from cobotguard.learn.policy import load_policy as load

    assert load(tmp_path / "run.pt", allow_privileged=True)[1]["nominal_prior"] is True
    with pytest.raises(ValueError, match="privileged"):
        PolicyTrainConfig(nominal_prior=True, privileged=False)
    with pytest.raises(ValueError, match="prior_far_coef"):
        PolicyTrainConfig(privileged=True, prior_far_coef=1.0)

    # the far term: the residual toward 0 on the samples away from obstacles (near_obstacles' complement);
    # repeated updates on one rollout shrink it there
    torch.manual_seed(0)
    tr = PolicyTrainer(PolicyTrainConfig(out_dir=tmp_path / "far", privileged=True, nominal_prior=True,
                                         prior_far_coef=10.0, num_envs=8, steps_per_env=4, iterations=1,
                                         device="cpu", bc_iterations=0, constraint_delay=100))
    with torch.no_grad():
        tr.ac.actor.net[-1].bias.fill_(0.5)  # a residual that moves every joint
    d, _ = tr.rollout()
    far = d["far"]
    assert set(far.unique().tolist()) <= {0.0, 1.0} and far.sum() > 0
    first = tr.update(d)["loss_far"]
    for _ in range(10):
        last = tr.update(d)["loss_far"]
    assert first > 1.0 and last < 0.85 * first  # the KL-adaptive step keeps it gradual
    with pytest.raises(ValueError, match="privileged"):
        PolicyTask(TASKS["default"], 2, torch.device("cpu"), PolicyConfig(latent_dim=0), None,
                   torch.Generator(), nominal_prior=True)


def test_a_student_on_the_nominal_step_learns_the_teachers_correction_alone(tmp_path):
    """``distill --on-nominal`` (docs/policy.md, "The reaching teacher"): with a nominal-prior teacher the labels
    are the teacher's residual, not the sum (a zero teacher: zero labels, where the summed labels are the
    nominal law's action); the student acts as clip(u_nominal + u); its file says so, and the deployed loader
    takes it (the ik composes it) while still refusing its teacher. A teacher without the prior is refused."""
    from cobotguard.learn.checkpoint import CheckpointError
    from cobotguard.learn.policy import Actor, PolicyConfig, load_policy, save_policy
    from cobotguard_train.policy.distill import DistillConfig, Distiller

    zero = Actor(PolicyConfig(latent_dim=privileged_feature_dim()))
    with torch.no_grad():
        zero.net[-1].weight.zero_()
        zero.net[-1].bias.zero_()
    save_policy(tmp_path / "prior.pt", zero, {"privileged": True, "nominal_prior": True, "previous_action": "own"})
    save_policy(tmp_path / "plain.pt", zero, {"privileged": True})
    save_model(tmp_path / "perc.pt", PerceptionNet(), {"camera_stride": 8.0, "camera_period_steps": 3})

    def distiller(teacher: str, on_nominal: bool) -> Distiller:
        return Distiller(DistillConfig(teacher=tmp_path / teacher, perception=tmp_path / "perc.pt",
                                       out_dir=tmp_path / f"out-{on_nominal}", num_envs=4, steps_per_env=3,
                                       iterations=1, beta_iterations=1, device="cpu", on_nominal=on_nominal,
                                       task="empty"))

    _, labels, _ = distiller("prior.pt", True).rollout()
    assert torch.equal(labels, torch.zeros_like(labels))  # the zero teacher's correction
    _, summed, _ = distiller("prior.pt", False).rollout()
    assert summed.abs().max() > 1e-3  # the nominal law's action, as before
    d = distiller("prior.pt", True)
    d.export(tmp_path / "student.pt")
    assert load_policy(tmp_path / "student.pt")[1]["nominal_prior"] is True  # deployable: the ik composes it
    with pytest.raises(CheckpointError, match="privileged"):  # its teacher is not
        load_policy(tmp_path / "prior.pt")
    with pytest.raises(ValueError, match="nominal-prior"):
        distiller("plain.pt", True)


def test_a_teacher_can_be_trained_on_its_features_at_the_cameras_rate_and_late(tmp_path):
    """``teacher_feature_period_ticks`` / ``_delay_ticks`` (``sim.clearance.CameraRateFeatures``): the actor's
    features change only on the frame ticks, each ``delay`` ticks old, an env that resets takes its own at once;
    the file records the view and the batched evaluator and the MuJoCo probe feed it back; only a teacher has it."""
    from cobotguard_train.policy.train import PolicyTrainConfig, PolicyTrainer
    from cobotguard_train.sim.clearance import CameraRateFeatures, teacher_feature_view

    view = CameraRateFeatures(3, 1)
    f = [torch.full((2, 1), float(t)) for t in range(8)]
    fed = [view(f[t], t, torch.tensor([t == 5, False]))[:, 0].tolist() for t in range(8)]
    assert [a for a, _ in fed] == [0, 0, 0, 2, 2, 5, 5, 5]  # env 0 restarts at tick 5: its own, then held
    assert [b for _, b in fed] == [0, 0, 0, 2, 2, 2, 5, 5]  # frames at 0, 3, 6, each a tick old
    assert CameraRateFeatures()(f[3], 3) is f[3]

    cfg = PolicyTrainConfig(out_dir=tmp_path / "run", privileged=True, nominal_prior=True, num_envs=3,
                            steps_per_env=7, iterations=1, device="cpu", teacher_feature_period_ticks=3,
                            teacher_feature_delay_ticks=0)
    tr = PolicyTrainer(cfg)
    env = tr.env
    dim = privileged_feature_dim()
    at = _LATENT_AT
    fed = []
    for _ in range(7):
        fed.append((int(env.state.clock), env.obs[:, at:at + dim].clone(),
                    privileged_features(env.sim, env.state, None)[0][:, :dim // 5].clone()))
        env.step(torch.full((3, 6), 0.5))  # the arm moves, so the exact clearances change every tick
    for (_, a, _), (t1, b, exact) in zip(fed, fed[1:]):
        if t1 % 3:  # between frames the actor's features are held
            assert torch.equal(a, b), t1
        else:  # on a frame tick they are the tick's own (the clearance columns; the change ones need the last tick)
            assert torch.allclose(b[:, :dim // 5], exact, atol=1e-6) and not torch.equal(a, b), t1
    tr.export(tmp_path / "t.pt")
    info = load_policy(tmp_path / "t.pt", allow_privileged=True)[1]
    assert info["teacher_feature_period_ticks"] == 3 and info["teacher_feature_delay_ticks"] == 0
    got = teacher_feature_view(info)
    assert got is not None and got.period_ticks == 3 and got.delay_ticks == 0
    assert teacher_feature_view({**info, "privileged": False}) is None
    assert teacher_feature_view({"privileged": True}) is None  # files from before: exact features
    from cobotguard.learn.policy import save_policy
    from cobotguard_train.eval_batched import BatchedEvalArgs, evaluate

    actor = load_policy(tmp_path / "t.pt", allow_privileged=True)[0]
    save_policy(tmp_path / "exact.pt", actor, {**info, "teacher_feature_period_ticks": 0})
    rows = [evaluate(BatchedEvalArgs(controller="ours", task="static", mode="engage", episodes=2, batch=2,
                                     device="cpu", episode_s=1.0, perception="none.pt", policy=str(tmp_path / f),
                                     critic_threshold=0.0, previous_action="own"), progress=False)
            for f in ("t.pt", "exact.pt")]
    assert rows[0]["median_final_error_mm"] != rows[1]["median_final_error_mm"]  # the evaluator feeds the view
    with pytest.raises(ValueError, match="privileged teacher's"):
        PolicyTrainConfig(teacher_feature_period_ticks=3)
