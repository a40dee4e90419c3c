"""The mask decoder's set losses: matching queries to segments, then the losses of the matches.

A part of the training criterion (:mod:`.criterion`), kept apart from the model (DETR /
detectron2 habit) so the model's forward stays a pipeline. Per decoder layer: Hungarian
matching (of that layer, or the last layer's assignment for every layer), then the
class, mask (BCE + Dice) and, with the box head, box L1 losses over the matched queries.
Instance and semantic queries may weigh their terms differently (LaGS: instance masks
BCE 100 with positives x8 + Dice 5; semantic BCE 5 + Dice 5).
"""
from __future__ import annotations

import torch

from .losses import box_l1_loss, class_loss, dice_loss, mask_bce
from .mask_decoder import mask_logits
from .matching import box_costs, match_queries
from .outputs import DecoderOutput


def stream_weights(lc: dict) -> dict:
    """{"instance": (class, mask, dice), "semantic": (class, mask, dice)} loss weights from ``model.loss``;
    a semantic weight left None takes the instance one."""
    inst = (float(lc["class_weight"]), float(lc["mask_weight"]), float(lc["dice_weight"]))
    sem_cfg = lc.get("semantic") or {}
    sem = tuple(inst[k] if sem_cfg.get(name) is None else float(sem_cfg[name])
                for k, name in enumerate(("class_weight", "mask_weight", "dice_weight")))
    return {"instance": inst, "semantic": sem}


def _assign(class_logits, point_logits, seg_pts, segments, slot_gt, num_instance, mc, boxes, box_t, box_w):
    """Per sample (S_b,) query indices for one layer's predictions."""
    out = []
    for i in range(class_logits.shape[0]):
        extra = None
        if boxes is not None and mc.get("box", 0.0) > 0 and len(segments[i].labels):
            q = class_logits.shape[1]
            extra = torch.zeros(q, len(segments[i].labels), device=boxes.device)
            with torch.no_grad():
                extra[:num_instance] = mc["box"] * box_costs(boxes[i], box_t[i], box_w[i])
        out.append(match_queries(class_logits[i], point_logits[i], seg_pts[i], segments[i], num_instance,
                                 slot_gt[i], mc, extra))
    return out


def decoder_losses(outputs: DecoderOutput, segments: list, pts: torch.Tensor, seg_pts: list, slot_gt: torch.Tensor,
                   num_instance: int, lc: dict, box_t: list | None = None, box_w: list | None = None):
    """Weighted decoder losses summed over layers, and the last layer's assignment.

    Args:
        outputs: the decoder's :class:`DecoderOutput`: ``class_logits`` / ``mask_embed`` lists
            per layer of (B, Q, C+1) / (B, Q, D), ``mask_feats`` (B, D, X, Y, Z) and, with the
            box head, ``boxes``: list per layer of (B, Q_i, 10).
        segments: list per sample of :class:`Segments`; pts: (B, P) sampled flat voxels;
        seg_pts: list per sample of (S_b, P) targets at the points; slot_gt: (B, Q_i) GT
        instance id each slot tracked last frame (-1 none).
        lc: the ``model.loss`` section (weights, ``class_loss``, ``mask_pos_weight``,
            ``decoder_thing_weight``, ``box_weight``, ``semantic``, ``matcher`` with ``per_layer``).
        box_t / box_w: lists per sample of (S_b, 10) box targets and their weights
            (:func:`matching.box_targets`), needed when ``boxes`` is in ``outputs``.
    Returns:
        ({"loss_cls", "loss_mask", "loss_dice"[, "loss_box"]} weighted scalars,
         list per sample of (S_b,) int64 query index per segment, from the last layer).
    """
    cls_l, emb_l, feats, boxes_l = outputs.class_logits, outputs.mask_embed, outputs.mask_feats, outputs.boxes
    if boxes_l is not None and box_t is None:
        raise ValueError("decoder_losses: the decoder predicts boxes but no box targets were given")
    mc = lc["matcher"]
    layers, b, q_total = len(cls_l), cls_l[-1].shape[0], cls_l[-1].shape[1]
    n_cls = cls_l[-1].shape[-1] - 1
    dev = cls_l[-1].device
    w = stream_weights(lc)
    (ci, mi, di), (cs, ms, ds) = w["instance"], w["semantic"]
    stream_cls_w = torch.cat([torch.full((num_instance,), ci), torch.full((q_total - num_instance,), cs)]).to(dev)
    pos_w = float(lc.get("mask_pos_weight", 1.0))
    thing_w = float(lc.get("decoder_thing_weight", 1.0))
    point_logits = [mask_logits(emb_l[li], feats, pts) for li in range(layers)]
    last = _assign(cls_l[-1], point_logits[-1], seg_pts, segments, slot_gt, num_instance, mc,
                   None if boxes_l is None else boxes_l[-1], box_t, box_w)
    total = {"loss_cls": 0.0, "loss_mask": 0.0, "loss_dice": 0.0}
    if boxes_l is not None:
        total["loss_box"] = 0.0
    for li in range(layers):
        assign = last if li == layers - 1 or not mc.get("per_layer", False) else _assign(
            cls_l[li], point_logits[li], seg_pts, segments, slot_gt, num_instance, mc,
            None if boxes_l is None else boxes_l[li], box_t, box_w)
        pl = point_logits[li]
        target_cls = torch.full((b, q_total), n_cls, dtype=torch.long, device=dev)
        mask_i = mask_s = dice_i = dice_s = pl.sum() * 0.0
        box = None if boxes_l is None else boxes_l[li].sum() * 0.0  # keeps the box head in the graph
        n_masks, n_boxes = 0, 0
        query_w = None if thing_w == 1.0 else torch.ones(b, q_total, device=dev)
        for i in range(b):
            ok = torch.nonzero(assign[i] >= 0).squeeze(1).to(dev)
            q_idx = assign[i].to(dev)[ok]
            n_masks += len(q_idx)
            if not len(q_idx):
                continue
            target_cls[i, q_idx] = segments[i].labels[ok]
            t = seg_pts[i][ok]
            inst = q_idx < num_instance
            lg = pl[i, q_idx]
            row_w = None
            if query_w is not None:  # matched thing segments count thing_w times in every set loss
                row_w = torch.where(segments[i].is_thing[ok].to(dev), thing_w, 1.0)
                query_w[i, q_idx] = row_w
            def sub(m):  # the row weights of the queries selected by m (None: unweighted)
                return None if row_w is None else row_w[m]
            if bool(inst.any()):
                mask_i = mask_i + mask_bce(lg[inst], t[inst], pos_w, sub(inst))
                dice_i = dice_i + dice_loss(lg[inst], t[inst], sub(inst))
            if bool((~inst).any()):
                mask_s = mask_s + mask_bce(lg[~inst], t[~inst], 1.0, sub(~inst))
                dice_s = dice_s + dice_loss(lg[~inst], t[~inst], sub(~inst))
            if box is not None:
                thing = inst & segments[i].is_thing[ok]
                if bool(thing.any()):
                    box = box + box_l1_loss(boxes_l[li][i, q_idx[thing]], box_t[i][ok[thing]], box_w[i][ok[thing]])
                    n_boxes += int(thing.sum())
        num_masks = max(1.0, float(n_masks))
        if query_w is None and cs == ci:
            total["loss_cls"] = total["loss_cls"] + ci * class_loss(cls_l[li], target_cls, num_masks, lc)
        else:
            qw = stream_cls_w if query_w is None else stream_cls_w * query_w
            total["loss_cls"] = total["loss_cls"] + class_loss(cls_l[li], target_cls, num_masks, lc, qw)
        total["loss_mask"] = total["loss_mask"] + (mi * mask_i + ms * mask_s) / num_masks
        total["loss_dice"] = total["loss_dice"] + (di * dice_i + ds * dice_s) / num_masks
        if box is not None:
            total["loss_box"] = total["loss_box"] + float(lc.get("box_weight", 0.0)) * box / max(1.0, float(n_boxes))
    return total, last


def assigned_slots(assign: list, segments: list, slot_gt: torch.Tensor, values: list | None = None):
    """(B, Q_i) GT instance id per slot after this frame's assignment (-1 none) and, given
    ``values`` (list per sample of (S_b, k) per-segment values), (B, Q_i, k) those values per slot."""
    new_gt = torch.full_like(slot_gt, -1)
    per_slot = None
    if values is not None:
        k = values[0].shape[-1] if len(values) else 0
        per_slot = torch.zeros(*slot_gt.shape, k, device=slot_gt.device)
    for i, (a, segs) in enumerate(zip(assign, segments)):
        ok = torch.nonzero(a >= 0).squeeze(1).to(slot_gt.device)
        q_idx = a.to(slot_gt.device)[ok]
        thing = segs.is_thing[ok] & (q_idx < slot_gt.shape[1])
        new_gt[i, q_idx[thing]] = segs.instance_ids[ok][thing]
        if per_slot is not None:
            per_slot[i, q_idx[thing]] = values[i][ok][thing].to(per_slot.dtype)
    return new_gt, per_slot
