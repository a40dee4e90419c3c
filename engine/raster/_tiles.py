"""Footprints of projected Gaussians and their binning into 16 x 16 pixel tiles (torch, no grad).

A Gaussian can only change a pixel where its alpha reaches 1/255, i.e. where
``o exp(-q / 2) >= 1/255`` with ``q = d^T Sigma2D^-1 d``, so ``q <= 2 ln(255 o)``.
The bounding box of that ellipse has half-widths ``sqrt(2 ln(255 o)) sqrt(Sigma_xx)``
and ``... sqrt(Sigma_yy)``: the per-axis box gsplat uses, with its fixed 3.33
(= sqrt(2 ln 255)) replaced by the opacity-aware factor. A Gaussian with
``o < 1/255`` reaches no pixel and is dropped. The factor is widened by 1% (+0.01)
so that float32 rounding of alpha near the threshold stays inside; it is then
smaller than gsplat's for o < 0.87 and at most 1.3% larger above.
Because the box contains every pixel the compositor would accept, the image does
not depend on where the tile boundaries fall.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch

TILE = 16
ALPHA_MIN = 1.0 / 255.0
_WIDEN, _PAD = 1.01, 0.01  # relative and absolute slack on the footprint factor


class Bins(NamedTuple):
    """Tile lists: the Gaussians touching tile t are ``ids[offsets[t]:offsets[t + 1]]``,
    front to back (camera depth of the mean, ties by Gaussian index).

    ``ids`` index the flattened (N * K) per-camera arrays; tiles are numbered
    ``(n * tiles_y + ty) * tiles_x + tx``.
    """

    ids: torch.Tensor  # (M,) int32
    offsets: torch.Tensor  # (N * tiles_y * tiles_x + 1,) int32
    tiles_x: int
    tiles_y: int


def footprint_factor(opacities: torch.Tensor) -> torch.Tensor:
    """Half-width of the footprint in standard deviations, per Gaussian (0 where o < 1/255)."""
    q = 2.0 * torch.log((opacities * 255.0).clamp_min(1e-30))
    return torch.where(q >= 0, _WIDEN * q.clamp_min(0).sqrt() + _PAD, torch.zeros_like(q))


def pixel_boxes(means2d, variances, opacities, valid, width: int, height: int):
    """Inclusive pixel ranges ``(u0, u1, v0, v1)`` (N, K) int64 of each footprint, clipped to the image.

    A pixel (u, v) is inside when its centre (u + 0.5, v + 0.5) lies in the box; the
    range is empty (u0 > u1 or v0 > v1) for invalid, transparent or off-image Gaussians.
    """
    c = footprint_factor(opacities)
    keep = valid & (c > 0)
    rx, ry = c * variances[..., 0].sqrt(), c * variances[..., 1].sqrt()
    mx, my = means2d[..., 0], means2d[..., 1]
    # clip in float before the integer cast: far-off means can exceed the int range
    u0 = torch.ceil(mx - rx - 0.5).clamp(-1, width).long()
    u1 = torch.floor(mx + rx - 0.5).clamp(-1, width).long()
    v0 = torch.ceil(my - ry - 0.5).clamp(-1, height).long()
    v1 = torch.floor(my + ry - 0.5).clamp(-1, height).long()
    u0, v0 = u0.clamp_min(0), v0.clamp_min(0)
    u1, v1 = u1.clamp_max(width - 1), v1.clamp_max(height - 1)
    empty = ~keep | (u0 > u1) | (v0 > v1)
    u1 = torch.where(empty, u0 - 1, u1)
    return u0, u1, v0, v1


def depth_ranks(depths: torch.Tensor) -> torch.Tensor:
    """(N, K) int64 rank of each Gaussian in its camera's front-to-back order (ties by index)."""
    order = torch.argsort(depths, dim=1, stable=True)
    ranks = torch.empty_like(order)
    ranks.scatter_(1, order, torch.arange(depths.shape[1], device=depths.device).expand_as(order).contiguous())
    return ranks


@torch.no_grad()
def bin_gaussians(means2d, variances, depths, opacities, valid, width: int, height: int) -> Bins:
    """Bin N x K projected Gaussians into the tiles their footprints touch, sorted by depth.

    Args: as :class:`engine.raster._project.Projected`; ``opacities`` (N, K).
    """
    n, k = depths.shape
    dev = depths.device
    tiles_x, tiles_y = math.ceil(width / TILE), math.ceil(height / TILE)
    u0, u1, v0, v1 = pixel_boxes(means2d, variances, opacities, valid, width, height)
    tx0, tx1 = u0 // TILE, torch.where(u1 >= u0, u1 // TILE, u0 // TILE - 1)
    ty0, ty1 = v0 // TILE, v1 // TILE
    wide = (tx1 - tx0 + 1).clamp_min(0)
    counts = (wide * (ty1 - ty0 + 1).clamp_min(0)).flatten()
    ends = torch.cumsum(counts, 0)
    total = int(ends[-1]) if ends.numel() else 0
    slot = torch.arange(total, device=dev)
    # owner of each pair slot (repeat_interleave, which is oddly slow on small CPU inputs)
    owner = torch.searchsorted(ends, slot, right=True)
    local = slot - (ends - counts)[owner]
    w_own = wide.flatten()[owner]
    tx = tx0.flatten()[owner] + local % w_own.clamp_min(1)
    ty = ty0.flatten()[owner] + local // w_own.clamp_min(1)
    cam = owner // max(k, 1)
    tile = (cam * tiles_y + ty) * tiles_x + tx
    key = tile * k + depth_ranks(depths).flatten()[owner]
    key, perm = torch.sort(key)
    ids = owner[perm].to(torch.int32)
    n_tiles = n * tiles_y * tiles_x
    offsets = torch.zeros(n_tiles + 1, dtype=torch.int64, device=dev)
    offsets[1:] = torch.cumsum(torch.bincount(key // max(k, 1), minlength=n_tiles), 0)
    return Bins(ids, offsets.to(torch.int32), tiles_x, tiles_y)
