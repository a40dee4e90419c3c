"""Loss terms: mask-decoder set losses, the Gaussian semantic loss, and (in lifting.py) the depth loss."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def dice_loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Sum over rows of 1 - Dice between sigmoid(logits) (M, P) and targets (M, P)."""
    s = logits.float().sigmoid()
    t = targets.to(s.dtype)
    return (1 - (2 * (s * t).sum(-1) + 1) / (s.sum(-1) + t.sum(-1) + 1)).sum()


def set_losses(class_logits, point_logits, targets_cls, matched_q, matched_pts, num_masks: float, cfg: dict) -> dict:
    """Mask2Former losses of one decoder layer, over the batch.

    Args:
        class_logits: (B, Q, C+1); targets_cls: (B, Q) class index per query
            (C = no object); point_logits: (B, Q, P) mask logits at the sampled points.
        matched_q: list per sample of (M_b,) matched query indices;
        matched_pts: list per sample of (M_b, P) targets at the points.
        num_masks: the normaliser (matched segments in the batch, at least 1).
    Returns:
        {"cls", "mask", "dice"} unweighted scalars.
    """
    n_cls = class_logits.shape[-1]
    weight = torch.ones(n_cls, dtype=class_logits.dtype, device=class_logits.device)
    weight[-1] = cfg["no_object_weight"]
    cls = F.cross_entropy(class_logits.flatten(0, 1), targets_cls.flatten(), weight=weight)
    mask = point_logits.sum() * 0.0
    dice = point_logits.sum() * 0.0
    for b, (q, t) in enumerate(zip(matched_q, matched_pts)):
        if len(q) == 0:
            continue
        lg = point_logits[b, q]
        mask = mask + F.binary_cross_entropy_with_logits(lg, t.to(lg.dtype), reduction="none").mean(-1).sum()
        dice = dice + dice_loss(lg, t)
    return {"cls": cls, "mask": mask / num_masks, "dice": dice / num_masks}


def gaussian_semantic_loss(class_probs: torch.Tensor, occupancy: torch.Tensor, target_index: torch.Tensor,
                           valid: torch.Tensor | None, free_weight: float) -> torch.Tensor:
    """NLL of the splatted distribution [alpha * p(c), 1 - alpha] over voxels.

    Args:
        class_probs: (B, C-1, X, Y, Z) alpha * p(c) (probabilistic splat output);
        occupancy: (B, X, Y, Z) alpha; target_index: (B, X, Y, Z) model class index,
        C-1 = free; valid: optional (B, X, Y, Z) bool voxels to count.
        free_weight: the weight of free voxels (the others weigh 1).
    Returns:
        the weighted mean NLL (scalar).
    """
    probs = torch.cat([class_probs.float(), (1 - occupancy.float())[:, None]], dim=1).clamp(1e-6, 1.0)
    nll = -probs.log().gather(1, target_index[:, None]).squeeze(1)
    return _free_weighted_mean(nll, target_index, class_probs.shape[1], valid, free_weight)


def _free_weighted_mean(loss, target_index, free: int, valid, free_weight: float) -> torch.Tensor:
    """Mean of per-voxel ``loss`` with free voxels (index ``free``) weighted ``free_weight``,
    the others 1, and voxels where ``valid`` is False left out."""
    w = torch.where(target_index == free, free_weight, 1.0).to(loss.dtype)
    if valid is not None:
        w = w * valid.to(loss.dtype)
    return (loss * w).sum() / w.sum().clamp_min(1e-6)


def voxel_semantic_loss(logits: torch.Tensor, target_index: torch.Tensor, valid: torch.Tensor | None,
                        free_weight: float) -> torch.Tensor:
    """Weighted mean cross-entropy of per-voxel class logits.

    Args:
        logits: (B, C, X, Y, Z) over the model's class indices, C-1 = free;
        target_index: (B, X, Y, Z) model class index; valid: optional (B, X, Y, Z) bool.
        free_weight: the weight of free voxels (the others weigh 1).
    Returns:
        the weighted mean (scalar, float32).
    """
    ce = F.cross_entropy(logits.float(), target_index, reduction="none")
    return _free_weighted_mean(ce, target_index, logits.shape[1] - 1, valid, free_weight)
