"""The process's place in a data-parallel run, read from torchrun's environment.

``torchrun --nproc_per_node N script.py`` (or ``python -m torch.distributed.run ...``) starts N
copies of a script and sets RANK, WORLD_SIZE and LOCAL_RANK (plus MASTER_ADDR / MASTER_PORT for
the rendezvous) in each. A plain ``python script.py`` sets none of them and is rank 0 of 1, with
no process group, so the same script runs both ways.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

ENV_RANK = "RANK"
ENV_WORLD_SIZE = "WORLD_SIZE"
ENV_LOCAL_RANK = "LOCAL_RANK"
BACKEND_CPU = "gloo"
BACKEND_CUDA = "nccl"


@dataclass(frozen=True)
class DistributedContext:
    """Where this process sits in the run.

    Fields:
        rank: 0. Global rank, 0 … world_size − 1.
        world_size: 1. Number of processes.
        local_rank: 0. Rank on this machine; picks the GPU (``cuda:{local_rank}``).
        device: cpu. Device this process computes on.
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        """Rank 0 writes every output; the others only compute."""
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        """True when there is a process group to talk to (world_size > 1)."""
        return self.world_size > 1


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError as exc:
        raise ValueError(
            f"environment variable {name}={value!r} is not an integer (set by torchrun)"
        ) from exc


def distributed_context(use_cuda: bool | None = None) -> DistributedContext:
    """This process's :class:`DistributedContext`; joins the process group on first call.

    Reads RANK, WORLD_SIZE and LOCAL_RANK. The device is ``cuda:{LOCAL_RANK}`` when
    ``use_cuda`` (default: whenever CUDA is available), else the CPU. With WORLD_SIZE > 1 the
    default process group is initialised once (nccl on CUDA, gloo on the CPU; env://
    rendezvous, as torchrun sets up) and later calls reuse it. Call
    :func:`cleanup_distributed` when the script is done.
    """
    world_size = _env_int(ENV_WORLD_SIZE, 1)
    rank = _env_int(ENV_RANK, 0)
    local_rank = _env_int(ENV_LOCAL_RANK, 0)
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"inconsistent torchrun environment: RANK={rank}, WORLD_SIZE={world_size}")
    if use_cuda is None:
        use_cuda = torch.cuda.is_available()
    if use_cuda:
        if not torch.cuda.is_available():
            raise RuntimeError("use_cuda=True but torch sees no CUDA device")
        if local_rank >= torch.cuda.device_count():
            raise RuntimeError(
                f"worker {local_rank} has no GPU of its own ({torch.cuda.device_count()} visible): set prior_train.processes"
                " to the number of GPUs (the config's default, 2, is for the 2-core CPU machine)"
            )
        device = torch.device("cuda", local_rank)
        # nccl picks the current device for its communicator; it must be ours before init
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if world_size > 1:
        if not dist.is_available():
            raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
        if not dist.is_initialized():
            backend = BACKEND_CUDA if device.type == "cuda" else BACKEND_CPU
            dist.init_process_group(backend=backend, init_method="env://", world_size=world_size, rank=rank)
    return DistributedContext(rank=rank, world_size=world_size, local_rank=local_rank, device=device)


def cleanup_distributed() -> None:
    """Leave the process group if one was joined (safe to call when there is none)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier(context: DistributedContext) -> None:
    """Wait for every rank (no-op for a single process)."""
    if context.is_distributed:
        if context.device.type == "cuda":
            dist.barrier(device_ids=[context.device.index])
        else:
            dist.barrier()


def all_reduce_mean(values: torch.Tensor, context: DistributedContext) -> torch.Tensor:
    """Mean of ``values`` (any shape, on ``context.device``) over ranks; returns a new tensor."""
    out = values.detach().clone()
    if context.is_distributed:
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
        out /= context.world_size
    return out


def all_gather_objects(obj: object, context: DistributedContext) -> list[object]:
    """``[obj of rank 0, obj of rank 1, …]`` on every rank (picklable objects only)."""
    if not context.is_distributed:
        return [obj]
    gathered: list[object] = [None] * context.world_size
    dist.all_gather_object(gathered, obj)
    return gathered
