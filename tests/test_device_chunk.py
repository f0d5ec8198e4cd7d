"""The GPU machine's chunk driver, at toy scale on the CPU: a chunk, then a resumed one from its folder."""

import json

import pytest
from cobotguard_train import device_chunk


@pytest.mark.slow
def test_perception_then_policy_chunks_resume(tmp_path):
    tiny = json.dumps({"num_envs": 2, "unroll": 2, "camera_stride": 8.0, "epochs": 1, "minibatches": 1,
                       "iterations": 1})
    a, b = tmp_path / "p1", tmp_path / "p2"
    # minutes ~0: each chunk stops after its first iteration (the budget is checked after every iteration)
    assert device_chunk.main(["perception", "--minutes", "1e-6", "--out", str(a), "--device", "cpu",
                              "--set", tiny]) == 0
    assert sorted(x.name for x in (a / "checkpoint").iterdir()) == ["meta.pt", "model.pt", "target.pt"]
    # resumed, and the shipped occupancy policy scored on the new model's decoded occupancy
    assert device_chunk.main(["perception", "--minutes", "1e-6", "--resume", str(a), "--out", str(b),
                              "--device", "cpu", "--policy", "models/policy.pt", "--eval-episodes", "2",
                              "--eval-episode-s", "0.1", "--eval-tasks", "static", "--eval-thresholds", "0.65",
                              "--eval-previous-action", "commanded"]) == 0
    rows = [json.loads(x) for x in (b / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2]  # resumed, with the first chunk's settings
    table = [json.loads(x) for x in (b / "table3.jsonl").read_text().splitlines()]
    assert [(r["mode"], r["perception_model"], r["policy_model"]) for r in table] == [
        (m, str(b / "perception.pt"), "models/policy.pt") for m in ("protective", "engage")]
    assert json.loads((b / "chunk.json").read_text())["num_envs"] == 2
    pol = json.dumps({"num_envs": 2, "steps_per_env": 2, "bc_iterations": 1, "constraint_delay": 1})
    c, d = tmp_path / "q1", tmp_path / "q2"
    assert device_chunk.main(["policy", "--minutes", "1e-6", "--out", str(c), "--device", "cpu", "--perception",
                              str(b / "perception.pt"), "--set", pol]) == 0
    assert device_chunk.main(["policy", "--minutes", "1e-6", "--resume", str(c), "--out", str(d), "--device", "cpu",
                              "--perception", str(b / "perception.pt"), "--eval-episodes", "2",
                              "--eval-episode-s", "0.1", "--eval-tasks", "default,static",
                              "--set", json.dumps({"steps_per_env": 2})]) == 0
    rows = [json.loads(x) for x in (d / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2]
    table = [json.loads(x) for x in (d / "table3.jsonl").read_text().splitlines()]
    assert [(r["task"], r["mode"], r["critic_threshold"]) for r in table] == [
        (t, m, c) for t in ("default", "static") for m in ("protective", "engage") for c in (0.8, 0.0)]
    # eval: a trained pair's rows, no training, the nominal controller's first, at the thresholds asked for
    e = tmp_path / "e"
    assert device_chunk.main(["eval", "--out", str(e), "--device", "cpu", "--perception", str(b / "perception.pt"),
                              "--policy", str(d / "policy.pt"), "--eval-episodes", "2", "--eval-episode-s", "0.1",
                              "--eval-tasks", "static", "--eval-thresholds", "0.65,0", "--nominal",
                              "--eval-previous-action", "measured,commanded"]) == 0
    table = [json.loads(x) for x in (e / "table3.jsonl").read_text().splitlines()]
    ours = [(c, t, p) for t in (0.65, 0.0) for c, p in (("ours", "measured"), ("ours", "commanded"))]
    assert [(r["mode"], r["controller"], r.get("critic_threshold"), r.get("previous_action")) for r in table] == [
        (m, c, t, p) for m in ("protective", "engage") for c, t, p in [("nominal", None, None), *ours]]
    with pytest.raises(SystemExit):
        device_chunk.main(["distill", "--out", str(e)])  # training needs --minutes


def test_an_ablation_chunk_resumes_as_the_same_representation(tmp_path):
    """``--set '{"model": {"representation": "map"}}'`` trains a Mapping + AE model, and a chunk resumed from
    its folder without saying so again builds (and exports) the same kind, not ours."""
    from cobotguard.learn.perception import load_model

    tiny = {"num_envs": 2, "unroll": 2, "camera_stride": 8.0, "epochs": 1, "minibatches": 1, "task": "static",
            "clearance_weight": 0.0, "model": {"representation": "map"}}
    a, b = tmp_path / "m1", tmp_path / "m2"
    assert device_chunk.main(["perception", "--minutes", "1e-6", "--out", str(a), "--device", "cpu",
                              "--set", json.dumps(tiny)]) == 0
    assert device_chunk.main(["perception", "--minutes", "1e-6", "--resume", str(a), "--out", str(b),
                              "--device", "cpu"]) == 0
    model, info = load_model(b / "perception.pt")
    assert model.cfg.representation == "map" and info["iterations"] == 2
