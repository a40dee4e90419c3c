"""Taichi splatting: binned gather with a hand-written backward (CPU and CUDA).

Design (why it is shaped like this):

- The grid is cut into compact 3D blocks of ``BLOCK_SHAPE`` voxels (4 x 4 x 16,
  clipped to the grid), numbered block-major. Reach cubes are ~15 x 15 x 11
  voxels at paper scale, so a compact block is covered densely: ~58% of a
  block's (voxel, Gaussian) slots are real pairs, against ~28% for the earlier
  512-voxel one-voxel-thick slabs (measured on the paper scene). Each Gaussian
  is entered into the bin of every block its cube meets (exactly those: box
  against box), by torch work on (K,)- and (entries,)-sized tensors.
- Per block, the splat is a small dense product: with A[v, t] the weight of the
  block's t-th Gaussian at voxel v (0 outside its cube),
  ``features[block] = A @ f[bin]``. Taichi computes A (the irregular part: cube
  tests, Mahalanobis distances, per-voxel products and sums, and the
  normalisation alpha / S folded into A); the product runs as one batched GEMM
  per wave of blocks into a wave-sized staging buffer, whose rows are copied
  once into the (X, Y, Z, C) output (a block's rows are not contiguous there).
  Measured here: Taichi's own channel loops stay scalar (about 3 GFMA/s on
  this CPU) and ``+=`` on global memory compiles to an atomic CAS, while the
  GEMM runs at tens of GFMA/s.
- Per-voxel side values (occupancy, products, sums) live in block-major order
  inside the autograd function; padding voxels of partial blocks get no pairs,
  hence A = 0 rows, and are never copied out.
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
# Voxels per block along x, y, z (clipped to the grid): compact, and a whole Occ3D column
# deep, so the ~15 x 15 x 11 reach cubes of the paper scene fill blocks densely (see above).
BLOCK_SHAPE = (4, 4, 16)
# Elements of the per-wave coefficient buffer (4 MB of float32), and of its staging buffer:
# waves that stay in cache measured faster than the earlier 16 MB ones.
WAVE_ELEMENTS = 1 << 20


def block_shape(grid_shape):
    """``BLOCK_SHAPE`` clipped to the grid: a small grid is not padded past its own size."""
    return tuple(min(b, int(s)) for b, s in zip(BLOCK_SHAPE, grid_shape))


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


def block_voxel_index(grid_shape, block, device):
    """Flat voxel index of each block-major slot, and its inverse.

    Returns:
        rows: (NB * BV,) int64 flat index x * Y * Z + y * Z + z of slot
            b * BV + (lx * by + ly) * bz + lz, or -1 for padding past the grid.
        inv: (X * Y * Z,) int64 slot of each flat voxel.
    """
    x_n, y_n, z_n = (int(s) for s in grid_shape)
    bx, by, bz = block
    nbx, nby, nbz = block_counts(grid_shape, block)
    xs = torch.arange(nbx * bx, device=device)[:, None, None]
    ys = torch.arange(nby * by, device=device)[None, :, None]
    zs = torch.arange(nbz * bz, device=device)[None, None, :]
    flat = (xs * y_n + ys) * z_n + zs
    flat = torch.where((xs < x_n) & (ys < y_n) & (zs < z_n), flat, torch.full_like(flat, -1))
    rows = flat.view(nbx, bx, nby, by, nbz, bz).permute(0, 2, 4, 1, 3, 5).reshape(-1)
    valid = rows >= 0
    inv = torch.empty(x_n * y_n * z_n, dtype=torch.int64, device=device)
    inv[rows[valid]] = torch.nonzero(valid).squeeze(1)
    return rows, inv


@functools.cache
def _kernels(real_name: str, mode: str):
    """Compile-once kernels for one dtype and mode (config baked in with ti.static).

    ``dims`` is (X, Y, Z, bx, by, bz, nbx, nby, nbz); per-voxel side arrays are
    indexed by block-major slot b * BV + lv, lv = (lx * by + ly) * bz + lz.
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

    @ti.kernel
    def fill_e(means: r2, prec: r2, lo: i2, hi: i2, entry: i1, start: l1, g: r1, dims: l1, blocks: l1,
               e_buf: r3):
        """e_i(x) at every (voxel, entry) pair of the wave's blocks; e_buf comes in zeroed.

        One thread per entry (a per-voxel loop testing every entry's cube was measured
        3x slower: indirect loads and branches per slot).
        """
        for bw, t in ti.ndrange(e_buf.shape[0], e_buf.shape[2]):
            b = blocks[bw]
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
                            e_buf[bw, row + z, t] = ti.exp(-0.5 * q)

    @ti.kernel
    def voxel_pass(wt: r2, start: l1, g: r1, blocks: l1, e_buf: r3, a: r3,
                   occ: r1, tnz: r1, nzero: i1, ssum: r1):
        """Per voxel: products and sums over its row of e, and the row of A = (alpha / S) p or p.

        ``a`` may be ``e_buf`` itself: each entry is read before it is overwritten.
        Padding voxels have e = 0 throughout, hence alpha = S = 0 and a zero row.
        """
        for bw, lv in ti.ndrange(a.shape[0], a.shape[1]):
            b = blocks[bw]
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
    def pair_grads(wt: r2, start: l1, g: r1, blocks: l1, e_buf: r3, da: r3,
                   extra: r3, occ: r1, gocc: r1, tnz: r1, nzero: i1, ssum: r1):
        """dA (= G . f_i per pair) -> dL/dp_i in ``da``; the alpha part of dL/de_i in ``extra``.

        Rows are walked without cube tests: entries that are not pairs get values
        that entry_grads never reads.
        """
        for bw, lv in ti.ndrange(da.shape[0], da.shape[1]):
            b = blocks[bw]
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
                    dims: l1, blocks: l1, e_buf: r3, da: r3, extra: r3, gpar: r2):
        """Per (block, Gaussian) entry: sums over its pairs of dL/dmu, dL/dP (6), dL/dw."""
        for bw, t in ti.ndrange(da.shape[0], da.shape[2]):
            b = blocks[bw]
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

    return fill_e, voxel_pass, pair_grads, entry_grads


def _wave_budget(nvox: int, channels: int) -> int:
    """Elements of one wave's buffers: at most WAVE_ELEMENTS, and small next to the output."""
    return max(1 << 18, min(WAVE_ELEMENTS, nvox * channels // 16))


def _waves(start: torch.Tensor, bv: int, budget: int = WAVE_ELEMENTS, channels: int = 1):
    """Groups of blocks whose coefficient (BV x width) and staging (BV x C) buffers each fit
    ``budget`` elements.

    Blocks are taken in order of entry count, so that each wave pads its blocks only
    to a similar width (paper scene: 0.6% padding entries, against 22% for waves of
    consecutive blocks); the rows are scattered to the output by index anyway.

    Returns:
        [(blocks (n,) int64 block numbers, width)], covering every block once.
    """
    counts = (start[1:] - start[:-1]).clamp(min=1)
    order = torch.sort(counts, stable=True).indices
    sorted_counts = counts[order].tolist()
    waves, w0 = [], 0
    for j, c in enumerate(sorted_counts):
        # Counts ascend, so the widest of a wave is its last block.
        if j > w0 and (j - w0 + 1) * bv * max(c, channels) > budget:
            waves.append((order[w0:j], sorted_counts[j - 1]))
            w0 = j
    if sorted_counts:
        waves.append((order[w0:], sorted_counts[-1]))
    return waves


def _padded_entries(entry, start, blocks, width, pad):
    """(n, width) Gaussian ids of the entries of each of ``blocks`` (n,), ``pad`` past the end."""
    idx = start[blocks, None] + torch.arange(width, device=start.device)
    valid = idx < start[blocks + 1, None]
    ent = entry.long()[idx.clamp(max=max(len(entry) - 1, 0))] if len(entry) else torch.zeros_like(idx)
    return torch.where(valid, ent, torch.full_like(ent, pad))


def _scatter_rows(out, rows, stage, padded: bool):
    """out[rows[j]] = stage[j] for the (n, C) staging rows of one wave; rows -1 are padding."""
    if padded:
        keep = rows >= 0
        rows, stage = rows[keep], stage[keep]
    out.index_copy_(0, rows, stage)


def _gather_rows(src, rows, padded: bool):
    """(n, C) rows src[rows[j]] of one wave, zero where rows[j] is padding (-1)."""
    got = torch.index_select(src, 0, rows.clamp(min=0))
    if padded:
        got.masked_fill_((rows < 0)[:, None], 0.0)
    return got


class _SplatFunction(torch.autograd.Function):
    """(means, prec6, weight, feats) -> (features (V, C), occupancy (V,)) in flat voxel order."""

    @staticmethod
    def forward(ctx, means, prec6, weight, feats, lo, hi, entry, start, g, dims, rows, inv, mode):
        fill_e, voxel_pass, _, _ = _kernels("f64" if means.dtype == torch.float64 else "f32", mode)
        bv, nslot, c = int(dims[3] * dims[4] * dims[5]), len(rows), feats.shape[1]
        padded = nslot != len(inv)
        rows_b = rows.view(-1, bv)
        opts = dict(dtype=feats.dtype, device=feats.device)
        out = torch.empty(len(inv), c, **opts)
        occ = torch.zeros(nslot, **opts)
        tnz, ssum = torch.empty(nslot, **opts), torch.empty(nslot, **opts)
        nzero = torch.empty(nslot, dtype=torch.int32, device=feats.device)
        # Detached: Taichi keys compiled kernels on requires_grad too.
        means_d, prec_d, weight_d = means.detach(), prec6.detach(), weight.detach()
        fpad = torch.cat([feats.detach(), feats.new_zeros(1, c)])
        budget = _wave_budget(len(inv), c)
        wpad = torch.cat([weight_d, weight_d.new_zeros(1)])
        for blocks, width in _waves(start, bv, budget, c):
            nb = len(blocks)
            # (blocks, voxels, entries): each voxel's row is contiguous for the voxel passes.
            a = torch.zeros(nb, bv, width, **opts)
            ids = _padded_entries(entry, start, blocks, width, len(feats))
            fill_e(means_d, prec_d, lo, hi, entry, start, g, dims, blocks, a)
            voxel_pass(wpad[ids], start, g, blocks, a, a, occ, tnz, nzero, ssum)
            fb = torch.index_select(fpad, 0, ids.reshape(-1)).view(nb, width, c)
            stage = torch.bmm(a, fb).view(-1, c)
            _scatter_rows(out, rows_b[blocks].reshape(-1), stage, padded)
        ctx.mode = mode
        ctx.save_for_backward(means, prec6, weight, feats, lo, hi, entry, start, g, dims, rows, inv)
        return out, occ[inv]

    @staticmethod
    def backward(ctx, gout, gocc):
        means, prec6, weight, feats, lo, hi, entry, start, g, dims, rows, inv = ctx.saved_tensors
        fill_e, voxel_pass, pair_grads, entry_grads = _kernels(
            "f64" if means.dtype == torch.float64 else "f32", ctx.mode)
        bv, nslot = int(dims[3] * dims[4] * dims[5]), len(rows)
        padded = nslot != len(inv)
        rows_b = rows.view(-1, bv)
        k, c = feats.shape
        opts = dict(dtype=feats.dtype, device=feats.device)
        gout = torch.zeros(len(inv), c, **opts) if gout is None else gout.contiguous()
        gocc_b = torch.zeros(nslot, **opts)
        if gocc is not None:
            gocc_b[inv] = gocc
        occ, tnz, ssum = (torch.empty(nslot, **opts) for _ in range(3))
        nzero = torch.empty(nslot, dtype=torch.int32, device=feats.device)
        means_d, prec_d, weight_d = means.detach(), prec6.detach(), weight.detach()
        fpad = torch.cat([feats.detach(), feats.new_zeros(1, c)])
        gfeat = torch.zeros(k + 1, c, **opts)
        gpar = torch.empty(len(entry), 10, **opts)
        budget = _wave_budget(len(inv), c)
        wpad = torch.cat([weight_d, weight_d.new_zeros(1)])
        for blocks, width in _waves(start, bv, budget, c):
            nb = len(blocks)
            e_buf = torch.zeros(nb, bv, width, **opts)
            a = torch.empty_like(e_buf)
            ids = _padded_entries(entry, start, blocks, width, k)
            wt = wpad[ids]
            fill_e(means_d, prec_d, lo, hi, entry, start, g, dims, blocks, e_buf)
            voxel_pass(wt, start, g, blocks, e_buf, a, occ, tnz, nzero, ssum)
            gblk = _gather_rows(gout, rows_b[blocks].reshape(-1), padded).view(nb, bv, c)
            gfeat.index_add_(0, ids.reshape(-1), torch.bmm(a.transpose(1, 2), gblk).reshape(-1, c))
            fb = torch.index_select(fpad, 0, ids.reshape(-1)).view(nb, width, c)
            da = torch.bmm(gblk, fb.transpose(1, 2))
            extra = a  # A is spent: its buffer holds the alpha part of dL/de
            pair_grads(wt, start, g, blocks, e_buf, da, extra, occ, gocc_b, tnz, nzero, ssum)
            entry_grads(means_d, prec_d, weight_d, lo, hi, entry, start, g, dims, blocks, e_buf, da, extra, gpar)
        gp = torch.zeros(k, 10, **opts).index_add_(0, entry.long(), gpar)
        return (gp[:, 0:3], gp[:, 3:9], gp[:, 9], gfeat[:k]) + (None,) * 9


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
    rows, inv = block_voxel_index(grid.shape, block, dev)
    # origin x y z, voxel size, and the 1e-9 threshold passed in the field's dtype.
    g = torch.tensor([*grid.origin, grid.voxel_size, S_MIN], dtype=dtype, device=dev)
    dims = torch.tensor([*grid.shape, *block, *block_counts(grid.shape, block)], dtype=torch.int64, device=dev)
    out, occ = _SplatFunction.apply(
        means.contiguous(), sym6(prec).contiguous(), weight.contiguous(), field.features[keep].contiguous(),
        lo.to(torch.int32).contiguous(), hi.to(torch.int32).contiguous(), entry, start, g, dims, rows, inv, mode)
    x, y, z = grid.shape
    return out.view(x, y, z, c), occ.view(x, y, z)
