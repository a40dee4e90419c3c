"""Ground-truth segments, point sampling and Hungarian matching of queries to segments."""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment


@dataclass
class Segments:
    """One frame's ground-truth segments of one sample.

    labels (S,) model class indices; masks (S, V) bool over flat voxels; is_thing (S,);
    instance_ids (S,) GT instance ids (0 for stuff).
    """

    labels: torch.Tensor
    masks: torch.Tensor
    is_thing: torch.Tensor
    instance_ids: torch.Tensor


def build_segments(semantics: torch.Tensor, instances: torch.Tensor, labels, valid: torch.Tensor | None = None) -> Segments:
    """Segments of one sample from (X, Y, Z) semantics (class ids) and instances (0 = none).

    Thing segments: one per instance id on thing-class voxels (label = the majority
    class); stuff segments: one per stuff class present. Voxels where ``valid`` is
    False are dropped from every mask.
    """
    sem, inst = semantics.reshape(-1), instances.reshape(-1)
    idx = labels.to_index(sem)
    keep = torch.ones_like(sem, dtype=torch.bool) if valid is None else valid.reshape(-1)
    thing_vox = labels.index_is_thing.to(sem.device)[idx] & (inst > 0) & keep
    out_l, out_m, out_t, out_i = [], [], [], []
    for iid in torch.unique(inst[thing_vox]).tolist():
        m = thing_vox & (inst == iid)
        out_l.append(torch.mode(idx[m]).values)
        out_m.append(m)
        out_t.append(True)
        out_i.append(iid)
    stuff_vox = ~labels.index_is_thing.to(sem.device)[idx] & (idx < labels.num_nonfree) & keep
    for c in torch.unique(idx[stuff_vox]).tolist():
        out_l.append(torch.tensor(c, device=sem.device))
        out_m.append(stuff_vox & (idx == c))
        out_t.append(False)
        out_i.append(0)
    dev = sem.device
    if not out_l:
        return Segments(torch.zeros(0, dtype=torch.long, device=dev), torch.zeros(0, sem.numel(), dtype=torch.bool, device=dev),
                        torch.zeros(0, dtype=torch.bool, device=dev), torch.zeros(0, dtype=torch.long, device=dev))
    return Segments(torch.stack(out_l).long(), torch.stack(out_m), torch.tensor(out_t, device=dev),
                    torch.tensor(out_i, dtype=torch.long, device=dev))


def sample_points(semantics: torch.Tensor, labels, valid: torch.Tensor | None, n: int, generator: torch.Generator,
                  occupied_fraction: float = 0.5, segments: Segments | None = None,
                  balanced_fraction: float = 0.0) -> torch.Tensor:
    """(n,) flat voxel indices for point-sampled mask losses: a share from occupied voxels, the rest uniform.

    Only ``valid`` voxels are drawn (with replacement). Of the occupied share, a
    ``balanced_fraction`` is drawn segment-balanced: a segment chosen uniformly, then a
    voxel of it. Drawn uniformly over occupied voxels, a car of ~100 voxels next to
    ~5000 of road gets a handful of points and its mask barely learns; balanced, every
    segment gets about the same number. ``segments`` (from :func:`build_segments`) is
    needed when ``balanced_fraction > 0``.
    """
    if not 0.0 <= balanced_fraction <= 1.0:
        raise ValueError(f"model.loss.balanced_point_fraction must be in [0, 1], got {balanced_fraction}")
    sem = semantics.reshape(-1)
    ok = torch.ones_like(sem, dtype=torch.bool) if valid is None else valid.reshape(-1)
    pool_all = torch.nonzero(ok).squeeze(1)
    if len(pool_all) == 0:
        pool_all = torch.arange(sem.numel(), device=sem.device)
    pool_occ = torch.nonzero(ok & (sem != labels.free)).squeeze(1)
    n_occ = int(n * occupied_fraction) if len(pool_occ) else 0
    n_bal = 0
    if balanced_fraction > 0 and n_occ:
        if segments is None:
            raise ValueError("sample_points: balanced_fraction > 0 needs the frame's segments")
        if len(segments.labels):
            n_bal = int(round(n_occ * balanced_fraction))
    pick_bal = _segment_balanced(segments.masks, n_bal, generator) if n_bal else pool_occ[:0]
    n_uni = n_occ - n_bal
    pick_occ = pool_occ[torch.randint(len(pool_occ), (n_uni,), generator=generator)] if n_uni else pool_occ[:0]
    pick_all = pool_all[torch.randint(len(pool_all), (n - n_occ,), generator=generator)]
    return torch.cat([pick_bal.to(pool_all.device), pick_occ, pick_all])


def _segment_balanced(masks: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
    """(n,) flat voxel indices: each a uniform segment of ``masks`` (S, V) bool, then a uniform voxel of it."""
    seg, vox = torch.nonzero(masks, as_tuple=True)  # sorted by segment
    counts = torch.bincount(seg, minlength=masks.shape[0])
    present = torch.nonzero(counts).squeeze(1)
    offsets = torch.cumsum(counts, 0) - counts
    s = present[torch.randint(len(present), (n,), generator=generator).to(present.device)]
    r = torch.rand(n, generator=generator, dtype=torch.float64).to(counts.device)
    within = (r * counts[s]).long().clamp_max(counts[s] - 1)
    return vox[offsets[s] + within]


def batch_mask_costs(logits: torch.Tensor, targets: torch.Tensor):
    """BCE and Dice costs (Q, S) of mask logits (Q, P) against targets (S, P) in {0, 1}."""
    p = logits.shape[1]
    t = targets.to(logits.dtype)
    pos, neg = F.softplus(-logits), F.softplus(logits)
    bce = (pos @ t.T + neg @ (1 - t).T) / p
    s = logits.sigmoid()
    dice = 1 - (2 * s @ t.T + 1) / (s.sum(-1)[:, None] + t.sum(-1)[None] + 1)
    return bce, dice


def hungarian(cost: torch.Tensor):
    """Minimum-cost assignment of rows to columns: (row indices, column indices) int64."""
    if cost.numel() == 0:
        z = torch.zeros(0, dtype=torch.long)
        return z, z
    r, c = linear_sum_assignment(cost.detach().cpu().double().numpy())
    return torch.as_tensor(r, dtype=torch.long), torch.as_tensor(c, dtype=torch.long)


def class_costs(class_logits: torch.Tensor, labels: torch.Tensor, kind: str = "prob", alpha: float = 0.25,
                gamma: float = 2.0) -> torch.Tensor:
    """Classification matching costs (Q, S) of class logits (Q, C+1) for segment labels (S,).

    "prob": minus the softmax probability of the segment's class (Mask2Former);
    "focal": the focal-loss difference of predicting the class and not predicting it,
    on sigmoid scores (Deformable DETR / LaGS).
    """
    if kind == "prob":
        return -class_logits.softmax(-1)[:, labels]
    if kind == "focal":
        p = class_logits[:, :-1].float().sigmoid()[:, labels]
        pos = alpha * (1 - p) ** gamma * -(p + 1e-8).log()
        neg = (1 - alpha) * p ** gamma * -(1 - p + 1e-8).log()
        return pos - neg
    raise ValueError(f"model.loss.matcher.class_cost must be 'prob' or 'focal', got {kind!r}")


def box_costs(pred_boxes: torch.Tensor, target_boxes: torch.Tensor, target_weight: torch.Tensor) -> torch.Tensor:
    """L1 matching costs (Q, S) of predicted boxes (Q, 10) against targets (S, 10), components
    weighted by ``target_weight`` (S, 10) (0 where a target component is unknown)."""
    return ((pred_boxes.float()[:, None] - target_boxes.float()[None]).abs() * target_weight.float()[None]).sum(-1)


def match_queries(class_logits, point_logits, seg_points, segs: Segments, num_instance: int,
                  carried: torch.Tensor, cfg: dict, extra_cost: torch.Tensor | None = None) -> torch.Tensor:
    """Assign each GT segment of one sample to a query.

    Instance queries (the first ``num_instance``) take thing segments; semantic queries
    take stuff segments. ``carried`` (Q_i,) holds, per instance slot, the GT instance
    id it tracked last frame (-1 none): a slot whose id is still present keeps it
    without matching; the other thing segments are matched among the free slots.

    Args:
        class_logits: (Q, C+1); point_logits: (Q, P); seg_points: (S, P) targets.
        cfg: ``class``, ``mask``, ``dice`` cost weights; ``class_cost`` "prob" (default)
            or "focal" (see :func:`class_costs`).
        extra_cost: optional (Q, S) cost added as is (the weighted box cost).
    Returns:
        (S,) int64 query index per segment.
    """
    q = class_logits.shape[0]
    s = len(segs.labels)
    assign = torch.full((s,), -1, dtype=torch.long)
    if s == 0:
        return assign
    with torch.no_grad():
        bce, dice = batch_mask_costs(point_logits, seg_points)
        cls = class_costs(class_logits, segs.labels, cfg.get("class_cost", "prob"))
        cost = cfg["class"] * cls + cfg["mask"] * bce + cfg["dice"] * dice  # (Q, S)
        if extra_cost is not None:
            cost = cost + extra_cost.to(cost.dtype)
        cost = cost.cpu()
    taken = torch.zeros(q, dtype=torch.bool)
    carried = carried.cpu()
    for j in torch.nonzero(segs.is_thing.cpu()).squeeze(1).tolist():
        hit = torch.nonzero(carried == int(segs.instance_ids[j])).squeeze(1)
        if len(hit):
            assign[j] = hit[0]
            taken[hit[0]] = True
    slot_is_inst = torch.arange(q) < num_instance
    for want_thing in (True, False):
        rows = torch.nonzero((slot_is_inst == want_thing) & ~taken).squeeze(1)
        cols = torch.nonzero((segs.is_thing.cpu() == want_thing) & (assign < 0)).squeeze(1)
        if len(rows) == 0 or len(cols) == 0:
            continue
        r, c = hungarian(cost[rows][:, cols])
        assign[cols[c]] = rows[r]
    return assign


BOX_DIM = 10  # centre (3, m), log size (3, log m), yaw sin / cos, velocity (2, m per frame)


def box_targets(segs: Segments, instances: torch.Tensor, grid, carried: torch.Tensor | None = None,
                carried_centres: torch.Tensor | None = None, ego_motion: torch.Tensor | None = None):
    """10-d box targets of one sample's segments, derived from the instance voxels.

    The datasets deliver no per-instance boxes in the batch, so each thing segment's box
    is its instance's axis-aligned voxel extent over the whole grid (camera mask or not):
    centre and size in metres (size = extent, at least one voxel), yaw 0 (sin 0, cos 1).
    The velocity (x, y, metres per frame in the current ego frame) is known where the
    instance was tracked by a slot last frame (``carried`` (Q_i,) GT ids, -1 none, with
    ``carried_centres`` (Q_i, 3) its centre then, moved by ``ego_motion`` (4, 4) previous
    ego -> current); elsewhere it is unknown and weighted 0.

    Args:
        segs: from :func:`build_segments`; instances: (X, Y, Z) instance ids.
    Returns:
        targets (S, 10) [cx, cy, cz, log dx, log dy, log dz, sin, cos, vx, vy] and weights
        (S, 10) in {0, 1} (all 0 for stuff segments).
    """
    s = len(segs.labels)
    dev = instances.device
    t = torch.zeros(s, BOX_DIM, dtype=torch.float32, device=dev)
    w = torch.zeros(s, BOX_DIM, dtype=torch.float32, device=dev)
    vs = float(grid.voxel_size)
    origin = torch.tensor(grid.origin, dtype=torch.float32, device=dev)
    for j in torch.nonzero(segs.is_thing).squeeze(1).tolist():
        idx = torch.nonzero(instances == int(segs.instance_ids[j])).float()  # (n, 3) voxel indices
        lo, hi = idx.min(0).values, idx.max(0).values
        t[j, :3] = origin + (lo + hi + 1) * 0.5 * vs
        t[j, 3:6] = ((hi - lo + 1) * vs).log()
        t[j, 7] = 1.0
        w[j, :8] = 1.0
    if carried is not None and carried_centres is not None:
        motion = torch.eye(4, dtype=torch.float64) if ego_motion is None else ego_motion.detach().double().cpu()
        for j in torch.nonzero(segs.is_thing).squeeze(1).tolist():
            hit = torch.nonzero(carried.cpu() == int(segs.instance_ids[j])).squeeze(1)
            if len(hit):
                prev = carried_centres[hit[0]].detach().double().cpu()
                moved = motion[:3, :3] @ prev + motion[:3, 3]
                t[j, 8:10] = (t[j, :2].double().cpu() - moved[:2]).float().to(dev)
                w[j, 8:10] = 1.0
    return t, w


def batch_box_targets(segments: list, instances: torch.Tensor, grid, slot_gt: torch.Tensor,
                      slot_centres: torch.Tensor | None, ego_motion: torch.Tensor | None):
    """:func:`box_targets` of every sample of a batch: (list of (S_b, 10) targets, list of (S_b, 10) weights).

    Args:
        segments: list per sample of :class:`Segments`; instances: (B, X, Y, Z);
        slot_gt: (B, Q_i) GT id each slot tracked last frame; slot_centres: (B, Q_i, 3)
        those instances' centres then (None on a sequence's first frame);
        ego_motion: (B, 4, 4) previous ego -> current ego or None (identity).
    """
    out_t, out_w = [], []
    for i, segs in enumerate(segments):
        t, w = box_targets(segs, instances[i], grid, slot_gt[i], None if slot_centres is None else slot_centres[i],
                           None if ego_motion is None else ego_motion[i])
        out_t.append(t)
        out_w.append(w)
    return out_t, out_w
