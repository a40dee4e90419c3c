"""Tile-based depth compositing in Taichi: forward and hand-written backward in one autograd Function.

Per pixel, the Gaussians of its 16 x 16 tile (see :mod:`engine.raster._tiles`) are
composited front to back with gsplat's rules: ``alpha = min(cap, o exp(-sigma))``;
skipped when ``sigma < 0`` or ``alpha < 1/255``; the loop stops before the Gaussian
that would take the transmittance to ``T (1 - alpha) <= 1e-4``. Outputs
``depth = sum w z`` and ``alpha = sum w`` with ``w = alpha T``.

The kernels read one row of 7 values per (tile, Gaussian) pair, gathered in list
order before the call (mean x, y, conic a, b, c, opacity, depth), so each tile's
list is contiguous in memory; the backward sums the pair gradients per Gaussian
with ``index_add_``.

The backward walks each pixel's list back to front from the last Gaussian used,
recovering ``T_i = T_{i+1} / (1 - alpha_i)`` from the final transmittance (as 3DGS
does), so nothing per (pixel, Gaussian) is stored. Taichi's reverse mode cannot
differentiate this loop (break, loop-carried T), hence the hand-written kernel.

Two loop layouts compute the same function:

- ``"tile"`` (CPU default): one thread per tile walks its pixels one after the other,
  so it owns the tile's pair rows and adds gradients into them without atomics;
- ``"pixel"`` (CUDA default): one thread per pixel, atomic adds into the pair rows.
"""

import functools

import taichi as ti
import torch
from torch.autograd.function import once_differentiable

from .._runtime import ensure_init, ti_real
from ._tiles import ALPHA_MIN, TILE, Bins

T_MIN = 1e-4  # compositing stops before the transmittance would fall to this
SIGMA_SKIP = 5.55  # > ln 255: beyond it alpha < 1/255 for any opacity <= 1, so exp can be skipped
LAYOUTS = ("tile", "pixel")
# columns of a pair row
MX, MY, CA, CB, CC, OP, Z = range(7)


@functools.cache
def _kernels(real, serial: bool):
    """Forward and backward kernels for one Taichi real type (ti.f32 / ti.f64) and loop layout
    (``serial``: the "tile" layout, one thread per tile; else "pixel"), compiled once per process."""
    dt = real
    mat = ti.types.ndarray(dtype=dt, ndim=2)
    img = ti.types.ndarray(dtype=dt, ndim=3)
    ivec = ti.types.ndarray(dtype=ti.i32, ndim=1)
    iimg = ti.types.ndarray(dtype=ti.i32, ndim=3)
    tile = ti.static(TILE)
    a_min, t_min, s_skip = ti.static(ALPHA_MIN), ti.static(T_MIN), ti.static(SIGMA_SKIP)

    @ti.func
    def pixel_of(t, p, tiles_x, tiles_y):
        n = t // (tiles_y * tiles_x)
        ty, tx = (t // tiles_x) % tiles_y, t % tiles_x
        return n, ty * tile + p // tile, tx * tile + p % tile

    @ti.func
    def sigma_at(pairs: ti.template(), j, px, py):
        dx, dy = pairs[j, MX] - px, pairs[j, MY] - py
        return dx, dy, 0.5 * (pairs[j, CA] * dx * dx + pairs[j, CC] * dy * dy) + pairs[j, CB] * dx * dy

    @ti.func
    def forward_pixel(t, p, tiles_x, tiles_y, pairs: ti.template(), offsets: ti.template(), cap,
                      out_depth: ti.template(), out_alpha: ti.template(), out_t: ti.template(),
                      out_last: ti.template()):
        n, v, u = pixel_of(t, p, tiles_x, tiles_y)
        if v < out_depth.shape[1] and u < out_depth.shape[2]:
            px, py = ti.cast(u, dt) + 0.5, ti.cast(v, dt) + 0.5
            trans, acc_d, acc_a = ti.cast(1.0, dt), ti.cast(0.0, dt), ti.cast(0.0, dt)
            last = 0
            for j in range(offsets[t], offsets[t + 1]):
                _, _, sigma = sigma_at(pairs, j, px, py)
                if sigma >= 0 and sigma <= s_skip:
                    alpha = ti.min(cap, pairs[j, OP] * ti.exp(-sigma))
                    if alpha >= a_min:
                        next_t = trans * (1 - alpha)
                        if next_t <= t_min:
                            break
                        acc_d += alpha * trans * pairs[j, Z]
                        acc_a += alpha * trans
                        trans = next_t
                        last = j + 1
            out_depth[n, v, u] = acc_d
            out_alpha[n, v, u] = acc_a
            out_t[n, v, u] = trans
            out_last[n, v, u] = last

    @ti.func
    def add(buf: ti.template(), j, c, val):
        if ti.static(serial):
            buf[j, c] = buf[j, c] + val  # the tile's thread owns its pair rows
        else:
            ti.atomic_add(buf[j, c], val)

    @ti.func
    def backward_pixel(t, p, tiles_x, tiles_y, pairs: ti.template(), offsets: ti.template(), cap,
                       out_t: ti.template(), out_last: ti.template(), grad_depth: ti.template(),
                       grad_alpha: ti.template(), g_pairs: ti.template()):
        n, v, u = pixel_of(t, p, tiles_x, tiles_y)
        if v < out_t.shape[1] and u < out_t.shape[2]:
            px, py = ti.cast(u, dt) + 0.5, ti.cast(v, dt) + 0.5
            trans = out_t[n, v, u]
            gd, ga = grad_depth[n, v, u], grad_alpha[n, v, u]
            after_d, after_a = ti.cast(0.0, dt), ti.cast(0.0, dt)  # sums of w z and w behind j
            first, last = offsets[t], out_last[n, v, u]
            for r in range(last - first):
                j = last - 1 - r
                dx, dy, sigma = sigma_at(pairs, j, px, py)
                if sigma >= 0 and sigma <= s_skip:
                    vis = ti.exp(-sigma)
                    raw = pairs[j, OP] * vis
                    alpha = ti.min(cap, raw)
                    if alpha >= a_min:
                        one_minus = 1 - alpha
                        trans = trans / one_minus
                        wgt = alpha * trans
                        z = pairs[j, Z]
                        # d(sum w z)/d alpha_j = T_j z_j - (sum_{i>j} w_i z_i) / (1 - alpha_j); same for sum w
                        g_alpha = gd * (trans * z - after_d / one_minus) + ga * (trans - after_a / one_minus)
                        after_d += wgt * z
                        after_a += wgt
                        add(g_pairs, j, Z, gd * wgt)
                        if raw < cap:  # the cap is flat: no gradient through a capped alpha
                            g_sigma = -g_alpha * alpha
                            ca, cb, cc = pairs[j, CA], pairs[j, CB], pairs[j, CC]
                            add(g_pairs, j, MX, g_sigma * (ca * dx + cb * dy))
                            add(g_pairs, j, MY, g_sigma * (cb * dx + cc * dy))
                            add(g_pairs, j, CA, g_sigma * 0.5 * dx * dx)
                            add(g_pairs, j, CB, g_sigma * dx * dy)
                            add(g_pairs, j, CC, g_sigma * 0.5 * dy * dy)
                            add(g_pairs, j, OP, g_alpha * vis)

    @ti.kernel
    def forward(pairs: mat, offsets: ivec, cap: dt, out_depth: img, out_alpha: img, out_t: img, out_last: iimg):
        tiles_y, tiles_x = (out_depth.shape[1] + tile - 1) // tile, (out_depth.shape[2] + tile - 1) // tile
        if ti.static(serial):
            ti.loop_config(block_dim=1)  # tiles differ a lot in cost
            for t in range(out_depth.shape[0] * tiles_y * tiles_x):
                for p in range(tile * tile):
                    forward_pixel(t, p, tiles_x, tiles_y, pairs, offsets, cap, out_depth, out_alpha, out_t, out_last)
        else:
            for t, p in ti.ndrange(out_depth.shape[0] * tiles_y * tiles_x, tile * tile):
                forward_pixel(t, p, tiles_x, tiles_y, pairs, offsets, cap, out_depth, out_alpha, out_t, out_last)

    @ti.kernel
    def backward(pairs: mat, offsets: ivec, cap: dt, out_t: img, out_last: iimg, grad_depth: img,
                 grad_alpha: img, g_pairs: mat):
        tiles_y, tiles_x = (out_t.shape[1] + tile - 1) // tile, (out_t.shape[2] + tile - 1) // tile
        if ti.static(serial):
            ti.loop_config(block_dim=1)
            for t in range(out_t.shape[0] * tiles_y * tiles_x):
                for p in range(tile * tile):
                    backward_pixel(t, p, tiles_x, tiles_y, pairs, offsets, cap, out_t, out_last, grad_depth,
                                   grad_alpha, g_pairs)
        else:
            for t, p in ti.ndrange(out_t.shape[0] * tiles_y * tiles_x, tile * tile):
                backward_pixel(t, p, tiles_x, tiles_y, pairs, offsets, cap, out_t, out_last, grad_depth,
                               grad_alpha, g_pairs)

    return forward, backward


class _Composite(torch.autograd.Function):
    """Per-Gaussian rows (G, 7), gathered by ``ids`` (M,) into tile-list order -> depth, alpha (N, H, W)."""

    @staticmethod
    def forward(ctx, rows, ids, offsets, n_cam: int, width: int, height: int, cap: float, layout: str):
        fwd, _ = _kernels(ti_real(rows.dtype), layout == "tile")
        # detached: Taichi would otherwise inspect .grad and recompile per requires_grad
        pairs = rows.detach()[ids.long()].contiguous()
        opts = dict(dtype=pairs.dtype, device=pairs.device)
        depth = torch.zeros(n_cam, height, width, **opts)
        alpha = torch.zeros(n_cam, height, width, **opts)
        trans = torch.ones(n_cam, height, width, **opts)
        last = torch.zeros(n_cam, height, width, dtype=torch.int32, device=pairs.device)
        if depth.numel():
            fwd(pairs, offsets, cap, depth, alpha, trans, last)
        ctx.save_for_backward(pairs, ids, offsets, trans, last)
        ctx.cap, ctx.layout, ctx.n_rows = cap, layout, rows.shape[0]
        return depth, alpha

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_depth, grad_alpha):
        pairs, ids, offsets, trans, last = ctx.saved_tensors
        _, bwd = _kernels(ti_real(pairs.dtype), ctx.layout == "tile")
        grad_depth = torch.zeros_like(trans) if grad_depth is None else grad_depth.detach().contiguous()
        grad_alpha = torch.zeros_like(trans) if grad_alpha is None else grad_alpha.detach().contiguous()
        g_pairs = torch.zeros_like(pairs)
        if trans.numel():
            bwd(pairs, offsets, ctx.cap, trans, last, grad_depth, grad_alpha, g_pairs)
        # the gather's gradient; index_add_ is several times faster than autograd's index backward
        g_rows = torch.zeros(ctx.n_rows, 7, dtype=pairs.dtype, device=pairs.device)
        g_rows.index_add_(0, ids.long(), g_pairs)
        return g_rows, None, None, None, None, None, None, None


def default_layout() -> str:
    """The loop layout for the initialised arch: "tile" on the CPU, "pixel" on CUDA."""
    return "tile" if ensure_init() == "cpu" else "pixel"


def composite(means2d, conics, opacities, depths, bins: Bins, width: int, height: int, cap: float,
              layout: str | None = None):
    """Composite projected Gaussians into depth and alpha images with the Taichi kernels.

    Args:
        means2d (N, K, 2) px, conics (N, K, 3) px^-2, opacities (N, K), depths (N, K) m;
        bins: the tile lists of :func:`engine.raster._tiles.bin_gaussians`;
        layout: "tile" or "pixel" (see the module doc); None picks :func:`default_layout`.

    Returns:
        ``(depth (N, H, W) = sum w z, alpha (N, H, W) = sum w)``, differentiable with
        respect to the four inputs.
    """
    ensure_init()
    layout = default_layout() if layout is None else layout
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    n = depths.shape[0]
    rows = torch.cat([means2d, conics, opacities[..., None], depths[..., None]], dim=-1).reshape(-1, 7)
    ids = bins.ids
    if ids.numel() == 0:  # Taichi wants non-empty arrays; offsets are all 0, so nothing is read
        rows = torch.cat([rows, torch.zeros(1, 7, dtype=rows.dtype, device=rows.device)])
        ids = torch.full((1,), rows.shape[0] - 1, dtype=torch.int32, device=rows.device)
    return _Composite.apply(rows.contiguous(), ids.contiguous(), bins.offsets.contiguous(), n, width, height,
                            float(cap), layout)
