"""Loss terms: mask-decoder set losses, the Gaussian semantic loss, and (in lifting.py) the depth loss."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def dice_loss(logits: torch.Tensor, targets: torch.Tensor, row_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Sum over rows of 1 - Dice between sigmoid(logits) (M, P) and targets (M, P), each row times
    ``row_weight`` (M,) if given."""
    s = logits.float().sigmoid()
    t = targets.to(s.dtype)
    per_row = 1 - (2 * (s * t).sum(-1) + 1) / (s.sum(-1) + t.sum(-1) + 1)
    return (per_row if row_weight is None else per_row * row_weight.to(per_row.dtype)).sum()


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25,
                       gamma: float = 2.0) -> torch.Tensor:
    """Element-wise focal loss (RetinaNet) of logits and {0, 1} targets of the same shape.

    ``alpha`` weighs positives (``1 - alpha`` negatives); a negative ``alpha`` turns the
    weighting off. ``(1 - p_t) ** gamma`` scales down the easy elements.
    """
    t = targets.to(logits.dtype)
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, t, reduction="none")
    p_t = p * t + (1 - p) * (1 - t)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = loss * (alpha * t + (1 - alpha) * (1 - t))
    return loss


def class_loss(class_logits: torch.Tensor, targets_cls: torch.Tensor, num_masks: float, cfg: dict,
               query_weight: torch.Tensor | None = None) -> torch.Tensor:
    """The classification loss of one decoder layer (unweighted scalar).

    Args:
        class_logits: (B, Q, C+1), last index = no object; targets_cls: (B, Q) class index
            per query (C = no object).
        num_masks: matched segments in the batch (the focal loss's normaliser).
        cfg: the ``model.loss`` section: ``class_loss`` "ce" (softmax cross-entropy over
            C+1, the no-object class weighted ``no_object_weight``, weighted mean over
            queries) or "focal" (sigmoid focal loss over the C classes, no object = all
            zeros, the no-object logit unused, summed and divided by ``num_masks``, as
            Deformable DETR / LaGS), ``focal_alpha``, ``focal_gamma``.
        query_weight: optional (Q,) or (B, Q) per-query factor (a stream's class weight, a
            matched thing's weight); None = 1.
    """
    kind = cfg.get("class_loss", "ce")
    n_cls = class_logits.shape[-1]
    if kind == "ce":
        weight = torch.ones(n_cls, dtype=class_logits.dtype, device=class_logits.device)
        weight[-1] = cfg["no_object_weight"]
        if query_weight is None:
            return F.cross_entropy(class_logits.flatten(0, 1), targets_cls.flatten(), weight=weight)
        ce = F.cross_entropy(class_logits.flatten(0, 1), targets_cls.flatten(), weight=weight, reduction="none")
        w = weight[targets_cls.flatten()]
        qw = query_weight.to(ce.dtype).expand(targets_cls.shape).flatten()
        return (ce * qw).sum() / w.sum()
    if kind == "focal":
        onehot = F.one_hot(targets_cls, n_cls)[..., :-1]
        fl = sigmoid_focal_loss(class_logits[..., :-1].float(), onehot, cfg.get("focal_alpha", 0.25),
                                cfg.get("focal_gamma", 2.0)).sum(-1)
        if query_weight is not None:
            fl = fl * query_weight.to(fl.dtype)
        return fl.sum() / num_masks
    raise ValueError(f"model.loss.class_loss must be 'ce' or 'focal', got {kind!r}")


def mask_bce(logits: torch.Tensor, targets: torch.Tensor, pos_weight: float = 1.0,
             row_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Sum over rows of the mean over points of BCE between mask logits (M, P) and targets (M, P),
    each row times ``row_weight`` (M,) if given; positives weighted ``pos_weight`` (LaGS weighs
    instance-mask positives 8: a mask is mostly negatives)."""
    pw = None if pos_weight == 1.0 else torch.tensor(pos_weight, dtype=logits.dtype, device=logits.device)
    per_row = F.binary_cross_entropy_with_logits(logits, targets.to(logits.dtype), reduction="none",
                                                 pos_weight=pw).mean(-1)
    return (per_row if row_weight is None else per_row * row_weight.to(per_row.dtype)).sum()


def box_l1_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Sum of ``weight`` * |pred - target| over boxes (M, 10) and their components (unweighted scalar;
    ``weight`` (M, 10) is 0 for components without a target, e.g. an unknown velocity)."""
    return ((pred.float() - target.float()).abs() * weight.float()).sum()


def gaussian_semantic_loss(class_probs: torch.Tensor, occupancy: torch.Tensor, target_index: torch.Tensor,
                           valid: torch.Tensor | None, free_weight: float,
                           class_weight: torch.Tensor | None = None) -> torch.Tensor:
    """NLL of the splatted distribution [alpha * p(c), 1 - alpha] over voxels.

    Args:
        class_probs: (B, C-1, X, Y, Z) alpha * p(c) (probabilistic splat output);
        occupancy: (B, X, Y, Z) alpha; target_index: (B, X, Y, Z) model class index,
        C-1 = free; valid: optional (B, X, Y, Z) bool voxels to count.
        free_weight: the weight of free voxels (the others weigh 1);
        class_weight: optional (C,) weight per class index, multiplying the above (e.g. things
        weighted up: they are a few hundred of the tens of thousands of visible voxels).
    Returns:
        the weighted mean NLL (scalar).
    """
    probs = torch.cat([class_probs.float(), (1 - occupancy.float())[:, None]], dim=1).clamp(1e-6, 1.0)
    nll = -probs.log().gather(1, target_index[:, None]).squeeze(1)
    return _free_weighted_mean(nll, target_index, class_probs.shape[1], valid, free_weight, class_weight)


def _free_weighted_mean(loss, target_index, free: int, valid, free_weight: float,
                        class_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of per-voxel ``loss`` with free voxels (index ``free``) weighted ``free_weight``,
    the others 1 (times ``class_weight[target]`` if given), and voxels where ``valid`` is False
    left out."""
    w = torch.where(target_index == free, free_weight, 1.0).to(loss.dtype)
    if class_weight is not None:
        w = w * class_weight.to(device=loss.device, dtype=loss.dtype)[target_index]
    if valid is not None:
        w = w * valid.to(loss.dtype)
    return (loss * w).sum() / w.sum().clamp_min(1e-6)


def voxel_semantic_loss(logits: torch.Tensor, target_index: torch.Tensor, valid: torch.Tensor | None,
                        free_weight: float, class_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Weighted mean cross-entropy of per-voxel class logits.

    Args:
        logits: (B, C, X, Y, Z) over the model's class indices, C-1 = free;
        target_index: (B, X, Y, Z) model class index; valid: optional (B, X, Y, Z) bool.
        free_weight: the weight of free voxels (the others weigh 1);
        class_weight: optional (C,) weight per class index, multiplying the above.
    Returns:
        the weighted mean (scalar, float32).
    """
    ce = F.cross_entropy(logits.float(), target_index, reduction="none")
    return _free_weighted_mean(ce, target_index, logits.shape[1] - 1, valid, free_weight, class_weight)
