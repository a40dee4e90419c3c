"""Taichi splatting: binned gather forward and hand-written backward (CPU and CUDA).

Design (why it is shaped like this):

- The grid is cut into blocks of voxels. Each Gaussian is entered into the bin
  of every block its reach cube touches (count, sort by block, prefix sum: done
  with torch on (K,)- and (entries,)-sized tensors).
- Forward: one thread per block. It clears its block of the output, walks the
  Gaussians of its bin, and for each one only the voxels of the cube-block
  intersection, accumulating into the block's output rows, which stay in cache;
  then it normalises and leaves. Every output byte goes to memory once and no
  atomics are needed.
- Backward: the same walk. Gradients that belong to voxels (the per-voxel
  products and sums) live in per-voxel scratch owned by the block's thread;
  gradients that belong to Gaussians are summed over the block's voxels in
  registers and written once per (block, Gaussian) entry into per-entry rows,
  reduced per Gaussian afterwards by ``index_add_``. No atomics either.
- Taichi's reverse-mode autodiff is wrong for this loop shape (see
  TAICHI_NOTES.md), so the backward is derived by hand:
  with e_i = exp(-q_i / 2), q_i = d^T P_i d, d = x - mu_i, p_i = w_i e_i,
  probabilistic: alpha = 1 - prod(1 - e_i), M = sum p_i f_i / sum p_i, F = alpha M
    dL/dp_i = alpha / S (G.f_i - G.M)
    dL/dalpha = g_alpha + G.M,  dalpha/de_i = prod_{j != i} (1 - e_j)
  sum: F = sum p_i f_i, O = sum p_i,  dL/dp_i = G.f_i + g_O
  and for both: de_i/dmu_i = e_i P_i d, de_i/dP_i = -e_i d d^T / 2.
  The product over j != i is formed from the product of the non-zero factors and
  a count of zero factors, so e_i = 1 (a voxel centre on a mean) is exact.
  Gradients to scales, rotations and opacities follow by torch autograd through
  the (K,)-sized precision and weight (see ``_prepare``).
"""
# No `from __future__ import annotations`: Taichi reads kernel annotations as objects.

import functools

import taichi as ti
import torch

from .._runtime import ensure_init
from ._prepare import precision_and_weight, reach_cubes, sym6

_TI_REAL = {torch.float32: ti.f32, torch.float64: ti.f64}
# Values of sum_i p_i at or below this give zero features (issue 2's rule).
S_MIN = 1e-9


def block_shape(arch: str, channels: int, dtype: torch.dtype):
    """Voxel block (bx, by, bz): a cache-sized working set per CPU thread, small blocks for many GPU threads."""
    if arch == "cuda":
        return (4, 4, 4)
    row = channels * (8 if dtype == torch.float64 else 4)
    # Keep the block's output rows (and in the backward its gradient rows) near 256 KB.
    voxels = max(64, min(1024, (256 * 1024) // max(row, 1)))
    if voxels >= 512:
        return (8, 8, 8)
    if voxels >= 256:
        return (8, 8, 4)
    if voxels >= 128:
        return (8, 4, 4)
    return (4, 4, 4)


def bin_gaussians(lo: torch.Tensor, hi: torch.Tensor, grid_shape, block):
    """Enter each Gaussian into the bins of the blocks its cube touches.

    Args:
        lo, hi: (K, 3) inclusive voxel ranges (int64).
    Returns:
        entry_gauss: (E,) int32 Gaussian of each entry, grouped by block.
        bin_start: (NB + 1,) int32 offsets of each block's entries.
        nblocks: (nbx, nby, nbz).
    """
    dev = lo.device
    blk = torch.tensor(block, dtype=torch.int64, device=dev)
    nb = tuple(-(-int(n) // int(b)) for n, b in zip(grid_shape, block))
    blo, bhi = lo // blk, hi // blk
    ext = bhi - blo + 1
    counts = ext.prod(dim=1)
    total = int(counts.sum()) if len(lo) else 0
    gid = torch.repeat_interleave(torch.arange(len(lo), device=dev), counts)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(total, device=dev) - start[gid]
    ey, ez = ext[gid, 1], ext[gid, 2]
    b = blo[gid] + torch.stack([local // (ey * ez), (local // ez) % ey, local % ez], dim=1)
    bid = (b[:, 0] * nb[1] + b[:, 1]) * nb[2] + b[:, 2]
    order = torch.argsort(bid, stable=True)
    entry_gauss = gid[order].to(torch.int32).contiguous()
    nblk = nb[0] * nb[1] * nb[2]
    bin_start = torch.zeros(nblk + 1, dtype=torch.int64, device=dev)
    bin_start[1:] = torch.cumsum(torch.bincount(bid, minlength=nblk), 0)
    return entry_gauss, bin_start.to(torch.int32).contiguous(), nb


@functools.cache
def _kernels(real_name: str, mode: str):
    """Compile-once forward and backward kernels for one dtype and mode."""
    real = {"f32": ti.f32, "f64": ti.f64}[real_name]
    prob = mode == "probabilistic"
    arr_r1 = ti.types.ndarray(dtype=real, ndim=1)
    arr_r2 = ti.types.ndarray(dtype=real, ndim=2)
    arr_i1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    arr_i2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
    grid_t = ti.types.ndarray(dtype=real, ndim=1)  # origin x, y, z, voxel size
    dims_t = ti.types.ndarray(dtype=ti.i32, ndim=1)  # X Y Z bx by bz nbx nby nbz

    @ti.func
    def _block_range(b, dims: ti.template()):
        nby, nbz = dims[7], dims[8]
        b0 = b // (nby * nbz)
        b1 = (b // nbz) % nby
        b2 = b % nbz
        x0, y0, z0 = b0 * dims[3], b1 * dims[4], b2 * dims[5]
        return (x0, ti.min(x0 + dims[3], dims[0]), y0, ti.min(y0 + dims[4], dims[1]),
                z0, ti.min(z0 + dims[5], dims[2]))

    @ti.func
    def _mahalanobis(means: ti.template(), prec: ti.template(), i, g: ti.template(), vx, vy, vz):
        half = ti.cast(0.5, real)
        d0 = g[0] + (ti.cast(vx, real) + half) * g[3] - means[i, 0]
        d1 = g[1] + (ti.cast(vy, real) + half) * g[3] - means[i, 1]
        d2 = g[2] + (ti.cast(vz, real) + half) * g[3] - means[i, 2]
        q = (prec[i, 0] * d0 * d0 + prec[i, 1] * d1 * d1 + prec[i, 2] * d2 * d2
             + 2.0 * (prec[i, 3] * d0 * d1 + prec[i, 4] * d0 * d2 + prec[i, 5] * d1 * d2))
        return d0, d1, d2, q

    @ti.kernel
    def forward(means: arr_r2, prec: arr_r2, weight: arr_r1, feats: arr_r2, lo: arr_i2, hi: arr_i2,
                entry: arr_i1, start: arr_i1, g: grid_t, dims: dims_t,
                out: arr_r2, occ: arr_r1, ssum: arr_r1):
        nc = feats.shape[1]
        for b in range(start.shape[0] - 1):
            x0, x1, y0, y1, z0, z1 = _block_range(b, dims)
            for vx, vy, vz in ti.ndrange((x0, x1), (y0, y1), (z0, z1)):
                v = (vx * dims[1] + vy) * dims[2] + vz
                occ[v] = ti.cast(1.0 if ti.static(prob) else 0.0, real)
                ssum[v] = ti.cast(0.0, real)
                for c in range(nc):
                    out[v, c] = ti.cast(0.0, real)
            for j in range(start[b], start[b + 1]):
                i = entry[j]
                w = weight[i]
                ix0, ix1 = ti.max(lo[i, 0], x0), ti.min(hi[i, 0] + 1, x1)
                iy0, iy1 = ti.max(lo[i, 1], y0), ti.min(hi[i, 1] + 1, y1)
                iz0, iz1 = ti.max(lo[i, 2], z0), ti.min(hi[i, 2] + 1, z1)
                for vx, vy, vz in ti.ndrange((ix0, ix1), (iy0, iy1), (iz0, iz1)):
                    _, _, _, q = _mahalanobis(means, prec, i, g, vx, vy, vz)
                    e = ti.exp(-0.5 * q)
                    p = w * e
                    v = (vx * dims[1] + vy) * dims[2] + vz
                    if ti.static(prob):
                        occ[v] *= 1.0 - e
                    else:
                        occ[v] += p
                    ssum[v] += p
                    for c in range(nc):
                        out[v, c] += p * feats[i, c]
            if ti.static(prob):
                for vx, vy, vz in ti.ndrange((x0, x1), (y0, y1), (z0, z1)):
                    v = (vx * dims[1] + vy) * dims[2] + vz
                    alpha = 1.0 - occ[v]
                    s = ssum[v]
                    k = ti.cast(0.0, real)
                    if s > S_MIN:
                        k = alpha / s
                    for c in range(nc):
                        out[v, c] *= k
                    occ[v] = alpha

    @ti.kernel
    def backward(means: arr_r2, prec: arr_r2, weight: arr_r1, feats: arr_r2, lo: arr_i2, hi: arr_i2,
                 entry: arr_i1, start: arr_i1, g: grid_t, dims: dims_t,
                 fout: arr_r2, occ: arr_r1, gout: arr_r2, gocc: arr_r1,
                 tnz: arr_r1, nzero: arr_i1, ssum: arr_r1, coef: arr_r1, gm: arr_r1,
                 gfeat: arr_r2, gpar: arr_r2):
        nc = feats.shape[1]
        for b in range(start.shape[0] - 1):
            x0, x1, y0, y1, z0, z1 = _block_range(b, dims)
            if ti.static(prob):
                # Pass 1: per-voxel product of non-zero (1 - e), count of zero factors, sum of p.
                for vx, vy, vz in ti.ndrange((x0, x1), (y0, y1), (z0, z1)):
                    v = (vx * dims[1] + vy) * dims[2] + vz
                    tnz[v] = ti.cast(1.0, real)
                    nzero[v] = 0
                    coef[v] = ti.cast(0.0, real)
                    ssum[v] = ti.cast(0.0, real)
                for j in range(start[b], start[b + 1]):
                    i = entry[j]
                    w = weight[i]
                    ix0, ix1 = ti.max(lo[i, 0], x0), ti.min(hi[i, 0] + 1, x1)
                    iy0, iy1 = ti.max(lo[i, 1], y0), ti.min(hi[i, 1] + 1, y1)
                    iz0, iz1 = ti.max(lo[i, 2], z0), ti.min(hi[i, 2] + 1, z1)
                    for vx, vy, vz in ti.ndrange((ix0, ix1), (iy0, iy1), (iz0, iz1)):
                        _, _, _, q = _mahalanobis(means, prec, i, g, vx, vy, vz)
                        e = ti.exp(-0.5 * q)
                        v = (vx * dims[1] + vy) * dims[2] + vz
                        one_m = 1.0 - e
                        if one_m != 0.0:
                            tnz[v] *= one_m
                        else:
                            nzero[v] += 1
                        ssum[v] += w * e
                # G.M per voxel with M = F / alpha; where alpha is 0 but S is not
                # (1 - e rounds to 1), F holds no trace of M and it is rebuilt.
                redo = 0
                for vx, vy, vz in ti.ndrange((x0, x1), (y0, y1), (z0, z1)):
                    v = (vx * dims[1] + vy) * dims[2] + vz
                    s = ssum[v]
                    alpha = occ[v]
                    gm[v] = ti.cast(0.0, real)
                    if s > S_MIN:
                        coef[v] = alpha / s
                        if alpha != 0.0:
                            acc = ti.cast(0.0, real)
                            for c in range(nc):
                                acc += gout[v, c] * fout[v, c]
                            gm[v] = acc / alpha
                        else:
                            redo = 1
                if redo:
                    for j in range(start[b], start[b + 1]):
                        i = entry[j]
                        w = weight[i]
                        ix0, ix1 = ti.max(lo[i, 0], x0), ti.min(hi[i, 0] + 1, x1)
                        iy0, iy1 = ti.max(lo[i, 1], y0), ti.min(hi[i, 1] + 1, y1)
                        iz0, iz1 = ti.max(lo[i, 2], z0), ti.min(hi[i, 2] + 1, z1)
                        for vx, vy, vz in ti.ndrange((ix0, ix1), (iy0, iy1), (iz0, iz1)):
                            v = (vx * dims[1] + vy) * dims[2] + vz
                            if occ[v] == 0.0 and ssum[v] > S_MIN:
                                _, _, _, q = _mahalanobis(means, prec, i, g, vx, vy, vz)
                                p = w * ti.exp(-0.5 * q)
                                acc = ti.cast(0.0, real)
                                for c in range(nc):
                                    acc += gout[v, c] * feats[i, c]
                                gm[v] += p * acc
                    for vx, vy, vz in ti.ndrange((x0, x1), (y0, y1), (z0, z1)):
                        v = (vx * dims[1] + vy) * dims[2] + vz
                        if occ[v] == 0.0 and ssum[v] > S_MIN:
                            gm[v] /= ssum[v]
            # Pass 2: per entry, gradients summed over the block's voxels.
            for j in range(start[b], start[b + 1]):
                i = entry[j]
                w = weight[i]
                ix0, ix1 = ti.max(lo[i, 0], x0), ti.min(hi[i, 0] + 1, x1)
                iy0, iy1 = ti.max(lo[i, 1], y0), ti.min(hi[i, 1] + 1, y1)
                iz0, iz1 = ti.max(lo[i, 2], z0), ti.min(hi[i, 2] + 1, z1)
                for c in range(nc):
                    gfeat[j, c] = ti.cast(0.0, real)
                a0 = ti.cast(0.0, real)
                a1 = ti.cast(0.0, real)
                a2 = ti.cast(0.0, real)
                p0 = ti.cast(0.0, real)
                p1 = ti.cast(0.0, real)
                p2 = ti.cast(0.0, real)
                p3 = ti.cast(0.0, real)
                p4 = ti.cast(0.0, real)
                p5 = ti.cast(0.0, real)
                aw = ti.cast(0.0, real)
                for vx, vy, vz in ti.ndrange((ix0, ix1), (iy0, iy1), (iz0, iz1)):
                    d0, d1, d2, q = _mahalanobis(means, prec, i, g, vx, vy, vz)
                    e = ti.exp(-0.5 * q)
                    v = (vx * dims[1] + vy) * dims[2] + vz
                    k = ti.cast(1.0, real)
                    if ti.static(prob):
                        k = coef[v]
                    kwe = k * w * e
                    dot = ti.cast(0.0, real)
                    for c in range(nc):
                        gv = gout[v, c]
                        dot += gv * feats[i, c]
                        gfeat[j, c] += kwe * gv
                    ge = ti.cast(0.0, real)
                    if ti.static(prob):
                        gp = k * (dot - gm[v])
                        one_m = 1.0 - e
                        da = ti.cast(0.0, real)
                        if one_m != 0.0:
                            if nzero[v] == 0:
                                da = tnz[v] / one_m
                        elif nzero[v] == 1:
                            da = tnz[v]
                        aw += gp * e
                        ge = gp * w + (gocc[v] + gm[v]) * da
                    else:
                        gp = dot + gocc[v]
                        aw += gp * e
                        ge = gp * w
                    gee = ge * e
                    a0 += gee * (prec[i, 0] * d0 + prec[i, 3] * d1 + prec[i, 4] * d2)
                    a1 += gee * (prec[i, 3] * d0 + prec[i, 1] * d1 + prec[i, 5] * d2)
                    a2 += gee * (prec[i, 4] * d0 + prec[i, 5] * d1 + prec[i, 2] * d2)
                    h = -0.5 * gee
                    p0 += h * d0 * d0
                    p1 += h * d1 * d1
                    p2 += h * d2 * d2
                    p3 += 2.0 * h * d0 * d1
                    p4 += 2.0 * h * d0 * d2
                    p5 += 2.0 * h * d1 * d2
                gpar[j, 0] = a0
                gpar[j, 1] = a1
                gpar[j, 2] = a2
                gpar[j, 3] = p0
                gpar[j, 4] = p1
                gpar[j, 5] = p2
                gpar[j, 6] = p3
                gpar[j, 7] = p4
                gpar[j, 8] = p5
                gpar[j, 9] = aw

    return forward, backward


def _grid_args(grid, dtype, device, block, nb):
    g = torch.tensor([*grid.origin, grid.voxel_size], dtype=dtype, device=device)
    dims = torch.tensor([*grid.shape, *block, *nb], dtype=torch.int32, device=device)
    return g, dims


class _SplatFunction(torch.autograd.Function):
    """(means, prec6, weight, feats) -> (features (V, C), occupancy (V,)) over precomputed bins."""

    @staticmethod
    def forward(ctx, means, prec6, weight, feats, lo, hi, entry, start, g, dims, mode):
        fwd, _ = _kernels("f64" if means.dtype == torch.float64 else "f32", mode)
        nvox = int(dims[0]) * int(dims[1]) * int(dims[2])
        out = torch.empty(nvox, feats.shape[1], dtype=feats.dtype, device=feats.device)
        occ = torch.empty(nvox, dtype=feats.dtype, device=feats.device)
        ssum = torch.empty(nvox, dtype=feats.dtype, device=feats.device)
        # Detached views: Taichi keys compiled kernels on requires_grad too.
        fwd(means.detach(), prec6.detach(), weight.detach(), feats.detach(), lo, hi, entry, start, g, dims,
            out, occ, ssum)
        ctx.mode = mode
        ctx.save_for_backward(means, prec6, weight, feats, lo, hi, entry, start, g, dims, out, occ)
        return out, occ

    @staticmethod
    def backward(ctx, gout, gocc):
        means, prec6, weight, feats, lo, hi, entry, start, g, dims, out, occ = ctx.saved_tensors
        _, bwd = _kernels("f64" if means.dtype == torch.float64 else "f32", ctx.mode)
        gout = torch.zeros_like(out) if gout is None else gout.contiguous()
        gocc = torch.zeros_like(occ) if gocc is None else gocc.contiguous()
        nvox, n_ent = occ.shape[0], entry.shape[0]
        real = dict(dtype=feats.dtype, device=feats.device)
        tnz, ssum, coef, gm = (torch.empty(nvox, **real) for _ in range(4))
        nzero = torch.empty(nvox, dtype=torch.int32, device=feats.device)
        gfeat_e = torch.empty(n_ent, feats.shape[1], **real)
        gpar_e = torch.empty(n_ent, 10, **real)
        bwd(means.detach(), prec6.detach(), weight.detach(), feats.detach(), lo, hi, entry, start, g, dims,
            out.detach(), occ.detach(), gout.detach(), gocc.detach(),
            tnz, nzero, ssum, coef, gm, gfeat_e, gpar_e)
        k = means.shape[0]
        idx = entry.long()
        gfeat = torch.zeros(k, feats.shape[1], **real).index_add_(0, idx, gfeat_e)
        del gfeat_e
        gpar = torch.zeros(k, 10, **real).index_add_(0, idx, gpar_e)
        return (gpar[:, 0:3], gpar[:, 3:9], gpar[:, 9], gfeat) + (None,) * 7


def splat_taichi(field, grid, mode: str, scale_multiplier: float, min_radius: int):
    """Same function as :func:`engine.splat.splat` on Taichi (arguments already validated).

    Returns:
        features (X, Y, Z, C) and occupancy (X, Y, Z), in the field's dtype.
    """
    arch = ensure_init()
    dtype, dev, c = field.dtype, field.device, field.num_channels
    keep = torch.nonzero(field.opacities != 0).squeeze(1)  # opacity exactly 0: skipped
    means, scales = field.means[keep], field.scales[keep]
    prec, weight = precision_and_weight(scales, field.rotations[keep], field.opacities[keep], mode)
    lo, hi = reach_cubes(means, scales, grid, scale_multiplier, min_radius)
    block = block_shape(arch, c, dtype)
    entry, start, nb = bin_gaussians(lo, hi, grid.shape, block)
    g, dims = _grid_args(grid, dtype, dev, block, nb)
    out, occ = _SplatFunction.apply(
        means.contiguous(), sym6(prec).contiguous(), weight.contiguous(), field.features[keep].contiguous(),
        lo.to(torch.int32).contiguous(), hi.to(torch.int32).contiguous(), entry, start, g, dims, mode)
    x, y, z = grid.shape
    return out.reshape(x, y, z, c), occ.reshape(x, y, z)
