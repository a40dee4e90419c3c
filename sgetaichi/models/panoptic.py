"""Panoptic fusion: per-voxel semantics and instance slots from query classes and masks."""
from __future__ import annotations

import torch

from .mask_decoder import mask_logits


def panoptic_fusion(class_logits, mask_embed, mask_feats, labels, num_instance: int, cfg: dict, chunk: int = 64):
    """Fuse one frame's query predictions into voxels.

    Args:
        class_logits: (B, Q, C+1) (last index = no object); mask_embed: (B, Q, D);
        mask_feats: (B, D, X, Y, Z); labels: the LabelSpace; num_instance: the first
        ``num_instance`` queries are instance queries.
        cfg: ``score_threshold`` (queries kept above it), ``mask_threshold`` (a voxel is occupied where its best mask probability exceeds it),
            ``stuff_label``: "owner" (a voxel takes the class of the query that owns it) or
            "sum" (a voxel owned by a stuff-labelled query takes the stuff class c with the
            largest sum over kept queries of p_q(c) * mask_q, Mask2Former's semantic
            inference: a stuff class survives when its queries also lean to a neighbour).
    Returns:
        semantics (B, X, Y, Z) int64 class ids; slot (B, X, Y, Z) int64 index of the
        instance query owning each thing voxel, -1 elsewhere; detected (B, Q_i) bool,
        whether each instance query owns at least one thing voxel.
    """
    b, q, _ = class_logits.shape
    shape = mask_feats.shape[-3:]
    probs = class_logits.softmax(-1)[..., :-1]
    score, label = probs.max(-1)
    mode = cfg.get("stuff_label", "owner")
    if mode not in ("owner", "sum"):
        raise ValueError(f"model.panoptic.stuff_label must be 'owner' or 'sum', got {mode!r}")
    is_thing_idx = labels.index_is_thing.to(class_logits.device)
    stuff_idx = torch.nonzero(~is_thing_idx[:-1]).squeeze(1)
    sem_out, slot_out, det_out = [], [], []
    for i in range(b):
        keep = torch.nonzero(score[i] > cfg["score_threshold"]).squeeze(1)
        nvox = mask_feats[i, 0].numel()
        best = torch.full((nvox,), -1.0, device=mask_feats.device)
        owner = torch.full((nvox,), -1, dtype=torch.long, device=mask_feats.device)
        best_mask = torch.zeros(nvox, device=mask_feats.device)
        stuff_score = torch.zeros(len(stuff_idx), nvox, device=mask_feats.device) if mode == "sum" else None
        for s in range(0, len(keep), chunk):  # chunked so paper-scale masks never sit in memory at once
            ids = keep[s:s + chunk]
            m = mask_logits(mask_embed[i:i + 1, ids], mask_feats[i:i + 1])[0].sigmoid()  # (k, V)
            val, arg = (m * score[i, ids, None]).max(0)
            better = val > best
            best = torch.where(better, val, best)
            owner = torch.where(better, ids[arg], owner)
            best_mask = torch.where(better, m.gather(0, arg[None])[0], best_mask)
            if stuff_score is not None:
                stuff_score += probs[i, ids][:, stuff_idx].T.to(m.dtype) @ m
        occupied = (owner >= 0) & (best_mask > cfg["mask_threshold"])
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
    return torch.stack(sem_out), torch.stack(slot_out), torch.stack(det_out)
