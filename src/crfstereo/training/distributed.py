"""Data-parallel training with ``torchrun`` and ``DistributedDataParallel``.

``torchrun --nproc_per_node=N script.py`` starts N processes and sets ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT``; :func:`init_distributed` reads them, starts the
process group (``nccl`` on CUDA, ``gloo`` on CPU) and pins each process to ``cuda:LOCAL_RANK``.
Without those variables (a plain ``python`` run) everything here is a no-op on one process, so the
same training code runs both ways.

Each rank sees a disjoint share of every epoch's seeded permutation
(:class:`ResumableDistributedSampler`); DDP averages the gradients, so N ranks with batch ``b``
take the same steps as one process with batch ``N * b`` (up to float summation order) when the
loss is a mean over the samples of the batch. Only rank 0 writes checkpoints and logs.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DistributedSampler

from crfstereo.errors import InputError

__all__ = [
    "DistributedContext",
    "ResumableDistributedSampler",
    "all_gather_objects",
    "all_reduce_mean",
    "barrier",
    "broadcast_object",
    "cleanup_distributed",
    "init_distributed",
    "is_distributed_environment",
    "wrap_model",
]


@dataclass(frozen=True)
class DistributedContext:
    """Where this process sits: ``rank`` of ``world_size``, its device, and whether it started the
    process group (and must therefore destroy it)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None
    owns_process_group: bool = False

    @property
    def is_main(self) -> bool:
        """True on rank 0, the only rank that writes files."""
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1


def is_distributed_environment() -> bool:
    """True when ``torchrun`` (or an equivalent launcher) set ``WORLD_SIZE`` > 1."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def init_distributed(
    *, device: str | torch.device | None = None, backend: str | None = None
) -> DistributedContext:
    """Join the process group described by the ``torchrun`` environment (or stay single-process).

    Args:
        device: ``"cpu"``, ``"cuda"`` or ``None`` (CUDA when available). With CUDA each process
            uses ``cuda:LOCAL_RANK``.
        backend: ``"gloo"`` or ``"nccl"``; ``None`` picks ``nccl`` for CUDA, ``gloo`` for CPU.

    Returns:
        The :class:`DistributedContext`; an already initialised process group is reused (and then
        not destroyed by :func:`cleanup_distributed`).
    """
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InputError(
            "expected a CUDA device, got none (torch.cuda.is_available() is False); fix by "
            "passing device='cpu'"
        )
    if not is_distributed_environment() and not (dist.is_available() and dist.is_initialized()):
        if device.type == "cuda" and device.index is None:
            device = torch.device("cuda", torch.cuda.current_device())
        return DistributedContext(device=device)
    for name in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"):
        if name not in os.environ and not dist.is_initialized():
            raise InputError(
                f"expected the torchrun variable {name} with WORLD_SIZE > 1, got none; fix by "
                "launching with `torchrun --nproc_per_node=N ...`"
            )
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    owns = False
    if not dist.is_initialized():
        backend = backend or ("nccl" if device.type == "cuda" else "gloo")
        dist.init_process_group(backend=backend)
        owns = True
    return DistributedContext(
        rank=dist.get_rank(),
        world_size=dist.get_world_size(),
        local_rank=local_rank,
        device=device,
        backend=dist.get_backend(),
        owns_process_group=owns,
    )


def cleanup_distributed(context: DistributedContext) -> None:
    """Destroy the process group if :func:`init_distributed` created it (after a barrier)."""
    if context.owns_process_group and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def wrap_model(model: nn.Module, context: DistributedContext) -> nn.Module:
    """``DistributedDataParallel(model)`` on several ranks, ``model`` itself on one.

    The model must already be on ``context.device``. DDP broadcasts rank 0's parameters at
    construction, so all ranks start identical.
    """
    if not context.is_distributed:
        return model
    device_ids = [context.device.index] if context.device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(model, device_ids=device_ids)


def barrier(context: DistributedContext) -> None:
    if context.is_distributed:
        dist.barrier()


def all_reduce_mean(value: torch.Tensor, context: DistributedContext) -> torch.Tensor:
    """The mean of ``value`` over ranks (a detached copy; ``value`` itself is unchanged)."""
    value = value.detach().clone()
    if context.is_distributed:
        dist.all_reduce(value, op=dist.ReduceOp.SUM)
        value /= context.world_size
    return value


def all_gather_objects(value: Any, context: DistributedContext) -> list[Any]:
    """``[value of rank 0, value of rank 1, ...]`` on every rank (picklable values)."""
    if not context.is_distributed:
        return [value]
    gathered: list[Any] = [None] * context.world_size
    dist.all_gather_object(gathered, value)
    return gathered


def broadcast_object(value: Any, context: DistributedContext) -> Any:
    """Rank 0's ``value`` on every rank."""
    if not context.is_distributed:
        return value
    holder = [value]
    dist.broadcast_object_list(holder, src=0)
    return holder[0]


class ResumableDistributedSampler(DistributedSampler):
    """:class:`~torch.utils.data.DistributedSampler` that can start an epoch part-way through.

    The permutation of epoch ``e`` comes from a ``torch.Generator`` seeded with ``seed + e``
    (:meth:`set_epoch`), rank ``r`` takes positions ``r, r + N, r + 2N, ...``; ``start`` drops the
    first ``start`` indices of this rank's share, i.e. the batches a resumed run already applied.
    Works on one process too (``num_replicas=1, rank=0``).
    """

    def __init__(self, dataset: Any, *, num_replicas: int, rank: int, seed: int) -> None:
        super().__init__(
            dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed, drop_last=False
        )
        self.start = 0

    def set_start(self, start: int) -> None:
        self.start = start

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())
        return iter(indices[self.start :])

    def __len__(self) -> int:
        return max(self.num_samples - self.start, 0)
