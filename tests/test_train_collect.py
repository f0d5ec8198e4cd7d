"""``cobotguard collect``, smoke-run with a tiny budget: chunks, manifest, progress, resume, clear errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cobotguard_train.collect import CollectConfig, main, run


def _args(out, chunks):
    return ["--out", str(out), "--task", "dynamic", "--num-envs", "2", "--num-chunks", str(chunks),
            "--steps-per-chunk", "3", "--seed", "4"]


def _collect(*args, cwd):
    """``cobotguard collect`` as a user runs it: the installed CLI, from another folder, no PYTHONPATH."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    cli = Path(sys.executable).with_name("cobotguard")
    return subprocess.run([str(cli), "collect", *args], env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_cli_writes_documented_chunks(tmp_path):
    r = _collect(*_args(tmp_path / "d", 2), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "collect: 100%" in r.stderr and "6/6" in r.stderr  # the progress bar, on stderr: 2 chunks x 3 steps
    assert json.loads(r.stdout) == {"out": str(tmp_path / "d"), "format": "cobotguard-perception-v2", "chunks": 2,
                                    "frames": 12}
    m = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert m["format"] == "cobotguard-perception-v2" and m["chunks"] == ["chunk_000000.npz", "chunk_000001.npz"]
    assert m["collect"]["task"] == "dynamic" and m["task"]["obstacles"]["moving_prob"] == 1.0
    with np.load(tmp_path / "d" / "chunk_000001.npz") as z:
        assert z["voxels"].shape == (6, 12, 20, 12) and z["voxels"].dtype == np.uint8
        assert z["esdf"].dtype == np.float16 and z["q"].shape == (6, 6)
        assert set(m["fields"]) == set(z.files)
        t = z["t"].reshape(3, 2)  # step-major, env-minor; envs start at random points of their episodes
        assert ((t[1:] - t[:-1] == 1) | (t[1:] == 0)).all() and t[:, 0].tolist() != t[:, 1].tolist()


def test_resume_continues_identically(tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    run(CollectConfig(**_kw(full, 3)), progress=False)
    run(CollectConfig(**_kw(part, 1)), progress=False)
    run(CollectConfig(**_kw(part, 3)), progress=False)  # resumes at chunk 1
    for k in range(3):
        with np.load(full / f"chunk_{k:06d}.npz") as a, np.load(part / f"chunk_{k:06d}.npz") as b:
            for key in a.files:
                np.testing.assert_array_equal(a[key], b[key])


def test_cli_refuses_bad_settings_and_a_damaged_resume_file(tmp_path, capsys):
    """Exit 2 and one line on stderr (main, in-process: the subprocess above already covers the entry point)."""
    with pytest.raises(SystemExit) as e:  # tyro reports a config's ValueError and exits 2
        main(["--out", str(tmp_path / "x"), "--task", "nope"])
    assert e.value.code == 2 and "unknown task 'nope'" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "x"), "--device", "cuda:99"]) == 2
    assert "cobotguard collect: device 'cuda:99'" in capsys.readouterr().err
    d = tmp_path / "d"
    run(CollectConfig(**_kw(d, 1)), progress=False)
    (d / "resume.pt").write_bytes(b"not a checkpoint")
    assert main(_args(d, 2)) == 2
    assert "resume.pt: not a readable torch checkpoint" in capsys.readouterr().err


def test_cli_names_the_extra_when_torch_is_missing():
    """An install without the learn extra: one line naming it, no traceback (torch hidden from the import)."""
    code = ("import sys; sys.modules['torch'] = None\n"
            "from cobotguard import cli\nraise SystemExit(cli.main(['collect']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "needs the Python package 'torch'" in r.stderr and "pip install -e '.[learn]'" in r.stderr


def _kw(out, chunks):
    return dict(out=Path(out), task="dynamic", num_envs=2, num_chunks=chunks, steps_per_chunk=3, seed=4)
