"""Plain PyTorch splatting: the reference the Taichi kernels are tested against.

It enumerates every (Gaussian, voxel) pair of each Gaussian's reach cube,
evaluates e_i(x) and scatters with ``index_add_`` / ``scatter_reduce_``. Work
is chunked over Gaussians so that no chunk holds more than ``pair_budget``
pair-by-channel values; with autograd on, each chunk is checkpointed so that
its pairs are recomputed in the backward instead of being kept.
"""
from __future__ import annotations

import torch
from torch.utils.checkpoint import checkpoint

from ..geometry import floor_scales
from ._prepare import precision_and_weight, reach_cubes

# Pair x channel values held by one chunk (512 MB per tensor in float32): few chunks, since
# each one re-allocates and adds a full (V, C) partial sum.
PAIR_BUDGET = 1 << 27


def _cube_pairs(lo: torch.Tensor, hi: torch.Tensor):
    """Enumerate the voxels of each cube: (gaussian index (P,), voxel index (P, 3))."""
    ext = hi - lo + 1
    counts = ext.prod(dim=1)
    gid = torch.repeat_interleave(torch.arange(len(lo), device=lo.device), counts)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(int(counts.sum()), device=lo.device) - start[gid]
    ey, ez = ext[gid, 1], ext[gid, 2]
    iz = local % ez
    iy = (local // ez) % ey
    ix = local // (ez * ey)
    return gid, lo[gid] + torch.stack([ix, iy, iz], dim=1)


def _chunk(means, prec, weight, feats, lo, hi, grid, mode):
    """Contributions of one chunk of Gaussians: (N (V, C), S (V,), T-or-occ (V,))."""
    nvox = grid.num_voxels
    gid, idx = _cube_pairs(lo, hi)
    vid = grid.flat_index(idx)
    origin = torch.tensor(grid.origin, dtype=means.dtype, device=means.device)
    x = origin + (idx.to(means.dtype) + 0.5) * grid.voxel_size
    d = x - means[gid]
    # q >= 0 in exact arithmetic; rounding of a very anisotropic precision can take it below
    # 0, and e must stay <= 1 (the Taichi fill clamps log e to <= 0 likewise).
    q = torch.einsum("pi,pij,pj->p", d, prec[gid], d).clamp_min(0.0)
    e = torch.exp(-0.5 * q)
    we = weight[gid] * e
    n = torch.zeros(nvox, feats.shape[1], dtype=feats.dtype, device=feats.device)
    n = n.index_add(0, vid, we[:, None] * feats[gid])
    s = torch.zeros(nvox, dtype=feats.dtype, device=feats.device).index_add(0, vid, we)
    if mode == "probabilistic":
        t = torch.ones(nvox, dtype=feats.dtype, device=feats.device)
        t = t.scatter_reduce(0, vid, 1.0 - e, reduce="prod", include_self=True)
    else:
        t = s
    return n, s, t


def splat_torch(field, grid, mode: str, scale_multiplier: float, min_radius: int, pair_budget: int = PAIR_BUDGET):
    """Same function as :func:`engine.splat.splat` (arguments already validated).

    Returns:
        features (X, Y, Z, C) and occupancy (X, Y, Z), in the field's dtype.
    """
    dtype, dev = field.dtype, field.device
    c = field.num_channels
    nvox = grid.num_voxels
    keep = field.opacities != 0  # opacity exactly 0: skipped, as LaGS does
    idx = torch.nonzero(keep).squeeze(1)
    means, scales = field.means[idx], floor_scales(field.scales[idx])
    prec, weight = precision_and_weight(scales, field.rotations[idx], field.opacities[idx], mode)
    feats = field.features[idx]
    lo, hi = reach_cubes(means, scales, grid, scale_multiplier, min_radius)

    n_acc = torch.zeros(nvox, c, dtype=dtype, device=dev)
    s_acc = torch.zeros(nvox, dtype=dtype, device=dev)
    t_acc = torch.ones(nvox, dtype=dtype, device=dev) if mode == "probabilistic" else None
    counts = (hi - lo + 1).prod(dim=1)
    limit = max(1, pair_budget // max(c, 1))
    # Greedy chunks of consecutive Gaussians whose pairs fit the budget.
    bounds, begin, run = [], 0, 0
    for k, n in enumerate(counts.tolist()):
        if run and run + n > limit:
            bounds.append((begin, k))
            begin, run = k, 0
        run += n
    if run or not bounds:
        # An empty field still runs one (empty) chunk, so outputs stay attached to the inputs.
        bounds.append((begin, len(counts)))
    grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (field.means, field.scales, field.rotations, field.opacities, field.features))
    for b, e in bounds:
        args = (means[b:e], prec[b:e], weight[b:e], feats[b:e], lo[b:e], hi[b:e], grid, mode)
        if grad:
            n, s, t = checkpoint(_chunk, *args, use_reentrant=False)
        else:
            n, s, t = _chunk(*args)
        n_acc = n_acc + n
        s_acc = s_acc + s
        if t_acc is not None:
            t_acc = t_acc * t
    if mode == "probabilistic":
        alpha = 1.0 - t_acc
        ok = s_acc > 1e-9
        scale = torch.where(ok, alpha / torch.where(ok, s_acc, torch.ones_like(s_acc)), torch.zeros_like(s_acc))
        feat_out, occ = n_acc * scale[:, None], alpha
    else:
        feat_out, occ = n_acc, s_acc
    x, y, z = grid.shape
    return feat_out.reshape(x, y, z, c), occ.reshape(x, y, z)
