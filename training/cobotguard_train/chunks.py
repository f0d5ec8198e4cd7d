"""The resumable training loop shared by the pipelines: iterate to a total, log every row to ``curves.jsonl``,
checkpoint every ``checkpoint_every`` iterations and when a chunk's wall-clock budget runs out (device calls
are limited to minutes: a run is a series of chunks, each resuming from the last checkpoint)."""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import torch
from tqdm import tqdm

log = logging.getLogger(__name__)


def resume_stream(gen: torch.Generator, state: torch.Tensor | None, fallback_seed: int) -> bool:
    """Go on with a checkpoint's random stream on ``gen`` (True). A state from another device kind (a CUDA run
    resumed on the CPU: the sizes differ and it cannot be set) is logged and, like no state, gives a fresh
    stream at ``fallback_seed`` (False)."""
    if state is not None:
        try:
            gen.set_state(state.cpu())
            return True
        except RuntimeError:
            log.warning("the checkpoint's random state is from another device kind; a fresh stream at seed %d",
                        fallback_seed)
    gen.manual_seed(fallback_seed)
    return False


def run_chunk(step: Callable[[], dict], iteration: Callable[[], int], save: Callable[[], None], *, total: int,
              out_dir: Path, budget_min: float, checkpoint_every: int, desc: str,
              postfix: Callable[[dict], dict], progress: bool = True, dist=None) -> dict:
    """Call ``step()`` (one iteration, returns its row) until ``iteration()`` reaches ``total`` or the budget
    (minutes, 0 = none) is spent; ``save()`` writes the checkpoint. Returns the last row. ``dist``: a
    ``distributed.Dist`` of several processes: only its rank 0 logs, shows progress and saves, and the ranks stop
    together (the budget decision is reduced over them)."""
    main = dist is None or dist.main
    t0 = time.monotonic()
    row: dict = {}
    bar = tqdm(total=total, initial=iteration(), desc=desc, unit="it", disable=not (progress and main))
    log_path = Path(out_dir) / "curves.jsonl" if main else Path(os.devnull)
    with open(log_path, "a") as log:
        while iteration() < total:
            row = step()
            row["wall_s"] = round(time.monotonic() - t0, 2)
            log.write(json.dumps({k: (None if isinstance(v, float) and math.isnan(v) else v)
                                  for k, v in row.items()}) + "\n")
            log.flush()
            bar.update(1)
            bar.set_postfix(**postfix(row))
            out_of_time = budget_min > 0 and time.monotonic() - t0 > 60 * budget_min
            if dist is not None:
                out_of_time = dist.any(out_of_time)
            if main and (iteration() % checkpoint_every == 0 or out_of_time):
                save()
            if out_of_time:
                break
    bar.close()
    if main:
        save()
    return row
