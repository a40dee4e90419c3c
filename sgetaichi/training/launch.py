"""Process set-up shared by tools/train.py and tools/test.py: GPU pinning, engine and torch.distributed."""
from __future__ import annotations

import os


def pin_gpu_per_rank(ti_arch: str) -> None:
    """Under torchrun with several ranks, show each process only its own GPU.

    Taichi's CUDA backend runs on the first visible device, so each rank must see
    exactly GPU LOCAL_RANK; this must run before torch or taichi touch CUDA.
    """
    if ti_arch == "cpu" or int(os.environ.get("WORLD_SIZE", "1")) <= 1 or "LOCAL_RANK" not in os.environ:
        return
    local = int(os.environ["LOCAL_RANK"])
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is None:
        os.environ["CUDA_VISIBLE_DEVICES"] = str(local)
        return
    ids = [v for v in visible.split(",") if v.strip()]
    if len(ids) > 1:
        if local >= len(ids):
            raise RuntimeError(f"LOCAL_RANK {local} but CUDA_VISIBLE_DEVICES={visible!r} lists {len(ids)} GPUs")
        os.environ["CUDA_VISIBLE_DEVICES"] = ids[local]


def start(ti_arch: str):
    """``engine.init(ti_arch)`` then join the torchrun job; returns the DistContext."""
    pin_gpu_per_rank(ti_arch)
    import engine

    from . import distributed as dist_mod

    arch = engine.init(ti_arch)
    return dist_mod.init_distributed("cuda" if arch == "cuda" else "cpu")
