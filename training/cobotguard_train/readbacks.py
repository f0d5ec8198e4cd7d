"""Which operators read a tensor's value back to Python (``.item()`` / ``bool(t)``, ``nonzero``, ``is_nonzero``):
on a GPU each one stalls the launch queue until the device catches up (docs/training_sim.md, "Reads back to the
host"). :class:`ReadBacks` records them by a torch dispatch mode, on any device, for ``bench/readbacks.py`` and the
tests that pin a loop's count."""

from __future__ import annotations

import collections
import traceback
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

READ_BACKS = ("aten._local_scalar_dense.default", "aten.nonzero.default", "aten.is_nonzero.default")
ROOT = str(Path(__file__).resolve().parents[2]) + "/"


class ReadBacks(TorchDispatchMode):
    """While active: ``calls``, every read-back as (operator, input dtype); with ``sites``, also a count by
    (short operator name, the repository's innermost call site, input dtype)."""

    def __init__(self, sites: bool = False):
        super().__init__()
        self.calls: list[tuple[str, torch.dtype]] = []
        self.sites: collections.Counter | None = collections.Counter() if sites else None

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if str(func) in READ_BACKS:
            self.calls.append((str(func), args[0].dtype))
            if self.sites is not None:
                ours = [f for f in traceback.extract_stack() if f.filename.startswith(ROOT)
                        and "/.venv/" not in f.filename and not f.filename.endswith("readbacks.py")]
                site = f"{ours[-1].filename[len(ROOT):]}:{ours[-1].lineno}" if ours else "?"
                self.sites[(str(func).split(".")[1], site, args[0].dtype)] += 1
        return func(*args, **(kwargs or {}))
