"""Taichi splatting: binned gather with a hand-written backward (CPU and CUDA).

Design (why it is shaped like this):

- The flat voxel index range is cut into blocks of ``BV`` consecutive voxels
  (so each block's output rows are one contiguous slab of memory). Each
  Gaussian is entered into the bin of every block its reach cube touches
  (torch work on (K,)- and (entries,)-sized tensors).
- Per block, the splat is a small dense product: with A[v, t] the weight of the
  block's t-th Gaussian at voxel v (0 outside its cube),
  ``features[block] = A @ f[bin]``. Taichi computes A (the irregular part: cube
  tests, Mahalanobis distances, per-voxel products and sums, and the
  normalisation alpha / S folded into A); the product runs as one batched GEMM
  per wave of blocks and writes every output row exactly once, in place, with
  no atomics. Measured here: Taichi's own channel loops stay scalar (about 3
  GFMA/s on this CPU) and ``+=`` on global memory compiles to an atomic CAS,
  while the GEMM runs at tens of GFMA/s.
- Backward (Taichi autodiff is wrong for this loop shape, see TAICHI_NOTES.md;
  derived by hand): dA = G[block] @ f[bin]^T and df[bin] = A^T @ G[block] are
  two more GEMMs; Taichi turns dA into per-pair gradients (one thread per
  voxel, which owns its row) and sums them per (block, Gaussian) entry in
  registers (one thread per entry). With e_i = exp(-q_i / 2),
  q_i = d^T P_i d, d = x - mu_i, p_i = w_i e_i, S = sum p_i:
    probabilistic: A_i = alpha p_i / S, alpha = 1 - prod(1 - e_i)
      dL/dp_i = alpha / S (dA_i - gm),  gm = sum_t dA_t p_t / S = G.(F / alpha)
      dL/de_i = w_i dL/dp_i + (g_alpha + gm) prod_{j != i} (1 - e_j)
    sum: A_i = p_i, occupancy S: dL/dp_i = dA_i + g_occ
    both: de_i/dmu_i = e_i P_i d,  de_i/dP_i = -e_i d d^T / 2.
  The product over j != i is formed from the product of the non-zero factors
  and a count of zero factors, so e_i = 1 (a voxel centre on a mean) is exact.
  Gradients to scales, rotations and opacities follow by torch autograd through
  the (K,)-sized precision and weight (see ``_prepare``).
"""
# No `from __future__ import annotations`: Taichi reads kernel annotations as objects.

import functools

import taichi as ti
import torch

from .._runtime import ensure_init
from ._prepare import precision_and_weight, reach_cubes, sym6

# Values of sum_i p_i at or below this give zero features (issue 2's rule).
S_MIN = 1e-9
# Voxels per block: a 512 x C slab; blocks of one wave share one batched GEMM.
BLOCK_VOXELS = 512
# Elements of the per-wave (blocks, BV, entries) coefficient buffer (16 MB of float32).
WAVE_ELEMENTS = 1 << 22


def bin_gaussians(lo: torch.Tensor, hi: torch.Tensor, grid_shape, bv: int):
    """Enter each Gaussian into the bins of the flat voxel blocks its cube touches.

    A block is the flat index range [b * bv, (b + 1) * bv). Per x slice of a cube
    the touched flat range runs from (x, ylo, zlo) to (x, yhi, zhi).

    Args:
        lo, hi: (K, 3) inclusive voxel ranges (int64).
    Returns:
        entry: (E,) int32 Gaussian of each entry, grouped by block, ascending within one.
        start: (NB + 1,) int64 offsets of each block's entries.
    """
    dev = lo.device
    x_n, y_n, z_n = (int(s) for s in grid_shape)
    k = len(lo)
    nblk = -(-(x_n * y_n * z_n) // bv)
    nx = hi[:, 0] - lo[:, 0] + 1
    g1 = torch.repeat_interleave(torch.arange(k, device=dev), nx)
    first = torch.cumsum(nx, 0) - nx
    xs = lo[g1, 0] + torch.arange(len(g1), device=dev) - first[g1]
    b_lo = ((xs * y_n + lo[g1, 1]) * z_n + lo[g1, 2]) // bv
    b_hi = ((xs * y_n + hi[g1, 1]) * z_n + hi[g1, 2]) // bv
    # Rows of one Gaussian have non-decreasing block ranges; a block spanning two x slices
    # would be entered twice, so each row starts after the previous row's last block.
    prev = torch.cat([b_hi.new_full((1,), -1), b_hi[:-1]])
    same = torch.cat([torch.zeros(1, dtype=torch.bool, device=dev), g1[1:] == g1[:-1]])
    b_lo = torch.where(same, torch.maximum(b_lo, prev + 1), b_lo)
    cnt = (b_hi - b_lo + 1).clamp(min=0)
    g2 = torch.repeat_interleave(g1, cnt)
    first2 = torch.cumsum(cnt, 0) - cnt
    rep = torch.repeat_interleave(torch.arange(len(g1), device=dev), cnt)
    blk = b_lo[rep] + torch.arange(len(g2), device=dev) - first2[rep]
    # Stable: within a block, entries keep ascending Gaussian order (deterministic sums).
    order = torch.sort(blk.to(torch.int32), stable=True).indices
    entry = g2[order].to(torch.int32).contiguous()
    start = torch.zeros(nblk + 1, dtype=torch.int64, device=dev)
    start[1:] = torch.cumsum(torch.bincount(blk, minlength=nblk), 0)
    return entry, start


@functools.cache
def _kernels(real_name: str, mode: str):
    """Compile-once kernels for one dtype and mode (config baked in with ti.static)."""
    real = {"f32": ti.f32, "f64": ti.f64}[real_name]
    prob = mode == "probabilistic"
    r1 = ti.types.ndarray(dtype=real, ndim=1)
    r2 = ti.types.ndarray(dtype=real, ndim=2)
    r3 = ti.types.ndarray(dtype=real, ndim=3)
    i1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    i2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
    l1 = ti.types.ndarray(dtype=ti.i64, ndim=1)

    @ti.func
    def _offset(means: ti.template(), prec: ti.template(), g: ti.template(), i, vx, vy, vz):
        half = ti.cast(0.5, real)
        d0 = g[0] + (ti.cast(vx, real) + half) * g[3] - means[i, 0]
        d1 = g[1] + (ti.cast(vy, real) + half) * g[3] - means[i, 1]
        d2 = g[2] + (ti.cast(vz, real) + half) * g[3] - means[i, 2]
        q = (prec[i, 0] * d0 * d0 + prec[i, 1] * d1 * d1 + prec[i, 2] * d2 * d2
             + 2.0 * (prec[i, 3] * d0 * d1 + prec[i, 4] * d0 * d2 + prec[i, 5] * d1 * d2))
        return d0, d1, d2, ti.exp(-0.5 * q)

    @ti.func
    def _block_rows(b, bv, dims: ti.template(), lo: ti.template(), hi: ti.template(), i, x):
        """For slice x of cube i: the y range of the cube inside block b, and the block's flat range."""
        yz = dims[1] * dims[2]
        nvox = dims[0] * dims[1] * dims[2]
        vb0 = b * bv
        vb1 = ti.min(vb0 + bv, nvox)
        va = ti.max(vb0, x * yz) - x * yz
        vb = ti.min(vb1, (x + 1) * yz) - x * yz  # exclusive, may be <= va
        y0 = ti.max(ti.cast(lo[i, 1], ti.i64), va // dims[2])
        y1 = ti.min(ti.cast(hi[i, 1], ti.i64), (vb - 1) // dims[2])
        return ti.cast(y0, ti.i32), ti.cast(y1, ti.i32), vb0, vb1

    @ti.func
    def _x_range(b, bv, dims: ti.template(), lo: ti.template(), hi: ti.template(), i):
        yz = dims[1] * dims[2]
        nvox = dims[0] * dims[1] * dims[2]
        vb0 = b * bv
        vb1 = ti.min(vb0 + bv, nvox)
        xa = ti.max(ti.cast(lo[i, 0], ti.i64), vb0 // yz)
        xb = ti.min(ti.cast(hi[i, 0], ti.i64), (vb1 - 1) // yz)
        return ti.cast(xa, ti.i32), ti.cast(xb, ti.i32)

    @ti.kernel
    def fill_e(means: r2, prec: r2, lo: i2, hi: i2, entry: i1, start: l1, g: r1, dims: l1, b0: ti.i64,
               e_buf: r3):
        """e_i(x) at every (voxel, entry) pair of the wave's blocks; e_buf comes in zeroed."""
        bv = e_buf.shape[1]
        for bw, t in ti.ndrange(e_buf.shape[0], e_buf.shape[2]):
            b = b0 + bw
            s0 = start[b]
            if t < start[b + 1] - s0:
                i = entry[s0 + t]
                # Per-entry constants in registers: the compiler cannot hoist ndarray loads
                # past the stores into e_buf. Along z, q is a quadratic in d2.
                half = ti.cast(0.5, real)
                vs = g[3]
                m0, m1, m2 = means[i, 0], means[i, 1], means[i, 2]
                q00, q11, q22, q01, q02, q12 = prec[i, 0], prec[i, 1], prec[i, 2], prec[i, 3], prec[i, 4], prec[i, 5]
                z0, z1 = lo[i, 2], hi[i, 2]
                xa, xb = _x_range(b, bv, dims, lo, hi, i)
                for x in range(xa, xb + 1):
                    y0, y1, vb0, vb1 = _block_rows(b, bv, dims, lo, hi, i, x)
                    d0 = g[0] + (ti.cast(x, real) + half) * vs - m0
                    for y in range(y0, y1 + 1):
                        d1 = g[1] + (ti.cast(y, real) + half) * vs - m1
                        c0 = q00 * d0 * d0 + q11 * d1 * d1 + 2.0 * q01 * d0 * d1
                        c1 = 2.0 * (q02 * d0 + q12 * d1)
                        row = (ti.cast(x, ti.i64) * dims[1] + y) * dims[2]
                        for z in range(z0, z1 + 1):
                            v = row + z
                            if vb0 <= v and v < vb1:
                                d2 = g[2] + (ti.cast(z, real) + half) * vs - m2
                                q = c0 + d2 * (c1 + q22 * d2)
                                e_buf[bw, v - vb0, t] = ti.exp(-0.5 * q)

    @ti.kernel
    def voxel_pass(wt: r2, entry: i1, start: l1, g: r1, dims: l1, b0: ti.i64, e_buf: r3, a: r3,
                   occ: r1, tnz: r1, nzero: i1, ssum: r1):
        """Per voxel: products and sums over its row of e, and the row of A = (alpha / S) p or p.

        ``a`` may be ``e_buf`` itself: each entry is read before it is overwritten.
        """
        nvox = dims[0] * dims[1] * dims[2]
        for bw, lv in ti.ndrange(a.shape[0], a.shape[1]):
            b = b0 + bw
            v = b * a.shape[1] + lv
            if v < nvox:
                s0 = start[b]
                n = ti.cast(start[b + 1] - s0, ti.i32)
                t_nz = ti.cast(1.0, real)
                nz = 0
                s = ti.cast(0.0, real)
                for t in range(n):
                    e = e_buf[bw, lv, t]
                    s += wt[bw, t] * e
                    if ti.static(prob):
                        one_m = 1.0 - e
                        if one_m != 0.0:
                            t_nz *= one_m
                        else:
                            nz += 1
                k = ti.cast(1.0, real)
                if ti.static(prob):
                    alpha = ti.cast(1.0, real)
                    if nz == 0:
                        alpha = 1.0 - t_nz
                    k = ti.cast(0.0, real)
                    if s > g[4]:
                        k = alpha / s
                    occ[v] = alpha
                    tnz[v] = t_nz
                    nzero[v] = nz
                else:
                    occ[v] = s
                ssum[v] = s
                for t in range(n):
                    a[bw, lv, t] = k * wt[bw, t] * e_buf[bw, lv, t]
                for t in range(n, a.shape[2]):
                    a[bw, lv, t] = ti.cast(0.0, real)
            else:
                for t in range(a.shape[2]):
                    a[bw, lv, t] = ti.cast(0.0, real)

    @ti.kernel
    def pair_grads(wt: r2, entry: i1, start: l1, g: r1, dims: l1, b0: ti.i64, e_buf: r3, da: r3,
                   extra: r3, occ: r1, gocc: r1, tnz: r1, nzero: i1, ssum: r1):
        """dA (= G . f_i per pair) -> dL/dp_i in ``da``; the alpha part of dL/de_i in ``extra``.

        Rows are walked without cube tests: entries that are not pairs get values
        that entry_grads never reads.
        """
        nvox = dims[0] * dims[1] * dims[2]
        for bw, lv in ti.ndrange(da.shape[0], da.shape[1]):
            b = b0 + bw
            v = b * da.shape[1] + lv
            if v < nvox:
                s0 = start[b]
                n = ti.cast(start[b + 1] - s0, ti.i32)
                if ti.static(prob):
                    s = ssum[v]
                    k = ti.cast(0.0, real)
                    gm = ti.cast(0.0, real)
                    if s > g[4]:
                        k = occ[v] / s
                        for t in range(n):
                            gm += da[bw, lv, t] * wt[bw, t] * e_buf[bw, lv, t]
                        gm /= s
                    galpha = gocc[v] + gm
                    nz = nzero[v]
                    t_nz = tnz[v]
                    for t in range(n):
                        one_m = 1.0 - e_buf[bw, lv, t]
                        dalpha = ti.cast(0.0, real)
                        if one_m != 0.0:
                            if nz == 0:
                                dalpha = t_nz / one_m
                        elif nz == 1:
                            dalpha = t_nz
                        da[bw, lv, t] = k * (da[bw, lv, t] - gm)
                        extra[bw, lv, t] = galpha * dalpha
                else:
                    go = gocc[v]
                    for t in range(n):
                        da[bw, lv, t] = da[bw, lv, t] + go

    @ti.kernel
    def entry_grads(means: r2, prec: r2, weight: r1, lo: i2, hi: i2, entry: i1, start: l1, g: r1,
                    dims: l1, b0: ti.i64, e_buf: r3, da: r3, extra: r3, gpar: r2):
        """Per (block, Gaussian) entry: sums over its pairs of dL/dmu, dL/dP (6), dL/dw."""
        bv = da.shape[1]
        for bw, t in ti.ndrange(da.shape[0], da.shape[2]):
            b = b0 + bw
            s0 = start[b]
            if t < start[b + 1] - s0:
                i = entry[s0 + t]
                w = weight[i]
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
                xa, xb = _x_range(b, bv, dims, lo, hi, i)
                for x in range(xa, xb + 1):
                    y0, y1, vb0, vb1 = _block_rows(b, bv, dims, lo, hi, i, x)
                    for y in range(y0, y1 + 1):
                        for z in range(lo[i, 2], hi[i, 2] + 1):
                            v = (ti.cast(x, ti.i64) * dims[1] + y) * dims[2] + z
                            if vb0 <= v and v < vb1:
                                lv = v - vb0
                                d0, d1, d2, _ = _offset(means, prec, g, i, x, y, z)
                                e = e_buf[bw, lv, t]
                                gp = da[bw, lv, t]
                                aw += gp * e
                                gee = e * gp * w
                                if ti.static(prob):
                                    gee += e * extra[bw, lv, t]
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
                j = s0 + t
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

    return fill_e, voxel_pass, pair_grads, entry_grads


def _wave_budget(nvox: int, channels: int) -> int:
    """Elements of one wave's coefficient buffer: at most WAVE_ELEMENTS, and small next to the output."""
    return max(1 << 20, min(WAVE_ELEMENTS, nvox * channels // 16))


def _waves(start: torch.Tensor, bv: int, budget: int = WAVE_ELEMENTS):
    """Consecutive block ranges [b0, b1) whose padded coefficient buffer fits ``budget`` elements."""
    counts = (start[1:] - start[:-1]).tolist()
    waves, b0, widest = [], 0, 0
    for b, c in enumerate(counts):
        c = max(c, 1)
        if b > b0 and (b - b0 + 1) * bv * max(widest, c) > budget:
            waves.append((b0, b, widest))
            b0, widest = b, 0
        widest = max(widest, c)
    if counts:
        waves.append((b0, len(counts), widest))
    return waves


def _padded_entries(entry, start, b0, b1, width, pad):
    """(b1 - b0, width) Gaussian ids of each block's entries, ``pad`` past the end."""
    idx = start[b0:b1, None] + torch.arange(width, device=start.device)
    valid = idx < start[b0 + 1:b1 + 1, None]
    ent = entry.long()[idx.clamp(max=max(len(entry) - 1, 0))] if len(entry) else torch.zeros_like(idx)
    return torch.where(valid, ent, torch.full_like(ent, pad))


class _SplatFunction(torch.autograd.Function):
    """(means, prec6, weight, feats) -> (features (NB * BV, C), occupancy (NB * BV,)) over bins."""

    @staticmethod
    def forward(ctx, means, prec6, weight, feats, lo, hi, entry, start, g, dims, mode):
        fill_e, voxel_pass, _, _ = _kernels("f64" if means.dtype == torch.float64 else "f32", mode)
        bv, nblk, c = int(dims[3]), len(start) - 1, feats.shape[1]
        opts = dict(dtype=feats.dtype, device=feats.device)
        out = torch.empty(nblk * bv, c, **opts)
        occ = torch.zeros(nblk * bv, **opts)
        tnz, ssum = torch.empty(nblk * bv, **opts), torch.empty(nblk * bv, **opts)
        nzero = torch.empty(nblk * bv, dtype=torch.int32, device=feats.device)
        # Detached: Taichi keys compiled kernels on requires_grad too.
        means_d, prec_d, weight_d = means.detach(), prec6.detach(), weight.detach()
        fpad = torch.cat([feats.detach(), feats.new_zeros(1, c)])
        out_b = out.view(nblk, bv, c)
        budget = _wave_budget(nblk * bv, c)
        wpad = torch.cat([weight_d, weight_d.new_zeros(1)])
        for b0, b1, width in _waves(start, bv, budget):
            # (blocks, voxels, entries): each voxel's row is contiguous for the voxel passes.
            a = torch.zeros(b1 - b0, bv, width, **opts)
            ids = _padded_entries(entry, start, b0, b1, width, len(feats))
            fill_e(means_d, prec_d, lo, hi, entry, start, g, dims, b0, a)
            voxel_pass(wpad[ids], entry, start, g, dims, b0, a, a, occ, tnz, nzero, ssum)
            fb = torch.index_select(fpad, 0, ids.reshape(-1)).view(b1 - b0, width, c)
            torch.bmm(a, fb, out=out_b[b0:b1])
        ctx.mode = mode
        ctx.save_for_backward(means, prec6, weight, feats, lo, hi, entry, start, g, dims)
        return out, occ

    @staticmethod
    def backward(ctx, gout, gocc):
        means, prec6, weight, feats, lo, hi, entry, start, g, dims = ctx.saved_tensors
        fill_e, voxel_pass, pair_grads, entry_grads = _kernels(
            "f64" if means.dtype == torch.float64 else "f32", ctx.mode)
        bv, nblk = int(dims[3]), len(start) - 1
        k, c = feats.shape
        opts = dict(dtype=feats.dtype, device=feats.device)
        gout = torch.zeros(nblk * bv, c, **opts) if gout is None else gout.contiguous()
        gocc = torch.zeros(nblk * bv, **opts) if gocc is None else gocc.contiguous()
        occ, tnz, ssum = (torch.empty(nblk * bv, **opts) for _ in range(3))
        nzero = torch.empty(nblk * bv, dtype=torch.int32, device=feats.device)
        means_d, prec_d, weight_d = means.detach(), prec6.detach(), weight.detach()
        fpad = torch.cat([feats.detach(), feats.new_zeros(1, c)])
        gfeat = torch.zeros(k + 1, c, **opts)
        gpar = torch.empty(len(entry), 10, **opts)
        g_b = gout.view(nblk, bv, c)
        budget = _wave_budget(nblk * bv, c)
        wpad = torch.cat([weight_d, weight_d.new_zeros(1)])
        for b0, b1, width in _waves(start, bv, budget):
            e_buf = torch.zeros(b1 - b0, bv, width, **opts)
            a = torch.empty_like(e_buf)
            ids = _padded_entries(entry, start, b0, b1, width, k)
            wt = wpad[ids]
            fill_e(means_d, prec_d, lo, hi, entry, start, g, dims, b0, e_buf)
            voxel_pass(wt, entry, start, g, dims, b0, e_buf, a, occ, tnz, nzero, ssum)
            gblk = g_b[b0:b1]
            gfeat.index_add_(0, ids.reshape(-1), torch.bmm(a.transpose(1, 2), gblk).reshape(-1, c))
            fb = torch.index_select(fpad, 0, ids.reshape(-1)).view(b1 - b0, width, c)
            da = torch.bmm(gblk, fb.transpose(1, 2))
            extra = a  # A is spent: its buffer holds the alpha part of dL/de
            pair_grads(wt, entry, start, g, dims, b0, e_buf, da, extra, occ, gocc, tnz, nzero, ssum)
            entry_grads(means_d, prec_d, weight_d, lo, hi, entry, start, g, dims, b0, e_buf, da, extra, gpar)
        gp = torch.zeros(k, 10, **opts).index_add_(0, entry.long(), gpar)
        return (gp[:, 0:3], gp[:, 3:9], gp[:, 9], gfeat[:k]) + (None,) * 7


def splat_taichi(field, grid, mode: str, scale_multiplier: float, min_radius: int):
    """Same function as :func:`engine.splat.splat` on Taichi (arguments already validated).

    Returns:
        features (X, Y, Z, C) and occupancy (X, Y, Z), in the field's dtype.
    """
    ensure_init()
    dtype, dev, c = field.dtype, field.device, field.num_channels
    keep = torch.nonzero(field.opacities != 0).squeeze(1)  # opacity exactly 0: skipped
    means, scales = field.means[keep], field.scales[keep]
    prec, weight = precision_and_weight(scales, field.rotations[keep], field.opacities[keep], mode)
    lo, hi = reach_cubes(means, scales, grid, scale_multiplier, min_radius)
    bv = BLOCK_VOXELS
    entry, start = bin_gaussians(lo, hi, grid.shape, bv)
    # origin x y z, voxel size, and the 1e-9 threshold passed in the field's dtype.
    g = torch.tensor([*grid.origin, grid.voxel_size, S_MIN], dtype=dtype, device=dev)
    dims = torch.tensor([*grid.shape, bv], dtype=torch.int64, device=dev)
    out, occ = _SplatFunction.apply(
        means.contiguous(), sym6(prec).contiguous(), weight.contiguous(), field.features[keep].contiguous(),
        lo.to(torch.int32).contiguous(), hi.to(torch.int32).contiguous(), entry, start, g, dims, mode)
    x, y, z = grid.shape
    nvox = grid.num_voxels
    if out.shape[0] != nvox:  # slicing costs an output-sized zero-padded gradient in the backward
        out, occ = out[:nvox], occ[:nvox]
    return out.reshape(x, y, z, c), occ.reshape(x, y, z)
