"""torch.distributed set-up for torchrun jobs, and the collective helpers the loops use.

Launch with ``torchrun --nproc_per_node=G tools/train.py CONFIG`` (or several
nodes with ``--nnodes/--node_rank/--master_addr``). Each process reads RANK,
WORLD_SIZE and LOCAL_RANK from the environment; a run without them is a
single-process job and every helper below degrades to a no-op. The backend is
NCCL on GPUs and gloo on CPUs.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device_type: str = "cpu", backend: str | None = None) -> DistContext:
    """Join the torchrun job described by the environment (or make a single-process context).

    Args:
        device_type: "cpu" or "cuda"; on CUDA each process takes GPU LOCAL_RANK.
        backend: "nccl" / "gloo"; default NCCL on CUDA, gloo on CPU.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device_type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("init_distributed(device_type='cuda'): no CUDA GPU is visible")
        # One visible GPU per process (see launch.pin_gpu_per_rank), or all of them.
        index = 0 if torch.cuda.device_count() == 1 else local
        if index >= torch.cuda.device_count():
            raise RuntimeError(f"LOCAL_RANK {local} but only {torch.cuda.device_count()} GPUs are visible")
        torch.cuda.set_device(index)
        device = torch.device("cuda", index)
    else:
        device = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend or ("nccl" if device_type == "cuda" else "gloo"))
    if dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
    return DistContext(rank, world, local, device)


def current() -> DistContext:
    """The context of an already initialised process group (or the single-process one)."""
    if not dist.is_initialized():
        return DistContext()
    return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def barrier(ctx: DistContext) -> None:
    if ctx.enabled:
        dist.barrier()


def all_gather_objects(obj, ctx: DistContext) -> list:
    """Every rank's ``obj`` (picklable), in rank order; [obj] in a single process."""
    if not ctx.enabled:
        return [obj]
    out = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def mean_scalars(values: dict, ctx: DistContext) -> dict:
    """``{name: float}`` averaged over the ranks that report each name (a collective call)."""
    if not ctx.enabled:
        return dict(values)
    sums: dict = {}
    for part in all_gather_objects({k: float(v) for k, v in values.items()}, ctx):
        for k, v in part.items():
            total, n = sums.get(k, (0.0, 0))
            sums[k] = (total + v, n + 1)
    return {k: total / n for k, (total, n) in sorted(sums.items())}


def any_rank(flags: list, ctx: DistContext) -> list:
    """Element-wise OR of a list of bools over the ranks (a collective call); the list itself alone."""
    if not ctx.enabled:
        return [bool(f) for f in flags]
    t = torch.tensor([float(bool(f)) for f in flags], device=ctx.device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return [bool(v) for v in t.tolist()]


def shard_scenes(scene_ids: list, ctx: DistContext) -> list:
    """This rank's whole scenes (round robin), so that streaming evaluation keeps each scene on one rank."""
    return list(scene_ids)[ctx.rank::ctx.world_size]


def wrap_ddp(model: torch.nn.Module, ctx: DistContext, find_unused_parameters: bool = True):
    """``model`` in DistributedDataParallel when the job has several ranks (else unchanged)."""
    if not ctx.enabled:
        return model
    from torch.nn.parallel import DistributedDataParallel as DDP

    ids = [ctx.device.index] if ctx.device.type == "cuda" else None
    return DDP(model, device_ids=ids, find_unused_parameters=find_unused_parameters)


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") and isinstance(
        model, torch.nn.parallel.DistributedDataParallel) else model


def cleanup(ctx: DistContext) -> None:
    if ctx.enabled and dist.is_initialized():
        dist.destroy_process_group()
