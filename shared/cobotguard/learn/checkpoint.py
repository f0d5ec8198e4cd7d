"""Checkpoint files: written atomically, read back with one clear error for a missing or corrupt file.

A service that loads a model (perception, policy) must refuse to start on a bad file with a message naming it;
a training or collection run that resumes must not pick up half a file left by a killed run. Both go through
here.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from cobotguard.learn import require_torch

torch = require_torch()


class CheckpointError(RuntimeError):
    """A checkpoint file is missing or cannot be read as one; the message names the file and the cause."""


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file's bytes: how a policy file names the perception model whose latent it was trained on."""
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def atomic_write(path: Path, write: Callable[[IO[bytes]], Any]) -> None:
    """Call ``write(f)`` on ``path.tmp``, then rename it over ``path``: readers see the old file or the whole new
    one, never a partial one (``os.replace`` is atomic within a file system)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
    os.replace(tmp, path)


def save_checkpoint(path: Path, obj: Any) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (parent folders are created); returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: torch.save(obj, f))
    return path


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu", weights_only: bool = True) -> Any:
    """``torch.load`` of ``path`` onto ``map_location``; :class:`CheckpointError` if it is missing or unreadable.

    ``weights_only=True`` (tensors, containers and primitive types only) is right for model files, which may come
    from elsewhere; pass ``False`` only for a file this program wrote itself that holds its own classes.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        return torch.load(path, map_location=map_location, weights_only=weights_only)
    except Exception as e:  # torch.load raises RuntimeError, EOFError, UnpicklingError, ... for a bad file
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {e})") from e


def load_model_file(path: Path, fmt: str, what: str, build: Callable[[dict], Any]) -> tuple[Any, dict]:
    """A model file (a dict with ``format`` = ``fmt`` and ``train``) -> (``build(obj)``, its train info). A
    missing, corrupt or foreign file, or one ``build`` cannot load, is one CheckpointError naming the file."""
    obj = load_checkpoint(path, map_location="cpu", weights_only=True)
    if not isinstance(obj, dict) or obj.get("format") != fmt:
        raise CheckpointError(f"{path}: not a cobotguard {what} model file (format {fmt})")
    try:
        model = build(obj)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: {what} model does not load: {exc}") from None
    return model, dict(obj.get("train") or {})


def config_from_dict(cls, d: dict):
    """A frozen config dataclass from its saved fields (JSON-like lists back to tuples)."""
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

