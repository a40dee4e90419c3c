"""Brute-force torch reference of the depth compositor: every Gaussian against every pixel.

No tiles and no footprints: alpha is evaluated for all (Gaussian, pixel) pairs of a
camera, so this is the function the tiled Taichi kernel must reproduce, at
O(K H W) cost. Pixels are processed in chunks (recomputed in the backward through
``torch.utils.checkpoint``) to bound memory; meant for small sizes and tests.
"""
from __future__ import annotations

import torch
from torch.utils.checkpoint import checkpoint

from ._taichi import T_MIN
from ._tiles import ALPHA_MIN

_CHUNK_ELEMENTS = 1 << 22  # Gaussians x pixels evaluated at once


def _composite_pixels(means2d, conics, opac, depths, px, py, cap: float):
    """Depth and alpha (P,) at pixel centres (px, py) (P,) of Gaussians already sorted front to back."""
    dx = means2d[:, 0, None] - px[None, :]
    dy = means2d[:, 1, None] - py[None, :]
    sigma = 0.5 * (conics[:, 0, None] * dx * dx + conics[:, 2, None] * dy * dy) + conics[:, 1, None] * dx * dy
    alpha = torch.clamp(opac[:, None] * torch.exp(-sigma), max=cap)
    used = (sigma >= 0) & (alpha >= ALPHA_MIN)
    alpha = torch.where(used, alpha, torch.zeros_like(alpha))
    t_after = torch.cumprod(1 - alpha, dim=0)
    t_before = torch.cat([torch.ones_like(t_after[:1]), t_after[:-1]], dim=0)
    # T only falls along the list, so "stop before T (1 - alpha) <= 1e-4" keeps a prefix
    wgt = torch.where(t_after > T_MIN, alpha * t_before, torch.zeros_like(alpha))
    return (wgt * depths[:, None]).sum(0), wgt.sum(0)


def composite_reference(means2d, conics, opacities, depths, valid, width: int, height: int, cap: float):
    """Same contract as :func:`engine.raster._taichi.composite`, with ``valid`` (N, K) instead of tiles.

    Gaussians are ordered per camera by depth of the mean, ties by index (a stable sort).
    """
    n = depths.shape[0]
    dev, dtype = depths.device, depths.dtype
    vs, us = torch.meshgrid(torch.arange(height, device=dev, dtype=dtype),
                            torch.arange(width, device=dev, dtype=dtype), indexing="ij")
    px, py = us.reshape(-1) + 0.5, vs.reshape(-1) + 0.5
    depth_out, alpha_out = [], []
    for c in range(n):
        order = torch.argsort(depths[c], stable=True)
        order = order[valid[c, order]]
        args = (means2d[c, order], conics[c, order], opacities[c, order], depths[c, order])
        step = max(1, _CHUNK_ELEMENTS // max(1, order.numel()))
        d_parts, a_parts = [], []
        for s in range(0, px.numel(), step):
            chunk = (px[s:s + step], py[s:s + step], cap)
            if torch.is_grad_enabled() and any(a.requires_grad for a in args):
                d, a = checkpoint(_composite_pixels, *args, *chunk, use_reentrant=False)
            else:
                d, a = _composite_pixels(*args, *chunk)
            d_parts.append(d)
            a_parts.append(a)
        depth_out.append(torch.cat(d_parts).reshape(height, width))
        alpha_out.append(torch.cat(a_parts).reshape(height, width))
    if n == 0:
        empty = torch.zeros(0, height, width, device=dev, dtype=dtype)
        return empty, empty.clone()
    return torch.stack(depth_out), torch.stack(alpha_out)
