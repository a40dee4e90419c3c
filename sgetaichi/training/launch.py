"""Process set-up shared by tools/train.py, tools/test.py and the loops.

GPU pinning, engine and torch.distributed start-up, thread count, seeding and the
autocast context. The trainer and the evaluation both import from here (and not
from each other).
"""
from __future__ import annotations

import contextlib
import os
import random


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


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (all devices) global streams."""
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def set_threads(num_threads) -> None:
    """``torch.set_num_threads`` when a count is given.

    On a small shared CPU, one thread per process is often several times faster in
    wall time than oversubscribed OpenMP threads that spin while waiting.
    """
    import torch

    if num_threads:
        if int(num_threads) < 1:
            raise ValueError(f"train.num_threads must be >= 1 or null, got {num_threads}")
        torch.set_num_threads(int(num_threads))


#: glibc's mallopt parameters (malloc.h): M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD.
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_MMAP_THRESHOLD_MAX = 32 * 1024 * 1024   # glibc's ceiling for M_MMAP_THRESHOLD on 64-bit hosts


def configure_allocator(mode: str) -> bool:
    """``"keep"``: tell glibc's malloc to keep freed memory for the next allocation; ``"system"``: leave it.

    A training step at CPU scale allocates and frees hundreds of tensors of 1-30 MB (the
    (C, X, Y, Z) volumes and their gradients). With glibc's defaults most of them are fresh
    ``mmap`` regions that the kernel zero-fills page by page on first touch and unmaps when
    freed, every step. "keep" serves them from the heap instead: every block up to 32 MB
    (glibc's ceiling) comes from the heap, and freed memory is never trimmed, so the
    process holds its peak. Process-wide and one-way: the first "keep" stays. Returns True
    when the setting was applied (False for "system" and where libc has no ``mallopt``,
    e.g. macOS or musl, where this is a no-op).
    """
    if mode not in ("keep", "system"):
        raise ValueError(f"train.allocator must be 'keep' or 'system', got {mode!r}")
    if mode == "system":
        return False
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX) and mallopt(_M_TRIM_THRESHOLD, 2**31 - 1)
                and mallopt(_M_TOP_PAD, 64 * 1024 * 1024))


def autocast_context(device, amp: str):
    """bf16 autocast on CUDA for ``amp="auto"`` / ``"bf16"``; ``"bf16"`` also on CPU; else nothing.

    ``device`` is a ``torch.device``.
    """
    import torch

    if amp not in ("auto", "bf16", "none"):
        raise ValueError(f"train.amp must be 'auto', 'bf16' or 'none', got {amp!r}")
    if amp == "none" or (amp == "auto" and device.type != "cuda"):
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)
