"""Policy training across processes (issue 14): torchrun + DistributedDataParallel over gloo on the CPU, two
processes. The update over two ranks holding half the envs each takes the single process's step on the whole
batch; a torchrun run writes its files from rank 0 alone, and checkpoints resume across process counts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from cobotguard.learn.policy import load_policy
from cobotguard_train.policy.train import PolicyTrainConfig, PolicyTrainer

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]

# A privileged teacher: no camera, no perception model, so the toy runs take seconds.
TOY = dict(privileged=True, perception=None, num_envs=8, steps_per_env=4, device="cpu", bc_iterations=0,
           constraint_delay=0, epochs=1, minibatches=1, seed=3)

WORKER = '''
import sys, torch
from cobotguard_train.policy.train import PolicyTrainConfig, PolicyTrainer
from cobotguard_train.distributed import teardown
cfg = PolicyTrainConfig(**{{**{toy}, "out_dir": sys.argv[1]}})
tr = PolicyTrainer(cfg)
saved = torch.load(sys.argv[2], weights_only=False)
tr.ac.load_state_dict(saved["ac"])
E = tr.local_envs
d = {{k: v[:, tr.dist.rank * E:(tr.dist.rank + 1) * E] for k, v in saved["d"].items()}}
tr._rollout_std = tr.ac.std(cfg.min_std, cfg.max_std).detach()
tr.update(d)
if tr.dist.main:
    grads = {{n: q.grad for n, q in tr.ac.named_parameters() if q.grad is not None}}
    torch.save({{"ac": tr.ac.state_dict(), "lr": tr.lr, "grads": grads}}, sys.argv[3])
teardown()
'''


def _torchrun(args: list[str], cwd: Path, timeout_s: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([str(ROOT / "shared"),
                                                                            str(ROOT / "training"),
                                                                            os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", *args]
    out = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


def test_two_processes_take_the_single_process_step_on_the_whole_batch(tmp_path):
    """One P3O update (advantage normalisation, cost returns, KL, gradients all over the whole batch): two ranks
    with half the envs each end on the parameters that one process reaches with all of them."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _update_comparison(tmp_path)
    finally:
        torch.set_num_threads(threads)


def _update_comparison(tmp_path):
    one = PolicyTrainer(PolicyTrainConfig(**{**TOY, "out_dir": tmp_path / "one"}))
    d, _ = one.rollout()
    torch.save({"ac": one.ac.state_dict(), "d": d}, tmp_path / "batch.pt")
    one.update(d)
    script = tmp_path / "worker.py"
    script.write_text(WORKER.format(toy=repr({k: v for k, v in TOY.items()})))
    _torchrun([str(script), str(tmp_path / "two"), str(tmp_path / "batch.pt"), str(tmp_path / "after.pt")], tmp_path)
    two = torch.load(tmp_path / "after.pt", weights_only=False)
    # The gradients (all-reduced by DDP, after clipping) are the single process's on the whole batch. (The
    # parameters are compared to the step size: Adam's first step is lr * g / (|g| + eps) elementwise, so an
    # element whose gradient is float noise moves by up to lr on either side.)
    grads = dict(one.ac.named_parameters())
    assert set(two["grads"]) == {n for n, q in grads.items() if q.grad is not None} and len(two["grads"]) > 10
    for n, g in two["grads"].items():
        scale = float(grads[n].grad.abs().max())
        assert torch.allclose(g, grads[n].grad, atol=1e-5 * scale + 1e-9, rtol=1e-4), n
    for k, v in one.ac.state_dict().items():
        assert torch.allclose(two["ac"][k], v, atol=1.01 * one.cfg.lr, rtol=0), k
        if "norm" in k:  # the observation normalisers saw every rank's rows: the same statistics
            assert torch.allclose(two["ac"][k], v, atol=1e-6), k
    assert two["lr"] == pytest.approx(one.lr, rel=1e-6)  # the KL that adapts the step size: the same


def test_torchrun_run_writes_from_rank_0_and_resumes_across_process_counts(tmp_path):
    """`cobotguard train policy` under torchrun: one curves row per iteration (rank 0 alone writes), a
    checkpoint and the exported policy naming 2 processes; one process resumes that checkpoint, and two
    processes resume the single process's."""
    out = tmp_path / "run"
    flags = ["--privileged", "--num-envs", "8", "--steps-per-env", "4", "--device", "cpu", "--bc-iterations", "1",
             "--checkpoint-every", "1", "--out-dir", str(out)]
    _torchrun(["-m", "cobotguard.cli", "train", "policy", *flags, "--iterations", "2"], tmp_path)
    rows = [json.loads(x) for x in (out / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2] and rows[-1]["env_steps"] == 2 * 4 * 8
    _, info = load_policy(out / "policy.pt", allow_privileged=True)
    assert info["processes"] == 2 and info["iterations"] == 2
    one = subprocess.run([sys.executable, "-m", "cobotguard.cli", "train", "policy", *flags, "--iterations", "3"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert one.returncode == 0, one.stderr[-3000:]
    _, info = load_policy(out / "policy.pt", allow_privileged=True)
    assert info["processes"] == 1 and info["iterations"] == 3
    _torchrun(["-m", "cobotguard.cli", "train", "policy", *flags, "--iterations", "4"], tmp_path)
    rows = [json.loads(x) for x in (out / "curves.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4] and rows[-1]["env_steps"] == 4 * 4 * 8
    with pytest.raises(ValueError, match="divide"):
        os.environ.update(WORLD_SIZE="3", RANK="0", LOCAL_RANK="0")
        try:
            PolicyTrainer(PolicyTrainConfig(**{**TOY, "out_dir": tmp_path / "bad"}))
        finally:
            for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
                os.environ.pop(k)
