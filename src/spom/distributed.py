"""Training on several processes: `torchrun --nproc_per_node N spom train ...` (data parallel).

Every process builds the same epoch's batches (the same seed) and takes its slice of each batch;
the slices' gradients are summed over the processes by one all-reduce a step, and the head's
BatchNorm normalises with the statistics of the whole batch. So N processes train the model one
process would, up to the order of floating-point sums, except for dropout, whose masks are drawn
per process. Each process reads only its slice of every batch: from the feature store, its
features of the samples it trains on. Process 0 extracts the features first (the others then
find them in the cache), and alone writes checkpoints, logs and reports.

Backends: NCCL between CUDA devices (one per process: cuda:LOCAL_RANK), gloo on CPUs.
"""

from __future__ import annotations

import datetime
import logging
import os
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn as nn

from spom.errors import SpomError

# Process 0 may extract every feature of a dataset while the others wait at the barrier.
_TIMEOUT = datetime.timedelta(hours=12)


@dataclass(frozen=True)
class Group:
    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0

    def share(self, n: int) -> slice:
        """This process's contiguous slice of a batch of n samples."""
        bounds = [n * r // self.world for r in range(self.world + 1)]
        return slice(bounds[self.rank], bounds[self.rank + 1])


def from_env(device: torch.device) -> Group | None:
    """The process group torchrun set up (WORLD_SIZE > 1), joined; None in a single process.
    A CUDA device becomes this process's own: cuda:LOCAL_RANK."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return None
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        if local >= torch.cuda.device_count():
            raise SpomError(f"torchrun: process {rank} has LOCAL_RANK {local} but this machine has "
                            f"{torch.cuda.device_count()} CUDA device(s); use --nproc_per_node <= that")
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    elif device.type != "cpu":
        raise SpomError(f"--device {device}: training on several processes runs on CUDA or CPU")
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=_TIMEOUT)
    if rank:  # process 0 tells the person watching; the others only warn
        logging.getLogger("spom").setLevel(logging.WARNING)
    return Group(rank, world, device)


@contextmanager
def main_first(group: Group | None):
    """The block runs on process 0 first, then on the others (which find its work cached)."""
    if group is not None and not group.main:
        dist.barrier()
    yield
    if group is not None and group.main:
        dist.barrier()


def sum_gradients(model: nn.Module) -> None:
    """Every process's gradients replaced by their sum over the processes (one all-reduce)."""
    params = [p for p in model.parameters() if p.requires_grad]
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    offset = 0
    for p in params:
        n = p.numel()
        p.grad = flat[offset:offset + n].view_as(p).clone()
        offset += n


def total_over_processes(value: float, device: torch.device) -> float:
    """The sum of a number over the processes."""
    t = torch.tensor([value], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return float(t)


class WholeBatchNorm1d(nn.BatchNorm1d):
    """BatchNorm1d over the whole batch of all processes, on any backend (torch's SyncBatchNorm
    runs on GPUs only): sums of x and x² all-reduced, differentiably."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        from torch.distributed.nn.functional import all_reduce

        c = x.shape[1]
        stats = all_reduce(torch.cat([x.sum(0), (x * x).sum(0), x.new_tensor([x.shape[0]])]))
        n = stats[-1]
        mean = stats[:c] / n
        var = stats[c:2 * c] / n - mean * mean
        with torch.no_grad():  # as BatchNorm1d: the running variance is the unbiased one
            self.num_batches_tracked.add_(1)
            self.running_mean.lerp_(mean, self.momentum)
            self.running_var.lerp_(var * n / (n - 1).clamp(min=1), self.momentum)
        return (x - mean) / torch.sqrt(var + self.eps) * self.weight + self.bias


def whole_batch_norm(model: nn.Module) -> None:
    """The model's own BatchNorm1d layers normalise over all processes' samples (same state)."""
    for m in model.modules():
        if type(m) is nn.BatchNorm1d:
            m.__class__ = WholeBatchNorm1d
