"""AdamW with per-group learning rates and the one-cycle cosine schedule with linear warm-up."""
from __future__ import annotations

import math

import torch


def lr_factor(it: int, total: int, warmup_iters: int, warmup_ratio: float, min_lr_ratio: float) -> float:
    """Multiplier of the base learning rate at iteration ``it`` of ``total``.

    Linear from ``warmup_ratio`` to 1 over ``warmup_iters`` (capped at ``total``), then a
    half cosine from 1 down to ``min_lr_ratio`` at the last iteration.
    """
    warm = min(int(warmup_iters), max(int(total) - 1, 0))
    if warm > 0 and it < warm:
        return warmup_ratio + (1.0 - warmup_ratio) * it / warm
    span = max(int(total) - 1 - warm, 1)
    t = min(max(it - warm, 0) / span, 1.0)
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def build_optimizer(model, opt_cfg: dict, lr_scale: float = 1.0) -> torch.optim.AdamW:
    """AdamW over ``model.param_groups(lr, backbone_lr, weight_decay)``."""
    groups = model.param_groups(opt_cfg["lr"] * lr_scale, opt_cfg["backbone_lr"] * lr_scale,
                                opt_cfg["weight_decay"])
    groups = [g for g in groups if len(list(g["params"])) > 0]
    if not groups:
        raise ValueError("model.param_groups returned no parameters to train")
    return torch.optim.AdamW(groups, lr=opt_cfg["lr"] * lr_scale, betas=tuple(opt_cfg["betas"]),
                             weight_decay=opt_cfg["weight_decay"])


def build_scheduler(optimizer, total_iters: int, sched_cfg: dict) -> torch.optim.lr_scheduler.LambdaLR:
    """Per-iteration LambdaLR of :func:`lr_factor` (applied to every group's own base lr)."""
    w, wr, mr = sched_cfg["warmup_iters"], sched_cfg["warmup_ratio"], sched_cfg["min_lr_ratio"]
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda it: lr_factor(it, total_iters, w, wr, mr))
