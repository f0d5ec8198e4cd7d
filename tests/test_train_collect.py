"""The data-collection CLI, smoke-run with a tiny budget: chunks, manifest, and byte-identical resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
from cobotguard_train.collect import CollectConfig, run


def _args(out, chunks):
    return ["--out", str(out), "--scenario", "dynamic", "--num-envs", "2", "--num-chunks", str(chunks),
            "--steps-per-chunk", "3", "--seed", "4"]


def test_cli_writes_documented_chunks(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(["shared", "training", os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-m", "cobotguard_train.collect", *_args(tmp_path / "d", 2)],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert m["format"] == "cobotguard-perception-v1" and m["chunks"] == ["chunk_000000.npz", "chunk_000001.npz"]
    with np.load(tmp_path / "d" / "chunk_000001.npz") as z:
        assert z["voxels"].shape == (6, 12, 20, 12) and z["voxels"].dtype == np.uint8
        assert z["esdf"].dtype == np.float16 and z["q"].shape == (6, 6)
        assert set(m["fields"]) == set(z.files)
        assert z["t"].tolist() == [4, 4, 5, 5, 6, 6]  # step-major, env-minor


def test_resume_continues_identically(tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    run(CollectConfig(**_kw(full, 3)), progress=False)
    run(CollectConfig(**_kw(part, 1)), progress=False)
    run(CollectConfig(**_kw(part, 3)), progress=False)  # resumes at chunk 1
    for k in range(3):
        with np.load(full / f"chunk_{k:06d}.npz") as a, np.load(part / f"chunk_{k:06d}.npz") as b:
            for key in a.files:
                np.testing.assert_array_equal(a[key], b[key])


def _kw(out, chunks):
    from pathlib import Path

    return dict(out=Path(out), scenario="dynamic", num_envs=2, num_chunks=chunks, steps_per_chunk=3, seed=4)
