"""The learned SDF (``cobotguard.learn.sdf``, ReDSDF) and its training pipeline (``cobotguard train sdf``): the
blend's limits, normals against finite differences, model files, cluster sampling, the data's labels, a tiny
collect + train run through the CLI, re-scoring a model file (``cobotguard train sdf-eval``), and the shipped
``models/sdf.pt`` on a box it never saw."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from cobotguard.learn.sdf import (  # noqa: E402
    SDF_POINTS,
    RedSdfNet,
    SdfConfig,
    load_sdf_model,
    sample_cluster,
    save_sdf_model,
)

ROOT = Path(__file__).resolve().parents[1]
SMALL = SdfConfig(code_dim=16, hidden=32, layers=2, point_hidden=(16, 32))


def _net(cfg: SdfConfig = SMALL, seed: int = 0) -> RedSdfNet:
    torch.manual_seed(seed)
    return RedSdfNet(cfg).eval()


def _set_heads(net: RedSdfNet, rho_m: float, alpha_per_m: float) -> None:
    """rho and alpha independent of the code, at these values."""
    from cobotguard.learn.sdf import _inverse_softplus

    with torch.no_grad():
        for head, value, floor in ((net.rho_head, rho_m, net.cfg.rho_floor_m),
                                   (net.alpha_head, alpha_per_m, net.cfg.alpha_floor_per_m)):
            head.weight.zero_()
            head.bias.fill_(_inverse_softplus(value - floor))


def test_shapes_and_config_validation():
    net = _net()
    code = net.encode(torch.randn(3, SDF_POINTS, 3) * 0.05)
    assert code.shape == (3, SMALL.code_dim)
    x = torch.randn(3, 7, 3) * 0.2
    d = net(x, code)
    assert d.shape == (3, 7) and torch.isfinite(d).all()
    d2, n = net.distance_normal(x, code)
    assert d2.shape == (3, 7) and n.shape == (3, 7, 3) and not d2.requires_grad and not n.requires_grad
    torch.testing.assert_close(d2, d.detach())
    rho, alpha = net.rho_alpha(code)
    assert rho.shape == alpha.shape == (3,)
    assert (rho > SMALL.rho_floor_m).all() and (alpha > SMALL.alpha_floor_per_m).all()
    with pytest.raises(ValueError, match="layers"):
        SdfConfig(layers=0)
    with pytest.raises(ValueError, match="rho_floor_m"):
        SdfConfig(rho_floor_m=0.5, rho_init_m=0.3)


def test_blend_is_f_near_and_distance_to_origin_far():
    net = _net()
    _set_heads(net, rho_m=0.3, alpha_per_m=100.0)
    code = net.encode(torch.randn(2, SDF_POINTS, 3) * 0.05)
    near = torch.tensor([[[0.01, 0.0, 0.0], [0.0, -0.02, 0.03]]]).expand(2, 2, 3)
    t = net.terms(near, code)
    # sigma = sigmoid(100 (r - 0.3)) < 1e-12 at r < 0.04: d is the network's f
    assert (t["sigma"] < 1e-11).all()
    torch.testing.assert_close(t["d"], t["f"], atol=1e-9, rtol=0)
    far = torch.tensor([[[5.0, 0.0, 0.0], [0.0, 3.0, -4.0]]]).expand(2, 2, 3)
    t = net.terms(far, code)
    torch.testing.assert_close(t["d"], torch.tensor([[5.0, 5.0], [5.0, 5.0]]))
    # the blend itself, anywhere: d = (1 - sigma) f + sigma |x|
    x = torch.randn(2, 50, 3) * 0.3
    t = net.terms(x, code)
    r = x.norm(dim=-1)
    torch.testing.assert_close(t["d"], (1 - t["sigma"]) * t["f"] + t["sigma"] * r)
    torch.testing.assert_close(t["sigma"], torch.sigmoid(100.0 * (r - 0.3)))


def test_normals_are_unit_and_the_finite_difference_gradient():
    net = _net(SdfConfig(), seed=1).double()  # the shipped sizes, in float64 for the finite differences
    _set_heads(net, rho_m=0.2, alpha_per_m=20.0)  # the blend's own gradient matters at r ~ rho
    code = net.encode(torch.randn(2, SDF_POINTS, 3, dtype=torch.float64) * 0.05)
    x = torch.randn(2, 40, 3, dtype=torch.float64) * 0.2
    with torch.inference_mode():  # a caller in inference mode still gets gradients
        d, n = net.distance_normal(x, code)
    torch.testing.assert_close(n.norm(dim=-1), torch.ones(2, 40, dtype=torch.float64))
    h = 1e-6
    g = torch.stack([(net(x + h * e, code) - net(x - h * e, code)) / (2 * h)
                     for e in torch.eye(3, dtype=torch.float64)], dim=-1).detach()
    torch.testing.assert_close(n, g / g.norm(dim=-1, keepdim=True), atol=1e-6, rtol=0)
    with torch.no_grad():
        d2, n2 = net.distance_normal(x, code)
    torch.testing.assert_close(d2, d)
    torch.testing.assert_close(n2, n)


def test_model_file_roundtrip(tmp_path):
    from cobotguard.learn.checkpoint import CheckpointError

    net = _net(seed=3)
    code_in = torch.randn(2, SDF_POINTS, 3) * 0.05
    x = torch.randn(2, 30, 3) * 0.2
    with torch.no_grad():
        want = net(x, net.encode(code_in))
    save_sdf_model(tmp_path / "a.pt", net, {"iterations": 7})
    back, info = load_sdf_model(tmp_path / "a.pt")
    assert info == {"iterations": 7} and not back.training and back.cfg == SMALL
    with torch.no_grad():
        torch.testing.assert_close(back(x, back.encode(code_in)), want, atol=0, rtol=0)
    save_sdf_model(tmp_path / "h.pt", net, {}, half=True)
    half, _ = load_sdf_model(tmp_path / "h.pt")
    with torch.no_grad():
        assert (half(x, half.encode(code_in)) - want).abs().max() < 2e-3  # float16 weights: ~1e-3 relative
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt"):
        load_sdf_model(tmp_path / "bad.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="sdf"):
        load_sdf_model(tmp_path / "other.pt")


def test_sample_cluster():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(300, 3)) + [0.5, 0.1, 0.2]
    origin, rel = sample_cluster(p, 256, np.random.default_rng(1))
    np.testing.assert_allclose(origin, p.mean(axis=0))
    assert rel.shape == (256, 3) and rel.dtype == np.float32
    assert len(np.unique(rel, axis=0)) == 256  # without replacement when n >= k
    back = rel.astype(np.float64) + origin
    assert np.abs(back[:, None] - p[None]).max(axis=2).min(axis=1).max() < 1e-6  # every row is one of the points
    o2, rel2 = sample_cluster(p, 256, np.random.default_rng(1))
    np.testing.assert_array_equal(rel2, rel)  # the generator decides
    few = p[:10]
    origin, rel = sample_cluster(few, 256, np.random.default_rng(2))
    np.testing.assert_allclose(origin, few.mean(axis=0))
    assert rel.shape == (256, 3) and len(np.unique(rel, axis=0)) <= 10  # with replacement when n < k
    _, one = sample_cluster(few[:1], 4, rng)
    np.testing.assert_array_equal(one, np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError):
        sample_cluster(np.zeros((0, 3)), 4, rng)


def test_labels_surface_and_matching():
    from cobotguard.control.distance import obstacle_distance
    from cobotguard.scenario import Obstacle
    from cobotguard_train.sdf.collect import SdfCollectConfig, match, surface_points

    rng = np.random.default_rng(0)
    box = Obstacle("box", (0.08, 0.05, 0.2), (0.5, 0.1, 0.1), yaw=0.4)
    cyl = Obstacle("cylinder", (0.04, 0.3), (0.5, -0.2, 0.15))
    for ob in (box, cyl):
        s = surface_points(ob, 500, rng)
        assert np.abs(obstacle_distance(s, ob)[0]).max() < 1e-9
        assert s[:, 2].min() > 1e-6  # the bottom face (on the table) is left out
    cfg = SdfCollectConfig()
    a, b = surface_points(box, 100, rng), surface_points(cyl, 100, rng)
    assert match(a, (cyl, box), cfg) == 1
    assert match(np.concatenate([a, b[:40]]), (box, cyl), cfg) is None  # two obstacles in one cluster
    assert match(a + [0.0, 0.0, 0.5], (box, cyl), cfg) is None  # nothing there


def test_collect_and_train_cli_smoke(tmp_path):
    import subprocess
    import sys

    from cobotguard_train.cli import main

    r = subprocess.run([sys.executable, "-m", "cobotguard.cli", "train", "sdf", "--help"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "--collect.scenes" in r.stdout and "--normal-weight" in r.stdout
    from cobotguard_train.sdf.collect import SceneCollector, SdfCollectConfig, load_shards

    out = tmp_path / "run"
    args = ["sdf", "--out-dir", str(out), "--collect.scenes", "2", "--collect.scenes-per-shard", "1",
            "--collect.queries", "64", "--val-every", "2", "--eval-every", "5", "--checkpoint-every", "2",
            "--batch-clusters", "4", "--batch-queries", "32", "--normal-queries", "16", "--model.hidden", "32",
            "--model.code-dim", "16"]
    assert main([*args, "--iterations", "5"]) == 0
    data = load_shards(out / "data", 2, 1)
    c, q = len(data["scene"]), 64
    assert c >= 2 and set(data["scene"]) == {0, 1}  # scene 0 held out, scene 1 trains
    assert data["points"].shape == (c, SDF_POINTS, 3) and data["query"].shape == (c, q, 3)
    assert data["sdf"].shape == data["hull_sdf"].shape == (c, q) and data["cloud_offsets"][-1] == len(data["cloud"])
    assert np.allclose(np.linalg.norm(data["normal"], axis=2), 1.0, atol=1e-5)
    assert (data["query"][..., 2] + data["origin"][:, None, 2] >= -1e-6).all()  # not below the table
    rows = [json.loads(line) for line in (out / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4, 5] and all(np.isfinite(r["loss"]) for r in rows)
    assert "val_mae_near_m" in rows[-1] and "val_hull_mae_near_m" in rows[-1]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["iterations"] == 5 and metrics["val_metrics"]["clusters"] >= 1
    net, info = load_sdf_model(out / "sdf.pt")
    assert info["iterations"] == 5 and net.cfg.hidden == 32
    assert main([*args, "--iterations", "7"]) == 0  # resumes at 5, the data already there
    rows = [json.loads(line) for line in (out / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4, 5, 6, 7]
    # sdf-eval re-renders the held-out scene and scores the model file as the run did, to the bit
    rep_path = tmp_path / "rescore.json"
    assert main(["sdf-eval", "--model", str(out / "sdf.pt"), "--collect.scenes", "2", "--collect.scenes-per-shard",
                 "1", "--collect.queries", "64", "--val-every", "2", "--no-progress", "--json", str(rep_path)]) == 0
    rep, stored = json.loads(rep_path.read_text()), json.loads((out / "metrics.json").read_text())["val_metrics"]
    assert rep["split_as_trained"] is True and rep["stored_max_abs_diff"] == 0.0
    assert {k: rep["metrics"][k] for k in stored} == stored
    # a scene is its seed's alone: collected again, the same bytes
    again, _ = SceneCollector(SdfCollectConfig(scenes=2, scenes_per_shard=1, queries=64)).collect(1)
    first = data["scene"] == 1
    np.testing.assert_array_equal(np.stack([r["query"] for r in again]), data["query"][first])
    np.testing.assert_array_equal(np.stack([r["sdf"] for r in again]).astype(np.float32), data["sdf"][first])


def test_sdf_eval_report_and_bad_model_files(tmp_path, capsys):
    """``cobotguard train sdf-eval`` (cobotguard_train.sdf.evaluate) on a tiny untrained net and one held-out
    scene of 64 queries per cluster: the report's fields and table; the card's finer rows against hand-computed
    values; a missing, corrupt or foreign model file exits 2 naming it, before anything is rendered."""
    from dataclasses import asdict

    from cobotguard_train.cli import main
    from cobotguard_train.sdf.collect import SdfCollectConfig
    from cobotguard_train.sdf.evaluate import card_metrics

    collect = SdfCollectConfig(scenes=2, scenes_per_shard=1, queries=64)
    model = tmp_path / "tiny.pt"
    save_sdf_model(model, _net(seed=4), {"val_metrics": {"clusters": 1, "mae_m": 0.5},
                                         "train_config": {"collect": asdict(collect), "val_every": 2}})
    args = ["--collect.scenes", "2", "--collect.queries", "64", "--val-every", "2", "--no-progress"]
    assert main(["sdf-eval", "--model", str(model), *args, "--json", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr().out
    rep = json.loads((tmp_path / "r.json").read_text())
    assert json.loads(out.strip().splitlines()[-1]) == rep and "| MAE, within 0.1 m of the surface |" in out
    assert rep["held_out_scenes"] == 1 and rep["clusters"] >= 1 and rep["queries"] == 64 * rep["clusters"]
    assert rep["split_as_trained"] is True and rep["collect"]["seed"] == 0
    m = rep["metrics"]
    for key in ("mae_m", "mae_near_m", "normal_deg_median_near", "band_mae_m", "band_p95_m", "band_mean_signed_m",
                "inside_mae_m", "near_mae_box_m", "near_mae_cylinder_m"):
        assert key in m and f"hull_{key}" in m
    assert np.isfinite(m["mae_m"]) and m["mae_m"] > m["hull_mae_m"]  # untrained: centimetres off, the hull mm
    assert rep["stored_max_abs_diff"] == pytest.approx(abs(m["mae_m"] - 0.5))
    # the finer rows by hand: queries inside, on the surface, 5 cm and 20 cm out; boxes 0 and 2
    d_true, d = np.array([-0.01, 0.0, 0.05, 0.2]), np.array([-0.02, 0.01, 0.03, 0.2])
    n_true, n = np.tile([1.0, 0.0, 0.0], (4, 1)), np.tile([1.0, 0.0, 0.0], (4, 1))
    n[0] = [0.0, 1.0, 0.0]
    c = card_metrics(d, n, d_true, n_true, np.array([0, 1, 0, 1]), near_m=0.1, band_m=0.12)
    assert c == pytest.approx({"band_mae_m": 0.015, "band_p95_m": 0.0195, "band_mean_signed_m": -0.005,
                               "inside_mae_m": 0.01, "inside_normal_deg_median": 90.0, "near_mae_box_m": 0.015,
                               "near_mae_cylinder_m": 0.01})
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    for name, why in (("missing.pt", "no such checkpoint file"), ("bad.pt", "not a readable torch checkpoint"),
                      ("other.pt", "not a cobotguard sdf model file")):
        assert main(["sdf-eval", "--model", str(tmp_path / name), *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith("cobotguard train sdf-eval: ") and name in err and why in err

MODEL = ROOT / "models" / "sdf.pt"
# Measured with the shipped model on these obstacles (scene 0 of seed 12345: its arm and sensor noise), MAE within
# 0.1 m of the surface: box 4.96 mm (the hull 8.05), cylinder 1.83 mm (the hull 7.21); scenes 1-3 gave 5.1-5.8
# and 1.6-2.9 mm. The bounds leave ~1.5x; an untrained net is off by centimetres.
HELD_OUT = (("box", (0.09, 0.06, 0.22), (0.55, 0.12, 0.11), 0.3, 0.0075),
            ("cylinder", (0.05, 0.26), (0.45, -0.15, 0.13), 0.0, 0.003))


@pytest.mark.skipif(not MODEL.exists(), reason="models/sdf.pt not shipped")
@pytest.mark.parametrize("shape,size,pos,yaw,bound_m", HELD_OUT)
def test_shipped_model_on_a_held_out_obstacle(shape, size, pos, yaw, bound_m):
    from cobotguard.scenario import Obstacle
    from cobotguard_train.sdf.collect import SceneCollector, SdfCollectConfig

    net, info = load_sdf_model(MODEL)
    assert info["val_metrics"]["mae_near_m"] < info["val_metrics"]["hull_mae_near_m"]
    ob = Obstacle(shape, size, pos, yaw=yaw)
    records, _ = SceneCollector(SdfCollectConfig(seed=12345)).collect(0, obstacles=(ob,))  # a seed it never saw
    assert records
    err, hull = [], []
    with torch.no_grad():
        for r in records:
            d = net(torch.from_numpy(r["query"])[None], net.encode(torch.from_numpy(r["points"])[None]))[0].numpy()
            near = np.abs(r["sdf"]) < 0.1
            err.append(np.abs(d - r["sdf"])[near])
            hull.append(np.abs(r["hull_sdf"] - r["sdf"])[near])
    mae = np.concatenate(err).mean()
    assert mae < bound_m and mae < np.concatenate(hull).mean()
