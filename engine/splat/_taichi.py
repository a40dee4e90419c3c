"""Taichi splatting: binned gather with a hand-written backward (CPU and CUDA).

Design (why it is shaped like this):

- The grid is cut into blocks of ``1 x by x Z`` voxels: one x, ``by`` consecutive y
  (a divisor of Y, so no block is partial) and the whole column in z. Such a block
  is one contiguous run of rows of the (X, Y, Z, C) output, and so is any run of
  consecutive blocks: each wave's GEMM writes its result straight into the output
  (no staging buffer and no scatter, forward or backward), and block-major voxel
  slots are flat voxel indices. With ``by * Z`` about ``BLOCK_VOXELS`` = 128, the
  ~15 x 15 x 11 reach cubes of the paper scene fill a block's (voxel, Gaussian)
  slots densely. Each Gaussian is entered into the bin of every block its cube
  meets (exactly those: box against box), by torch work on (K,)- and
  (entries,)-sized tensors.
- Per block, the splat is a small dense product: with A[v, t] the weight of the
  block's t-th Gaussian at voxel v (0 outside its cube),
  ``features[block] = A @ f[bin]``. Taichi computes the irregular part (cube
  tests and Mahalanobis distances, as log e); torch's vectorised passes take the
  exp, the per-voxel products and sums and the normalisation alpha / S folded
  into A; the product runs as one batched GEMM per wave of consecutive blocks.
  Measured here: Taichi's loops stay scalar (its channel loops about 3 GFMA/s, its
  exp ~10x slower than torch's) and ``+=`` on global memory compiles to an atomic
  CAS, while the GEMM runs at hundreds of GFLOP/s.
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
# The fill writes log e_i clamped to [LOG_E_MIN, 0]: e stays a normal float (denormals
# measured several times slower in the passes that follow; they differ from the exact
# value by less than 2e-38) and rounding never lifts e above 1.
LOG_E_MIN = {torch.float32: -87.0, torch.float64: -708.0}
# Target voxels per block (by * Z): 128-row GEMMs keep MKL efficient while the blocks stay
# small next to the reach cubes (paper scene: 57% of an entry's slots are pairs; 64 and
# 256 measured no faster: more entries to bin and gather, or more padding).
BLOCK_VOXELS = 128
# Elements of the per-wave coefficient buffer (8 MB of float32): measured ~10% faster than
# 4 MB waves and 1.6x faster than 1 MB ones (fewer launches; the passes stream anyway).
WAVE_ELEMENTS = 1 << 21


def block_shape(grid_shape):
    """(1, by, Z): by the largest divisor of Y with by * Z <= BLOCK_VOXELS (at least 1)."""
    y_n, z_n = int(grid_shape[1]), int(grid_shape[2])
    by = max([d for d in range(1, y_n + 1) if y_n % d == 0 and d * z_n <= BLOCK_VOXELS] or [1])
    return (1, by, z_n)


def block_counts(grid_shape, block):
    """Blocks along x, y, z: (nbx, nby, nbz), partial blocks included."""
    return tuple(-(-int(s) // b) for s, b in zip(grid_shape, block))


def bin_gaussians(lo: torch.Tensor, hi: torch.Tensor, grid_shape, block):
    """Enter each Gaussian into the bin of every block its reach cube meets.

    Block (bi, bj, bk) covers voxels [bi * bx, (bi + 1) * bx) x ... and has
    block-major number (bi * nby + bj) * nbz + bk.

    Args:
        lo, hi: (K, 3) inclusive voxel ranges (int64).
        grid_shape: (X, Y, Z).  block: (bx, by, bz) voxels.
    Returns:
        entry: (E,) int32 Gaussian of each entry, grouped by block, ascending within one.
        start: (NB + 1,) int64 offsets of each block's entries.
    """
    dev = lo.device
    nbx, nby, nbz = block_counts(grid_shape, block)
    bsz = torch.tensor(block, dtype=torch.int64, device=dev)
    blo, ext = lo // bsz, hi // bsz - lo // bsz + 1
    cnt = ext.prod(dim=1)
    g = torch.repeat_interleave(torch.arange(len(lo), device=dev), cnt)
    local = torch.arange(len(g), device=dev) - (torch.cumsum(cnt, 0) - cnt)[g]
    ey, ez = ext[g, 1], ext[g, 2]
    bi = blo[g, 0] + local // (ey * ez)
    bj = blo[g, 1] + (local // ez) % ey
    bk = blo[g, 2] + local % ez
    blk = (bi * nby + bj) * nbz + bk
    # Stable: within a block, entries keep ascending Gaussian order (deterministic sums).
    order = torch.sort(blk.to(torch.int32), stable=True).indices
    entry = g[order].to(torch.int32).contiguous()
    nblk = nbx * nby * nbz
    start = torch.zeros(nblk + 1, dtype=torch.int64, device=dev)
    start[1:] = torch.cumsum(torch.bincount(blk, minlength=nblk), 0)
    return entry, start


@functools.cache
def _kernels(real_name: str, mode: str):
    """Compile-once kernels for one dtype and mode (config baked in with ti.static).

    ``dims`` is (X, Y, Z, bx, by, bz, nbx, nby, nbz); per-voxel side arrays are
    indexed by block-major slot b * BV + lv, lv = (lx * by + ly) * bz + lz, which for
    the blocks of :func:`block_shape` is the flat voxel index.
    """
    real = {"f32": ti.f32, "f64": ti.f64}[real_name]
    prob = mode == "probabilistic"
    r1 = ti.types.ndarray(dtype=real, ndim=1)
    r2 = ti.types.ndarray(dtype=real, ndim=2)
    r3 = ti.types.ndarray(dtype=real, ndim=3)
    i1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    i2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
    l1 = ti.types.ndarray(dtype=ti.i64, ndim=1)

    @ti.func
    def _block_origin(b, dims: ti.template()):
        """Block b's first voxel (x0, y0, z0)."""
        bk = b % dims[8]
        bj = (b // dims[8]) % dims[7]
        bi = b // (dims[8] * dims[7])
        return ti.cast(bi * dims[3], ti.i32), ti.cast(bj * dims[4], ti.i32), ti.cast(bk * dims[5], ti.i32)

    @ti.func
    def _box(b, dims: ti.template(), lo: ti.template(), hi: ti.template(), i):
        """Block b's first voxel (x0, y0, z0) and its intersection with cube i, inclusive."""
        x0, y0, z0 = _block_origin(b, dims)
        xa = ti.max(lo[i, 0], x0)
        xb = ti.min(hi[i, 0], x0 + ti.cast(dims[3], ti.i32) - 1)
        ya = ti.max(lo[i, 1], y0)
        yb = ti.min(hi[i, 1], y0 + ti.cast(dims[4], ti.i32) - 1)
        za = ti.max(lo[i, 2], z0)
        zb = ti.min(hi[i, 2], z0 + ti.cast(dims[5], ti.i32) - 1)
        return x0, y0, z0, xa, xb, ya, yb, za, zb

    def make_fill(entry_major: bool):
        """The fill kernel for buffers (blocks, voxels, entries), or (blocks, entries, voxels)
        when ``entry_major`` (each entry's z-runs contiguous: the forward's layout)."""
        t_axis = 1 if entry_major else 2

        @ti.kernel
        def fill_e(means: r2, prec: r2, lo: i2, hi: i2, entry: i1, start: l1, g: r1, dims: l1, b0: ti.i64,
                   e_buf: r3):
            """log e_i(x), clamped to [g[5], 0], at every (voxel, entry) pair of the wave's blocks.

            e_buf comes in at g[5] (e ~ 1e-38 off the pairs: zero to any tolerance) and the
            caller exponentiates it in torch (vectorised: Taichi's exp stays scalar here).

            One thread per entry (a per-voxel loop testing every entry's cube was measured
            3x slower: indirect loads and branches per slot).
            """
            for bw, t in ti.ndrange(e_buf.shape[0], e_buf.shape[t_axis]):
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
                    by, bz = ti.cast(dims[4], ti.i32), ti.cast(dims[5], ti.i32)
                    x0, y0, z0, xa, xb, ya, yb, za, zb = _box(b, dims, lo, hi, i)
                    for x in range(xa, xb + 1):
                        d0 = g[0] + (ti.cast(x, real) + half) * vs - m0
                        for y in range(ya, yb + 1):
                            d1 = g[1] + (ti.cast(y, real) + half) * vs - m1
                            c0 = q00 * d0 * d0 + q11 * d1 * d1 + 2.0 * q01 * d0 * d1
                            c1 = 2.0 * (q02 * d0 + q12 * d1)
                            row = ((x - x0) * by + (y - y0)) * bz - z0
                            for z in range(za, zb + 1):
                                d2 = g[2] + (ti.cast(z, real) + half) * vs - m2
                                q = c0 + d2 * (c1 + q22 * d2)
                                v = ti.min(ti.max(-0.5 * q, g[5]), 0.0)
                                if ti.static(entry_major):
                                    e_buf[bw, t, row + z] = v
                                else:
                                    e_buf[bw, row + z, t] = v

        return fill_e

    fill_e, fill_e_entry_major = make_fill(False), make_fill(True)

    @ti.kernel
    def voxel_pass(wt: r2, start: l1, g: r1, b0: ti.i64, e_buf: r3, a: r3,
                   occ: r1, tnz: r1, nzero: i1, ssum: r1):
        """Per voxel: products and sums over its row of e, and the row of A = (alpha / S) p or p.

        ``a`` may be ``e_buf`` itself: each entry is read before it is overwritten.
        Voxels no Gaussian reaches have e ~ 1e-38 (the fill's floor) throughout, hence
        S <= S_MIN and a zero row in probabilistic mode, and rows ~1e-38 in sum mode.
        """
        for bw, lv in ti.ndrange(a.shape[0], a.shape[1]):
            b = b0 + bw
            v = b * a.shape[1] + lv
            n = ti.cast(start[b + 1] - start[b], ti.i32)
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

    @ti.kernel
    def pair_grads(wt: r2, start: l1, g: r1, b0: ti.i64, e_buf: r3, da: r3,
                   extra: r3, occ: r1, gocc: r1, tnz: r1, nzero: i1, ssum: r1):
        """dA (= G . f_i per pair) -> dL/dp_i in ``da``; the alpha part of dL/de_i in ``extra``.

        Rows are walked without cube tests: entries that are not pairs get values
        that entry_grads never reads.
        """
        for bw, lv in ti.ndrange(da.shape[0], da.shape[1]):
            b = b0 + bw
            v = b * da.shape[1] + lv
            n = ti.cast(start[b + 1] - start[b], ti.i32)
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
        for bw, t in ti.ndrange(da.shape[0], da.shape[2]):
            b = b0 + bw
            s0 = start[b]
            if t < start[b + 1] - s0:
                i = entry[s0 + t]
                w = weight[i]
                half = ti.cast(0.5, real)
                vs = g[3]
                m0, m1, m2 = means[i, 0], means[i, 1], means[i, 2]
                q00, q11, q22, q01, q02, q12 = prec[i, 0], prec[i, 1], prec[i, 2], prec[i, 3], prec[i, 4], prec[i, 5]
                by, bz = ti.cast(dims[4], ti.i32), ti.cast(dims[5], ti.i32)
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
                x0, y0, z0, xa, xb, ya, yb, za, zb = _box(b, dims, lo, hi, i)
                for x in range(xa, xb + 1):
                    d0 = g[0] + (ti.cast(x, real) + half) * vs - m0
                    for y in range(ya, yb + 1):
                        d1 = g[1] + (ti.cast(y, real) + half) * vs - m1
                        row = ((x - x0) * by + (y - y0)) * bz - z0
                        for z in range(za, zb + 1):
                            d2 = g[2] + (ti.cast(z, real) + half) * vs - m2
                            lv = row + z
                            e = e_buf[bw, lv, t]
                            gp = da[bw, lv, t]
                            aw += gp * e
                            gee = e * gp * w
                            if ti.static(prob):
                                gee += e * extra[bw, lv, t]
                            a0 += gee * (q00 * d0 + q01 * d1 + q02 * d2)
                            a1 += gee * (q01 * d0 + q11 * d1 + q12 * d2)
                            a2 += gee * (q02 * d0 + q12 * d1 + q22 * d2)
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

    return fill_e, fill_e_entry_major, voxel_pass, pair_grads, entry_grads


def _wave_budget(nvox: int, channels: int) -> int:
    """Elements of one wave's coefficient buffer: at most WAVE_ELEMENTS, and small next to the output."""
    return max(1 << 18, min(WAVE_ELEMENTS, nvox * channels // 16))


def _waves(start: torch.Tensor, bv: int, budget: int = WAVE_ELEMENTS):
    """Runs of consecutive blocks whose coefficient buffer (blocks x BV x width) fits ``budget``.

    Consecutive, so that a wave's voxels are one contiguous range of output rows; the
    width is the largest entry count of the run (neighbouring blocks share most of
    their Gaussians, so padding stays small).

    Returns:
        [(b0, b1, width)]: blocks b0 <= b < b1, covering every block once, in order.
    """
    counts = (start[1:] - start[:-1]).clamp(min=1).tolist()
    waves, b0, width = [], 0, 0
    for b, c in enumerate(counts):
        w = max(width, c)
        if b > b0 and (b - b0 + 1) * bv * w > budget:
            waves.append((b0, b, width))
            b0, w = b, c
        width = w
    if counts:
        waves.append((b0, len(counts), width))
    return waves


def _padded_entries(entry, start, b0, b1, width, pad):
    """(b1 - b0, width) Gaussian ids of the entries of blocks b0 <= b < b1, ``pad`` past the end.

    ``entry``: (E,) int64 (converted once per splat by the caller, not once per wave)."""
    idx = start[b0:b1, None] + torch.arange(width, device=start.device)
    valid = idx < start[b0 + 1:b1 + 1, None]
    ent = entry[idx.clamp(max=max(len(entry) - 1, 0))] if len(entry) else torch.zeros_like(idx)
    return torch.where(valid, ent, torch.full_like(ent, pad))


def _normalise(e, wt, occ, mode: str):
    """In place, e (n, W, BV) (entry-major) -> A^T, and occupancy (n, BV) written: vectorised torch passes.

    probabilistic: alpha = 1 - prod(1 - e) (e <= 1 by the fill's clamp, and e = 1 gives
    alpha = 1 exactly; a product measured faster than -expm1(sum log1p(-e))), S = sum w e,
    A = (alpha / S) w e, and A = 0 where S <= S_MIN; sum: occupancy S, A = w e.
    Measured faster than the Taichi voxel pass, whose loops stay scalar; the backward
    still runs that pass, which also keeps the zero-factor counts it needs.
    """
    s = torch.bmm(wt[:, None, :], e).squeeze(1)
    if mode == "probabilistic":
        alpha = torch.rsub(e, 1.0).prod(1).neg_().add_(1.0)
        k = torch.where(s > S_MIN, alpha / s.clamp_min(S_MIN), torch.zeros_like(s))
        occ.copy_(alpha)
        e.mul_(wt[:, :, None]).mul_(k[:, None, :])
    else:
        occ.copy_(s)
        e.mul_(wt[:, :, None])


class _SplatFunction(torch.autograd.Function):
    """(means, prec6, weight, feats) -> (features (V, C), occupancy (V,)) in flat voxel order."""

    @staticmethod
    def forward(ctx, means, prec6, weight, feats, lo, hi, entry, start, g, dims, mode):
        _, fill_t, _, _, _ = _kernels("f64" if means.dtype == torch.float64 else "f32", mode)
        bv, c = int(dims[3] * dims[4] * dims[5]), feats.shape[1]
        nvox = int(dims[0] * dims[1] * dims[2])
        opts = dict(dtype=feats.dtype, device=feats.device)
        out = torch.empty(nvox, c, **opts)
        occ = torch.empty(nvox, **opts)  # every voxel lies in one wave: fully written
        # Detached: Taichi keys compiled kernels on requires_grad too.
        means_d, prec_d, weight_d = means.detach(), prec6.detach(), weight.detach()
        fpad = torch.cat([feats.detach(), feats.new_zeros(1, c)])
        wpad = torch.cat([weight_d, weight_d.new_zeros(1)])
        entry_l = entry.long()
        for b0, b1, width in _waves(start, bv, _wave_budget(nvox, c)):
            nb = b1 - b0
            # (blocks, entries, voxels): the fill's z-runs are contiguous, and the GEMM takes A^T as is.
            a = torch.full((nb, width, bv), LOG_E_MIN[feats.dtype], **opts)
            ids = _padded_entries(entry_l, start, b0, b1, width, len(feats))
            fill_t(means_d, prec_d, lo, hi, entry, start, g, dims, b0, a)
            a.exp_()
            _normalise(a, wpad[ids], occ[b0 * bv:b1 * bv].view(nb, bv), mode)
            fb = torch.index_select(fpad, 0, ids.reshape(-1)).view(nb, width, c)
            torch.bmm(a.transpose(1, 2), fb, out=out[b0 * bv:b1 * bv].view(nb, bv, c))
        ctx.mode = mode
        ctx.save_for_backward(means, prec6, weight, feats, lo, hi, entry, start, g, dims)
        return out, occ

    @staticmethod
    def backward(ctx, gout, gocc):
        means, prec6, weight, feats, lo, hi, entry, start, g, dims = ctx.saved_tensors
        fill_e, _, voxel_pass, pair_grads, entry_grads = _kernels(
            "f64" if means.dtype == torch.float64 else "f32", ctx.mode)
        bv = int(dims[3] * dims[4] * dims[5])
        nvox = int(dims[0] * dims[1] * dims[2])
        k, c = feats.shape
        opts = dict(dtype=feats.dtype, device=feats.device)
        gout = torch.zeros(nvox, c, **opts) if gout is None else gout.contiguous()
        gocc = torch.zeros(nvox, **opts) if gocc is None else gocc.contiguous()
        occ, tnz, ssum = (torch.empty(nvox, **opts) for _ in range(3))
        nzero = torch.empty(nvox, dtype=torch.int32, device=feats.device)
        means_d, prec_d, weight_d = means.detach(), prec6.detach(), weight.detach()
        fpad = torch.cat([feats.detach(), feats.new_zeros(1, c)])
        gfeat = torch.zeros(k + 1, c, **opts)
        gpar = torch.empty(len(entry), 10, **opts)
        wpad = torch.cat([weight_d, weight_d.new_zeros(1)])
        entry_l = entry.long()
        for b0, b1, width in _waves(start, bv, _wave_budget(nvox, c)):
            nb = b1 - b0
            e_buf = torch.full((nb, bv, width), LOG_E_MIN[feats.dtype], **opts)
            a = torch.empty_like(e_buf)
            ids = _padded_entries(entry_l, start, b0, b1, width, k)
            wt = wpad[ids]
            fill_e(means_d, prec_d, lo, hi, entry, start, g, dims, b0, e_buf)
            e_buf.exp_()
            voxel_pass(wt, start, g, b0, e_buf, a, occ, tnz, nzero, ssum)
            gblk = gout[b0 * bv:b1 * bv].view(nb, bv, c)
            gfeat.index_add_(0, ids.reshape(-1), torch.bmm(a.transpose(1, 2), gblk).reshape(-1, c))
            fb = torch.index_select(fpad, 0, ids.reshape(-1)).view(nb, width, c)
            da = torch.bmm(gblk, fb.transpose(1, 2))
            extra = a  # A is spent: its buffer holds the alpha part of dL/de
            pair_grads(wt, start, g, b0, e_buf, da, extra, occ, gocc, tnz, nzero, ssum)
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
    block = block_shape(grid.shape)
    entry, start = bin_gaussians(lo, hi, grid.shape, block)
    # origin x y z, voxel size, the 1e-9 threshold and the floor of log e, in the field's dtype.
    g = torch.tensor([*grid.origin, grid.voxel_size, S_MIN, LOG_E_MIN[dtype]], dtype=dtype, device=dev)
    dims = torch.tensor([*grid.shape, *block, *block_counts(grid.shape, block)], dtype=torch.int64, device=dev)
    out, occ = _SplatFunction.apply(
        means.contiguous(), sym6(prec).contiguous(), weight.contiguous(), field.features[keep].contiguous(),
        lo.to(torch.int32).contiguous(), hi.to(torch.int32).contiguous(), entry, start, g, dims, mode)
    x, y, z = grid.shape
    return out.view(x, y, z, c), occ.view(x, y, z)
