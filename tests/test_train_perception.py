"""Perception training: the Eq. 2 targets against hand-computed values, a toy-scale run that learns, resumes."""

import json

import pytest
import torch
from cobotguard.learn.perception import PROPRIO_DIM, PerceptionNet, parameter_count
from cobotguard_train.perception.train import PerceptionTrainConfig, lambda_targets, train


def test_lambda_targets_hand_computed():
    """Eq. 2: y = c + (1 - c) gamma [(1 - lam) V' + lam y'], y at the window's end from V' alone."""
    g, lam = 0.9, 0.5
    c = torch.tensor([[[0.0]], [[0.0]], [[1.0]]])  # (T=3, E=1, K=1): a violation at t = 2
    v_next = torch.tensor([[[0.2]], [[0.4]], [[0.6]]])
    end = torch.zeros(3, 1, dtype=torch.bool)
    y = lambda_targets(c, v_next, end, torch.zeros_like(c), g, lam)
    y2 = 1.0  # c = 1
    y1 = 0.0 + 1.0 * g * (0.5 * 0.4 + 0.5 * y2)  # 0.63
    y0 = 0.0 + 1.0 * g * (0.5 * 0.2 + 0.5 * y1)  # 0.3735
    assert torch.allclose(y.flatten(), torch.tensor([y0, y1, y2]))
    # an episode's last state bootstraps from itself, never from the next episode's first
    end = torch.tensor([[False], [True], [False]])
    v_self = torch.tensor([[[0.0]], [[0.3]], [[0.0]]])
    y = lambda_targets(torch.zeros_like(c), v_next, end, v_self, g, lam)
    assert torch.isclose(y[1, 0, 0], torch.tensor(g * 0.3))


def test_model_shapes_and_ranges():
    net = PerceptionNet()
    assert 1e6 < parameter_count(net) < 4e6
    vox = torch.zeros(3, 12, 20, 12)
    with torch.no_grad():
        latent, logits, critic = net(vox, vox, torch.zeros(3, PROPRIO_DIM))
    assert latent.shape == (3, 128) and logits.shape == (3, 12, 20, 12) and critic.shape == (3, 2)
    assert float(critic.min()) >= 0 and float(critic.max()) <= 1


@pytest.mark.slow
def test_toy_run_writes_curves_and_resumes(tmp_path):
    cfg = PerceptionTrainConfig(out_dir=tmp_path, num_envs=2, unroll=2, iterations=2, device="cpu",
                                checkpoint_every=1)
    train(cfg, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2] and all(r["loss"] > 0 for r in rows)
    train(PerceptionTrainConfig(**{**cfg.__dict__, "iterations": 3}), progress=False)  # resumes at 2
    rows = [json.loads(line) for line in (tmp_path / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    assert (tmp_path / "perception.pt").exists()
    # a checkpoint written on CUDA (whose generator state is 16 bytes) resumes on the CPU with a fresh stream
    from cobotguard.learn.checkpoint import load_checkpoint, save_checkpoint

    meta_file = tmp_path / "checkpoint" / "meta.pt"
    meta = load_checkpoint(meta_file, weights_only=False)
    save_checkpoint(meta_file, {**meta, "gen": torch.zeros(16, dtype=torch.uint8)})
    train(PerceptionTrainConfig(**{**cfg.__dict__, "iterations": 4}), progress=False)
    rows = [json.loads(line) for line in (tmp_path / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]


def test_train_cli_lists_and_dispatches():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "train", "--help"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and "perception" in r.stdout and "policy" in r.stdout
    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "train", "perception", "--help"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "--num-envs" in r.stdout and "--budget-min" in r.stdout
    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "train", "nope"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "unknown pipeline" in r.stderr


def test_model_file_roundtrip_and_bad_files(tmp_path):
    from cobotguard.learn.checkpoint import CheckpointError
    from cobotguard.learn.perception import load_model, save_model

    net = PerceptionNet().eval()
    save_model(tmp_path / "m.pt", net, {"camera_stride": 4})
    loaded, info = load_model(tmp_path / "m.pt")
    assert info == {"camera_stride": 4}
    vox = (torch.rand(2, 12, 20, 12) > 0.9).float()
    with torch.no_grad():
        a, b = net(vox, vox, torch.zeros(2, PROPRIO_DIM)), loaded(vox, vox, torch.zeros(2, PROPRIO_DIM))
    assert torch.allclose(a[2], b[2], atol=2e-3)  # float16 weights, float32 inference
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    for bad in (tmp_path / "bad.pt", tmp_path / "missing.pt"):
        with pytest.raises(CheckpointError, match=bad.name):
            load_model(bad)
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a cobotguard perception model"):
        load_model(tmp_path / "other.pt")


def test_quality_metrics_hand_checked_and_evaluate_smoke(tmp_path):
    import numpy as np
    from cobotguard.learn.perception import save_model
    from cobotguard_train.perception.evaluate import auroc, evaluate, future_within, mc_values

    assert auroc(np.array([0.1, 0.2, 0.8, 0.9]), np.array([False, False, True, True])) == 1.0
    assert auroc(np.array([0.9, 0.8, 0.2, 0.1]), np.array([False, False, True, True])) == 0.0
    assert auroc(np.array([0.5, 0.5, 0.5, 0.5]), np.array([False, True, False, True])) == 0.5
    c = np.array([[0.0], [0.0], [1.0], [0.0]])
    assert np.allclose(mc_values(c, 0.5)[:, 0], [0.25, 0.5, 1.0, 0.0])
    assert future_within(c, 1)[:, 0].tolist() == [False, True, True, False]
    save_model(tmp_path / "m.pt", PerceptionNet(), {"camera_stride": 4.0, "camera_period_steps": 3})
    out = evaluate(str(tmp_path / "m.pt"), envs=2, steps=3, seed=1)
    for k in ("iou", "iou_visible", "iou_occluded", "critic_body_ece", "switch_rate_at_0.8"):
        assert 0.0 <= out[k] <= 1.0, k
    assert [b["ticks"][0] for b in out["occlusion_memory"]] == [0, 1, 9, 26, 51, 101]
    assert [t["tercile"] for t in out["tool_cells_predicted_occupied_by_size"]] == ["small", "medium", "large"]


def test_clearance_head_learns_and_old_models_still_start_runs(tmp_path):
    """The auxiliary clearance head: on by default, its loss weighs near links and corners up and falls when
    fitted to one rollout; a model file without the head (the paper's model) loads and seeds a run with it."""
    from cobotguard.learn.perception import PerceptionConfig, load_model, save_model
    from cobotguard_train.perception.train import PerceptionTrainer
    from cobotguard_train.sim.clearance import feature_scale, privileged_feature_dim

    save_model(tmp_path / "old.pt", PerceptionNet(), {})
    old, _ = load_model(tmp_path / "old.pt")
    assert old.clearance_head is None
    with pytest.raises(ValueError, match="no clearance head"):
        old.clearance(torch.zeros(1, 128), torch.zeros(1, PROPRIO_DIM))
    tr = PerceptionTrainer(PerceptionTrainConfig(out_dir=tmp_path / "run", num_envs=2, unroll=2, device="cpu",
                                                 init_from=tmp_path / "old.pt", lr=1e-3))
    n_feat = privileged_feature_dim(tr.sim.kin)
    assert tr.model.cfg.clearance_dim == n_feat and tr.n_entities * 5 == n_feat
    assert torch.equal(tr.model.encoder[0].weight, old.encoder[0].weight)  # the old weights, a new head
    # weighting, by hand: one entity near (0.1 m), one far (0.5 m); a unit error on each clearance column
    tr.n_entities, tr.scale = 2, feature_scale(2)
    feats = torch.zeros(1, 1, 10)
    feats[..., 0], feats[..., 1] = 0.1, 0.5
    pred = feats / tr.scale
    pred[..., 0] += 1.0  # 1 scaled unit on the near one: smooth-L1 0.5, weight 4 of a total weight 5 * 4 + 5
    loss, mae = tr._clearance_loss(pred, feats)
    assert torch.isclose(loss, torch.tensor(0.5 * 4 / 25)) and mae == pytest.approx(0.05)
    tr.n_entities, tr.scale = n_feat // 5, feature_scale(n_feat // 5)
    d = tr.rollout()
    assert d["clearance"].shape == (3, 2, n_feat)
    first = [tr._learn(d, torch.zeros_like(tr.prev_occ))[1]["loss_clearance"] for _ in range(25)]
    assert first[-1] < 0.7 * first[0]
    with pytest.raises(ValueError, match="clearance head has"):
        PerceptionTrainer(PerceptionTrainConfig(out_dir=tmp_path / "bad", num_envs=2, unroll=2, device="cpu",
                                                model=PerceptionConfig(clearance_dim=7)))


def test_evaluate_scores_the_clearance_head(tmp_path):
    from cobotguard.learn.perception import PerceptionConfig, save_model
    from cobotguard_train.perception.evaluate import evaluate
    from cobotguard_train.sim.clearance import privileged_feature_dim

    save_model(tmp_path / "m.pt", PerceptionNet(PerceptionConfig(clearance_dim=privileged_feature_dim())),
               {"camera_stride": 4.0, "camera_period_steps": 3})
    out = evaluate(str(tmp_path / "m.pt"), envs=2, steps=3, seed=1)
    assert set(out["clearance_mae_within_0.2m"]) == {"links", "tool_corners"}
    save_model(tmp_path / "m0.pt", PerceptionNet(), {"camera_stride": 4.0})  # the paper's model: no head
    assert "clearance_mae_within_0.2m" not in evaluate(str(tmp_path / "m0.pt"), envs=2, steps=3, seed=1)
