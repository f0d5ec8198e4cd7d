"""``cobotguard.learn``: torch stays out of router, sim and ik; device choice and checkpoint files."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from cobotguard.learn import require_torch
from cobotguard.learn.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from cobotguard.learn.device import select_device

HEAVY = ("torch", "viser", "warp", "cobotguard_train")

# Imports every module the CLI imports for router / sim / ik (cobotguard.cli resolves COMMANDS the same way),
# plus cobotguard.learn itself, then reports which heavy packages got loaded.
PROBE = f"""
import importlib, json, sys
import cobotguard.cli as cli
import cobotguard.learn
for name in ("router", "sim", "ik"):
    module, func = cli.COMMANDS[name][0].split(":")
    getattr(importlib.import_module(module), func)
print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}} & set({HEAVY!r}))))
"""


def test_router_sim_ik_and_learn_import_no_torch_or_viser():
    r = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1]) == []


def test_require_torch_names_the_extra_when_torch_is_missing():
    code = ("import sys; sys.modules['torch'] = None\n"
            "from cobotguard.learn import require_torch\n"
            "try:\n    require_torch()\nexcept ModuleNotFoundError as e:\n    print(e.name, '|', e)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("torch |") and "'.[learn]'" in r.stdout
    assert require_torch() is torch


def test_select_device():
    assert select_device("cpu") == torch.device("cpu")
    assert select_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        select_device("tpu")
    with pytest.raises(ValueError, match="cuda:99"):  # no GPU here, or fewer than 100 of them
        select_device("cuda:99")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sees no CUDA device"):
            select_device("cuda")


def test_checkpoint_round_trip_and_clear_errors(tmp_path):
    path = save_checkpoint(tmp_path / "sub" / "model.pt", {"w": torch.arange(3.0), "step": 7})
    assert not (tmp_path / "sub" / "model.pt.tmp").exists()
    ck = load_checkpoint(path)
    assert ck["step"] == 7 and torch.equal(ck["w"], torch.arange(3.0))
    with pytest.raises(CheckpointError, match="no such checkpoint file"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:40])  # a file cut short, as a killed copy leaves it
    with pytest.raises(CheckpointError, match="bad.pt: not a readable torch checkpoint"):
        load_checkpoint(bad)
