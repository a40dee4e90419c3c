"""Panoptic fusion: per-voxel semantics and instance slots from query classes and masks (or the voxel head)."""
from __future__ import annotations

import torch

from .mask_decoder import mask_logits

ACTIVATIONS = ("softmax", "sigmoid")
SEMANTICS = ("queries", "voxel_head")   # model.panoptic.semantics: panoptic_fusion | voxel_head_fusion


def class_scores(class_logits: torch.Tensor, activation: str = "softmax") -> torch.Tensor:
    """Per-class probabilities (B, Q, C) of class logits (B, Q, C+1) (last index = no object).

    "softmax": over the C+1 logits, no-object column dropped (Mask2Former with
    cross-entropy); "sigmoid": independent sigmoids of the C class logits, the
    no-object logit unused (a focal-loss head, as LaGS).
    """
    if activation == "softmax":
        return class_logits.softmax(-1)[..., :-1]
    if activation == "sigmoid":
        return class_logits[..., :-1].sigmoid()
    raise ValueError(f"model.panoptic.class_activation must be one of {ACTIVATIONS}, got {activation!r}")


def panoptic_fusion(class_logits, mask_embed, mask_feats, labels, num_instance: int, cfg: dict, chunk: int = 64):
    """Fuse one frame's query predictions into voxels.

    Every voxel goes to the query with the largest score * mask probability among the
    queries scoring above ``score_threshold`` (argmax over queries); it is occupied
    where that query's own mask probability exceeds ``mask_threshold``.

    Args:
        class_logits: (B, Q, C+1) (last index = no object); mask_embed: (B, Q, D);
        mask_feats: (B, D, X, Y, Z); labels: the LabelSpace; num_instance: the first
        ``num_instance`` queries are instance queries.
        cfg: ``score_threshold`` (queries kept above it), ``mask_threshold`` (a voxel is
            occupied where its best mask probability exceeds it),
            ``class_activation``: "softmax" (default) or "sigmoid" (see :func:`class_scores`),
            ``overlap_threshold`` (default 0 = off): a query whose winning region (the
            occupied voxels it owns) is <= this fraction of its occupied region (voxels
            where its own mask exceeds ``mask_threshold``) is dropped and its voxels
            left free (Mask2Former's filter of queries mostly covered by others),
            ``stuff_label``: "owner" (a voxel takes the class of the query that owns it) or
            "sum" (a voxel owned by a stuff-labelled query takes the stuff class c with the
            largest sum over kept queries of p_q(c) * mask_q, Mask2Former's semantic
            inference: a stuff class survives when its queries also lean to a neighbour).
    Returns:
        semantics (B, X, Y, Z) int64 class ids; slot (B, X, Y, Z) int64 index of the
        instance query owning each thing voxel, -1 elsewhere; detected (B, Q_i) bool,
        whether each instance query owns at least one thing voxel; scores (B, Q_i) the
        instance queries' class scores (the probability of their predicted class).
    """
    b, q, _ = class_logits.shape
    shape = mask_feats.shape[-3:]
    probs = class_scores(class_logits, cfg.get("class_activation", "softmax"))
    score, label = probs.max(-1)
    mode = cfg.get("stuff_label", "owner")
    if mode not in ("owner", "sum"):
        raise ValueError(f"model.panoptic.stuff_label must be 'owner' or 'sum', got {mode!r}")
    overlap = float(cfg.get("overlap_threshold", 0.0) or 0.0)
    is_thing_idx = labels.index_is_thing.to(class_logits.device)
    stuff_idx = torch.nonzero(~is_thing_idx[:-1]).squeeze(1)
    sem_out, slot_out, det_out = [], [], []
    for i in range(b):
        keep = torch.nonzero(score[i] > cfg["score_threshold"]).squeeze(1)
        nvox = mask_feats[i, 0].numel()
        best = torch.full((nvox,), -1.0, device=mask_feats.device)
        owner = torch.full((nvox,), -1, dtype=torch.long, device=mask_feats.device)
        best_mask = torch.zeros(nvox, device=mask_feats.device)
        occ_count = torch.zeros(q, dtype=torch.long, device=mask_feats.device)
        stuff_score = torch.zeros(len(stuff_idx), nvox, device=mask_feats.device) if mode == "sum" else None
        for s in range(0, len(keep), chunk):  # chunked so paper-scale masks never sit in memory at once
            ids = keep[s:s + chunk]
            m = mask_logits(mask_embed[i:i + 1, ids], mask_feats[i:i + 1])[0].sigmoid()  # (k, V)
            val, arg = (m * score[i, ids, None]).max(0)
            better = val > best
            best = torch.where(better, val, best)
            owner = torch.where(better, ids[arg], owner)
            best_mask = torch.where(better, m.gather(0, arg[None])[0], best_mask)
            if overlap > 0:
                occ_count[ids] = (m > cfg["mask_threshold"]).sum(1)
            if stuff_score is not None:
                stuff_score += probs[i, ids][:, stuff_idx].T.to(m.dtype) @ m
        occupied = (owner >= 0) & (best_mask > cfg["mask_threshold"])
        if overlap > 0:
            won = torch.bincount(owner[occupied], minlength=q)
            dropped = (occ_count > 0) & (won <= overlap * occ_count)
            occupied = occupied & ~dropped[owner.clamp_min(0)]
        idx = torch.where(occupied, label[i][owner.clamp_min(0)], torch.full_like(owner, labels.num_nonfree))
        if stuff_score is not None and len(stuff_idx):
            relabel = occupied & ~is_thing_idx[idx]
            idx = torch.where(relabel, stuff_idx[stuff_score.argmax(0)], idx)
        sem = labels.to_class(idx)
        is_thing = is_thing_idx[idx]
        slot = torch.where(occupied & is_thing & (owner < num_instance), owner, torch.full_like(owner, -1))
        det = torch.zeros(num_instance, dtype=torch.bool, device=idx.device)
        det[slot[slot >= 0].unique()] = True
        sem_out.append(sem.reshape(shape))
        slot_out.append(slot.reshape(shape))
        det_out.append(det)
    return torch.stack(sem_out), torch.stack(slot_out), torch.stack(det_out), score[:, :num_instance]


def voxel_head_fusion(voxel_logits, class_logits, mask_embed, mask_feats, labels, num_instance: int, cfg: dict,
                      chunk: int = 64):
    """Voxel classes from the dense voxel head; the thing voxels' instances from the instance queries.

    ``model.panoptic.semantics: voxel_head``: a voxel's class (or free) is the argmax of the
    per-voxel head (the ``voxel_semantic_weight`` auxiliary, which reads the same fused volume
    as the masks); each voxel the head calls a thing goes to the instance query with the
    largest score * mask probability among those scoring above ``score_threshold`` with a thing
    class, whatever that query's own mask threshold says. A thing voxel no such query exists
    for keeps its class and no instance. The queries' class scores still drive the tracker.

    Args:
        voxel_logits: (B, C+1, X, Y, Z), the last channel free; the rest as :func:`panoptic_fusion`.
    Returns:
        as :func:`panoptic_fusion`.
    """
    probs = class_scores(class_logits, cfg.get("class_activation", "softmax"))
    score, label = probs.max(-1)
    is_thing_idx = labels.index_is_thing.to(class_logits.device)
    idx_all = voxel_logits.argmax(1).flatten(1)   # (B, V) in [0, C]; C = free
    sem_out, slot_out, det_out = [], [], []
    for i in range(class_logits.shape[0]):
        idx = idx_all[i]
        pos = torch.nonzero(is_thing_idx[idx]).squeeze(1)   # the voxels the head calls a thing
        keep = torch.nonzero((score[i, :num_instance] > cfg["score_threshold"])
                             & is_thing_idx[label[i, :num_instance]]).squeeze(1)
        best = torch.full((len(pos),), -1.0, device=idx.device)
        owner = torch.full((len(pos),), -1, dtype=torch.long, device=idx.device)
        for s in range(0, len(keep), chunk):
            ids = keep[s:s + chunk]
            m = mask_logits(mask_embed[i:i + 1, ids], mask_feats[i:i + 1], pos[None])[0].sigmoid()  # (k, T)
            val, arg = (m * score[i, ids, None]).max(0)
            better = val > best
            best, owner = torch.where(better, val, best), torch.where(better, ids[arg], owner)
        slot = torch.full_like(idx, -1)
        slot[pos] = owner
        det = torch.zeros(num_instance, dtype=torch.bool, device=idx.device)
        det[owner[owner >= 0].unique()] = True
        sem_out.append(labels.to_class(idx).reshape(mask_feats.shape[-3:]))
        slot_out.append(slot.reshape(mask_feats.shape[-3:]))
        det_out.append(det)
    return torch.stack(sem_out), torch.stack(slot_out), torch.stack(det_out), score[:, :num_instance]
