"""The neural networks' home: model definitions and the torch plumbing that services and training share.

Role: the perception encoder-decoder with its safety critic and the P3O policy's actor are defined here, once.
The training pipelines (``cobotguard_train``) train exactly the modules that the services (``services/perception``,
``services/policy``) load, and no service imports the training package (imports flow one way: library <- services,
library <- training). Beside the models, it holds what both sides need:

- :func:`require_torch`: torch, or an error that names the ``learn`` extra (``pip install -e '.[learn]'``);
- :mod:`cobotguard.learn.device`: ``select_device("auto" | "cpu" | "cuda[:N]")``, which refuses a CUDA device that
  is not there instead of failing later inside torch;
- :mod:`cobotguard.learn.checkpoint`: atomic ``save_checkpoint`` and ``load_checkpoint`` that turns a missing or
  corrupt file into one :class:`~cobotguard.learn.checkpoint.CheckpointError` naming the file (a service must
  fail at start-up on a bad model file, before it announces itself alive).

torch is optional for the library: importing ``cobotguard.learn`` itself does not import torch (its submodules
do, at their top), and router, sim and ik never import its submodules, so they stay torch-free
(``tests/test_learn.py`` checks both).
"""

from __future__ import annotations

import importlib
from types import ModuleType

TORCH_HINT = "torch is not installed: install the learn extra (pip install -e '.[learn]'; pins in pyproject.toml)"


def require_torch() -> ModuleType:
    """The ``torch`` module; ``ModuleNotFoundError`` naming the ``learn`` extra if it is missing."""
    try:
        return importlib.import_module("torch")
    except ModuleNotFoundError as e:
        if e.name != "torch":
            raise
        raise ModuleNotFoundError(TORCH_HINT, name="torch") from e
