"""Training across the GPUs of one host with PyTorch's own engine: ``torchrun`` starts the processes,
``torch.distributed`` connects them (NCCL on CUDA, gloo on the CPU) and ``DistributedDataParallel`` all-reduces
the gradients (docs/gpu_training.md, "Several GPUs").

``cobotguard train policy`` runs unchanged alone or under ``torchrun --nproc-per-node N``: :func:`setup` reads
torchrun's environment (``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, and ``MASTER_ADDR`` / ``MASTER_PORT`` for the
rendezvous); without it (or with ``WORLD_SIZE=1``) every helper here is the identity and nothing is initialised.
Each rank simulates ``num_envs / N`` envs of its own (its own random stream), so the batch of one iteration is the
single process's at the same ``num_envs``; the statistics that the update takes over the whole batch (advantage
normalisation, the cost returns J_C, the observation normalisers, the KL that adapts the step size) are reduced
over the ranks, so that every rank takes the same step and the parameters stay equal; rank 0 alone writes
checkpoints, curves and the exported policy.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from cobotguard.learn.device import select_device


@dataclass(frozen=True)
class Dist:
    """This process's place in the run: ``rank`` of ``world`` processes (``local_rank``: its GPU on the host),
    and its ``device`` (where the collectives' tensors live: NCCL reduces only CUDA tensors)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes files and shows progress."""
        return self.rank == 0

    # ---------------------------------------------------------------------------------- collectives
    def sum(self, x: torch.Tensor) -> torch.Tensor:
        """Elementwise sum over the ranks (a new tensor; ``x`` itself alone)."""
        if not self.enabled:
            return x
        y = x.detach().clone()
        dist.all_reduce(y)
        return y

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Elementwise mean over the ranks."""
        return self.sum(x) / self.world if self.enabled else x

    def cat(self, x: torch.Tensor) -> torch.Tensor:
        """Every rank's ``x`` (the same shape on each) concatenated along dim 0, in rank order."""
        if not self.enabled:
            return x
        parts = [torch.empty_like(x) for _ in range(self.world)]
        dist.all_gather(parts, x.contiguous())
        return torch.cat(parts, 0)

    def any(self, flag: bool) -> bool:
        """True on every rank if it is on any (a collective decision, e.g. to stop for the time budget)."""
        if not self.enabled:
            return flag
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def batch_mean_std(self, x: torch.Tensor, dim: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and unbiased std of ``x`` along ``dim`` over every rank's rows: what ``x.mean(dim)`` and
        ``x.std(dim)`` give on the whole batch in one process."""
        n = self.sum(torch.tensor(float(x.shape[dim]), device=x.device, dtype=x.dtype))
        mean = self.sum(x.sum(dim)) / n
        var = self.sum(((x - mean.unsqueeze(dim)) ** 2).sum(dim)) / (n - 1)
        return mean, var.sqrt()


def world_size() -> int:
    """The number of processes torchrun started (1 without torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def setup(device: str = "auto") -> Dist:
    """This process's :class:`Dist`, with its device. Under torchrun (``WORLD_SIZE`` > 1) it joins the process
    group: on CUDA one GPU per local rank over NCCL, on the CPU gloo."""
    world = world_size()
    dev = select_device(device)
    if world <= 1:
        return Dist(device=dev)
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if dev.type == "cuda":
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return Dist(rank, world, local, dev)


def wrap(module: torch.nn.Module, d: Dist) -> torch.nn.Module:
    """``module`` in DistributedDataParallel when the run has several ranks (its buffers, the observation
    normalisers, are kept equal by the caller's reduced updates, not broadcast), else ``module`` itself."""
    if not d.enabled:
        return module
    ids = [d.device.index] if d.device.type == "cuda" else None
    return torch.nn.parallel.DistributedDataParallel(module, device_ids=ids, broadcast_buffers=False)


def teardown(ok: bool = True) -> None:
    """Leave the process group. ``ok`` (the run ended normally on this rank): first a barrier, so that no rank
    destroys its gloo group while a peer still has work in flight: a rank that left early was seen to abort at
    exit under load ("terminate called without an active exception", SIGABRT, tests/test_train_ddp.py). After
    an error no barrier: the other ranks may never reach it (they end on their own collective's timeout)."""
    if dist.is_available() and dist.is_initialized():
        try:
            if ok:
                dist.barrier()
        finally:
            dist.destroy_process_group()
