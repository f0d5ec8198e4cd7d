"""Choosing the torch device from a config string, with the error at the choice, not deep inside torch."""

from __future__ import annotations

import re

from cobotguard.learn import require_torch

torch = require_torch()

DEVICE_CHOICES = ("auto", "cpu", "cuda", "cuda:N")


def select_device(name: str = "auto") -> torch.device:
    """``"auto"`` -> the first CUDA device if torch sees one, else the CPU; ``"cpu"``; ``"cuda"`` / ``"cuda:N"``.

    A CUDA device that torch does not see (no GPU, a CPU-only torch build, an index past ``device_count``) is a
    ``ValueError`` that says so, instead of a torch error at the first tensor moved there.
    """
    key = name.strip().lower()
    if key == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if key == "cpu":
        return torch.device("cpu")
    m = re.fullmatch(r"cuda(?::(\d+))?", key)
    if m is None:
        raise ValueError(f"unknown device {name!r}; choose one of {', '.join(DEVICE_CHOICES)}")
    if not torch.cuda.is_available():
        raise ValueError(f"device {name!r}: torch {torch.__version__} sees no CUDA device "
                         f"(built with CUDA {torch.version.cuda}); use --device cpu or auto")
    index = int(m.group(1) or 0)
    if index >= torch.cuda.device_count():
        raise ValueError(f"device {name!r}: only {torch.cuda.device_count()} CUDA device(s) visible")
    return torch.device("cuda", index)
