"""Taichi splatting: binned gather with a hand-written backward (CPU and CUDA).

The grid is cut into blocks of ``1 x by x Z`` voxels (:func:`block_shape`), each one
contiguous run of output rows, and every Gaussian is entered into the bin of each block
its reach cube meets (:func:`bin_gaussians`). Per block the splat is a small dense
product, ``features[block] = k * (e^T @ u[bin])``, with ``e[t, v]`` the t-th entry's
Gaussian at voxel v (0 outside its cube), ``u_i = w_i f_i`` and ``k = alpha / S`` per
voxel (1 in sum mode). Taichi fills ``log e``, the irregular part; torch takes the exp,
the per-voxel factors and one batched GEMM per wave of consecutive blocks, written
straight into the output. Why this split: Taichi's CPU loops stay scalar, torch's GEMM
and vectorised passes do not.

The backward is written by hand (Taichi's reverse mode gets this loop shape wrong): the
same waves and fill, two more GEMMs, and one Taichi thread per (block, Gaussian) entry
for the gradients to the mean and the precision; formulas in
:meth:`_SplatFunction.backward`.

Measurements and the alternatives tried: ``docs/engine_performance.md``.
"""
# No `from __future__ import annotations`: Taichi reads kernel annotations as objects.

import functools

import taichi as ti
import torch

from .._runtime import ensure_init, ti_real
from ..geometry import floor_scales
from ._prepare import precision_and_weight, reach_cubes, sym6

# Values of sum_i p_i at or below this give zero features (the specification's rule).
S_MIN = 1e-9
# The fill writes log e_i clamped to [LOG_E_MIN, 0]: e stays a normal float (denormals
# slow the torch passes that follow, and differ from the exact value by < 2e-38) and
# rounding never lifts e above 1.
LOG_E_MIN = {torch.float32: -87.0, torch.float64: -708.0}
# Target voxels per block (by * Z): 128-row GEMMs keep MKL efficient while the blocks stay
# small next to the reach cubes.
BLOCK_VOXELS = 128
# Elements of one wave's coefficient buffer (8 MB of float32): few launches, small next to
# the output.
WAVE_ELEMENTS = 1 << 21

# The kernels' packed parameters, by name. ``g`` (real, the field's dtype): the grid's
# origin x, y, z and voxel size (m), and the floor of log e.
G_OX, G_OY, G_OZ, G_VOXEL, G_LOG_E_MIN = range(5)
# ``dims`` (int64): the grid shape X, Y, Z; the block shape bx, by, bz; blocks along x, y, z.
D_X, D_Y, D_Z, D_BX, D_BY, D_BZ, D_NBX, D_NBY, D_NBZ = range(9)


def block_shape(grid_shape):
    """(1, by, Z): by the largest divisor of Y with by * Z <= BLOCK_VOXELS (at least 1)."""
    y_n, z_n = int(grid_shape[1]), int(grid_shape[2])
    by = max([d for d in range(1, y_n + 1) if y_n % d == 0 and d * z_n <= BLOCK_VOXELS] or [1])
    return (1, by, z_n)


def block_counts(grid_shape, block):
    """Blocks along x, y, z: (nbx, nby, nbz), partial blocks included."""
    return tuple(-(-int(s) // b) for s, b in zip(grid_shape, block))


def pack_params(grid, block, dtype: torch.dtype, device):
    """The kernels' ``g`` (5,) in ``dtype`` and ``dims`` (9,) int64, in the order of the G_* / D_* names."""
    g = torch.tensor([*grid.origin, grid.voxel_size, LOG_E_MIN[dtype]], dtype=dtype, device=device)
    dims = torch.tensor([*grid.shape, *block, *block_counts(grid.shape, block)], dtype=torch.int64, device=device)
    return g, dims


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
def _kernels(real):
    """The fill of log e and the per-entry gradient sums for one Taichi real type (ti.f32 / ti.f64).

    A block's voxel slot is lv = (lx * by + ly) * bz + lz, so block-major slots
    b * BV + lv are flat voxel indices for the blocks of :func:`block_shape`. Both modes
    share the kernels: what differs between them is per-voxel torch work.
    """
    r1 = ti.types.ndarray(dtype=real, ndim=1)
    r2 = ti.types.ndarray(dtype=real, ndim=2)
    r3 = ti.types.ndarray(dtype=real, ndim=3)
    i1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    i2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
    l1 = ti.types.ndarray(dtype=ti.i64, ndim=1)

    @ti.func
    def _block_origin(b, dims: ti.template()):
        """Block b's first voxel (x0, y0, z0)."""
        bk = b % dims[D_NBZ]
        bj = (b // dims[D_NBZ]) % dims[D_NBY]
        bi = b // (dims[D_NBZ] * dims[D_NBY])
        return (ti.cast(bi * dims[D_BX], ti.i32), ti.cast(bj * dims[D_BY], ti.i32),
                ti.cast(bk * dims[D_BZ], ti.i32))

    @ti.func
    def _box(b, dims: ti.template(), lo: ti.template(), hi: ti.template(), i):
        """Block b's first voxel (x0, y0, z0) and its intersection with cube i, inclusive."""
        x0, y0, z0 = _block_origin(b, dims)
        xa = ti.max(lo[i, 0], x0)
        xb = ti.min(hi[i, 0], x0 + ti.cast(dims[D_BX], ti.i32) - 1)
        ya = ti.max(lo[i, 1], y0)
        yb = ti.min(hi[i, 1], y0 + ti.cast(dims[D_BY], ti.i32) - 1)
        za = ti.max(lo[i, 2], z0)
        zb = ti.min(hi[i, 2], z0 + ti.cast(dims[D_BZ], ti.i32) - 1)
        return x0, y0, z0, xa, xb, ya, yb, za, zb

    @ti.kernel
    def fill_e(means: r2, prec: r2, lo: i2, hi: i2, entry: i1, start: l1, g: r1, dims: l1, b0: ti.i64, e_buf: r3):
        """log e_i(x), clamped to [g[G_LOG_E_MIN], 0], at every pair of the wave's blocks b0 + bw.

        e_buf (blocks, entries, voxels) comes in at the floor (e ~ 1e-38 off the pairs:
        zero to any tolerance); the caller takes the exp in torch, vectorised. Entry-major,
        so each entry's z-runs are contiguous and the GEMM takes A^T as is. One thread
        per entry: it owns its slots, so no atomics.
        """
        for bw, t in ti.ndrange(e_buf.shape[0], e_buf.shape[1]):
            b = b0 + bw
            s0 = start[b]
            if t < start[b + 1] - s0:
                i = entry[s0 + t]
                # Per-entry constants in registers: the compiler cannot hoist ndarray loads
                # past the stores into e_buf. Along z, q is a quadratic in d2.
                half = ti.cast(0.5, real)
                vs = g[G_VOXEL]
                m0, m1, m2 = means[i, 0], means[i, 1], means[i, 2]
                q00, q11, q22, q01, q02, q12 = prec[i, 0], prec[i, 1], prec[i, 2], prec[i, 3], prec[i, 4], prec[i, 5]
                by, bz = ti.cast(dims[D_BY], ti.i32), ti.cast(dims[D_BZ], ti.i32)
                x0, y0, z0, xa, xb, ya, yb, za, zb = _box(b, dims, lo, hi, i)
                for x in range(xa, xb + 1):
                    d0 = g[G_OX] + (ti.cast(x, real) + half) * vs - m0
                    for y in range(ya, yb + 1):
                        d1 = g[G_OY] + (ti.cast(y, real) + half) * vs - m1
                        c0 = q00 * d0 * d0 + q11 * d1 * d1 + 2.0 * q01 * d0 * d1
                        c1 = 2.0 * (q02 * d0 + q12 * d1)
                        row = ((x - x0) * by + (y - y0)) * bz - z0
                        for z in range(za, zb + 1):
                            d2 = g[G_OZ] + (ti.cast(z, real) + half) * vs - m2
                            q = c0 + d2 * (c1 + q22 * d2)
                            e_buf[bw, t, row + z] = ti.min(ti.max(-0.5 * q, g[G_LOG_E_MIN]), 0.0)

    @ti.kernel
    def entry_grads(means: r2, prec: r2, lo: i2, hi: i2, entry: i1, start: l1, g: r1, dims: l1, b0: ti.i64,
                    c_buf: r3, gpar: r2):
        """Per (block, Gaussian) entry, over its pairs: sums of c P d (dL/dmu) and of -c d d^T / 2
        (dL/dP, 6 unique entries, off-diagonals doubled), with c = dL/de e from c_buf (blocks,
        entries, voxels). One thread per entry; it owns its row of gpar."""
        for bw, t in ti.ndrange(c_buf.shape[0], c_buf.shape[1]):
            b = b0 + bw
            s0 = start[b]
            if t < start[b + 1] - s0:
                i = entry[s0 + t]
                half = ti.cast(0.5, real)
                vs = g[G_VOXEL]
                m0, m1, m2 = means[i, 0], means[i, 1], means[i, 2]
                by, bz = ti.cast(dims[D_BY], ti.i32), ti.cast(dims[D_BZ], ti.i32)
                # First (f) and second (p) moments of c d over the pairs; P d and d d^T follow per entry.
                f0 = ti.cast(0.0, real)
                f1 = ti.cast(0.0, real)
                f2 = ti.cast(0.0, real)
                p0 = ti.cast(0.0, real)
                p1 = ti.cast(0.0, real)
                p2 = ti.cast(0.0, real)
                p3 = ti.cast(0.0, real)
                p4 = ti.cast(0.0, real)
                p5 = ti.cast(0.0, real)
                x0, y0, z0, xa, xb, ya, yb, za, zb = _box(b, dims, lo, hi, i)
                for x in range(xa, xb + 1):
                    d0 = g[G_OX] + (ti.cast(x, real) + half) * vs - m0
                    for y in range(ya, yb + 1):
                        d1 = g[G_OY] + (ti.cast(y, real) + half) * vs - m1
                        row = ((x - x0) * by + (y - y0)) * bz - z0
                        # Sums over the z-run first (d0, d1 are constant on it): c, c d2, c d2^2.
                        run = ti.cast(0.0, real)
                        run_z = ti.cast(0.0, real)
                        run_zz = ti.cast(0.0, real)
                        for z in range(za, zb + 1):
                            d2 = g[G_OZ] + (ti.cast(z, real) + half) * vs - m2
                            c = c_buf[bw, t, row + z]
                            run += c
                            run_z += c * d2
                            run_zz += c * d2 * d2
                        f0 += run * d0
                        f1 += run * d1
                        f2 += run_z
                        p0 += run * d0 * d0
                        p1 += run * d1 * d1
                        p2 += run_zz
                        p3 += run * d0 * d1
                        p4 += run_z * d0
                        p5 += run_z * d1
                q00, q11, q22, q01, q02, q12 = prec[i, 0], prec[i, 1], prec[i, 2], prec[i, 3], prec[i, 4], prec[i, 5]
                j = s0 + t
                gpar[j, 0] = q00 * f0 + q01 * f1 + q02 * f2
                gpar[j, 1] = q01 * f0 + q11 * f1 + q12 * f2
                gpar[j, 2] = q02 * f0 + q12 * f1 + q22 * f2
                gpar[j, 3] = -0.5 * p0
                gpar[j, 4] = -0.5 * p1
                gpar[j, 5] = -0.5 * p2
                gpar[j, 6] = -p3
                gpar[j, 7] = -p4
                gpar[j, 8] = -p5

    return fill_e, entry_grads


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


def _voxel_factors(e, wt, mode: str, scratch):
    """Per voxel of a wave, from e (n, W, BV) (entry-major) and the entries' weights wt (n, W).

    S = sum_t w_t e_t. probabilistic: P = prod_t (1 - e_t) with 1 - e left in
    ``scratch`` (e's size, reused across waves: a fresh 8 MB tensor per wave is faulted
    in anew), alpha = 1 - P (e <= 1 by the fill's clamp, and e = 1 gives alpha = 1
    exactly), k = alpha / S and 0 where S <= S_MIN (the specification's rule).
    sum: alpha = S (the occupancy), P = k = None.
    Vectorised torch passes: Taichi's per-voxel loops stay scalar.

    Returns:
        s, p, alpha, k: (n, BV) each (p, k None in sum mode).
    """
    s = torch.bmm(wt[:, None, :], e).squeeze(1)
    if mode != "probabilistic":
        return s, None, s, None
    one = torch.ones((), dtype=e.dtype, device=e.device)
    p = torch.sub(one, e, out=scratch).prod(1)
    alpha = torch.rsub(p, 1.0)
    k = torch.where(s > S_MIN, alpha / s.clamp_min(S_MIN), torch.zeros_like(s))
    return s, p, alpha, k


def _others_product(one_m, p, e):
    """T_i = prod_{j != i} (1 - e_j) per (entry, voxel): ``one_m`` (n, W, BV) is overwritten with it.

    P / (1 - e_i) where no factor is zero; the voxels with P = 0 (a factor exactly 0,
    i.e. e_i = 1 at a voxel centre on a mean, or an underflowed product) are redone
    exactly from e: a column with one zero factor gives the product of the others at
    that entry and 0 elsewhere, one with two or more gives 0.
    """
    t = one_m.reciprocal_().mul_(p[:, None, :])
    zb, zv = torch.nonzero(p == 0, as_tuple=True)
    if len(zb):
        om = 1.0 - e[zb, :, zv]  # (m, W)
        zero = om == 0
        nz = zero.sum(1, keepdim=True)
        rest = torch.where(zero, torch.ones_like(om), om).prod(1, keepdim=True)
        t[zb, :, zv] = torch.where(nz == 0, rest / om, torch.where(zero & (nz == 1), rest, torch.zeros_like(om)))
    return t


class _Workspace:
    """``count`` buffers of the largest wave's (blocks, width, BV) size, allocated once per call
    (each is touched only where a wave needs it: the sum mode never faults its scratch in)."""

    def __init__(self, waves, bv: int, count: int, opts):
        self.bv = bv
        most = max((b1 - b0) * width * bv for b0, b1, width in waves)
        self.bufs = [torch.empty(most, **opts) for _ in range(count)]

    def views(self, nb: int, width: int):
        n = nb * width * self.bv
        return [buf[:n].view(nb, width, self.bv) for buf in self.bufs]


class _Pass:
    """What the forward and the backward share in one call: the detached inputs, u = w f and
    w with a zero pad row (the pad entry's), and the fill of a wave's e, so that both passes
    compute the same coefficients."""

    def __init__(self, means, prec6, weight, feats, lo, hi, entry, start, g, dims):
        self.fill_e, self.entry_grads = _kernels(ti_real(means.dtype))
        self.means, self.prec, self.weight, self.feats = means.detach(), prec6.detach(), weight.detach(), feats.detach()
        self.lo, self.hi, self.entry, self.start, self.g, self.dims = lo, hi, entry, start, g, dims
        self.k, self.c = feats.shape
        self.bv = int(dims[D_BX] * dims[D_BY] * dims[D_BZ])
        self.nvox = int(dims[D_X] * dims[D_Y] * dims[D_Z])
        self.opts = dict(dtype=feats.dtype, device=feats.device)
        self.upad = torch.cat([self.feats * self.weight[:, None], feats.new_zeros(1, self.c)])
        self.wpad = torch.cat([self.weight, weight.new_zeros(1)])
        self.entry_l = entry.long()

    def fill(self, e, b0: int, b1: int, width: int):
        """e (b1 - b0, width, BV) <- e_i at the pairs of blocks b0 <= b < b1 (the floor elsewhere).

        Returns:
            ids: (b1 - b0, width) the entries' Gaussians, the pad index K past each bin.
        """
        e.fill_(LOG_E_MIN[e.dtype])
        self.fill_e(self.means, self.prec, self.lo, self.hi, self.entry, self.start, self.g, self.dims, b0, e)
        e.exp_()
        return _padded_entries(self.entry_l, self.start, b0, b1, width, self.k)

    def entry_sums(self, c_buf, b0: int, gpar):
        """gpar rows of the entries of the wave at b0 <- their pairs' dL/dmu and dL/dP sums, c_buf = dL/de e."""
        self.entry_grads(self.means, self.prec, self.lo, self.hi, self.entry, self.start, self.g, self.dims, b0,
                         c_buf, gpar)


class _SplatFunction(torch.autograd.Function):
    """(means, prec6, weight, feats) -> (features (V, C), occupancy (V,)) in flat voxel order.

    Both passes walk the same waves with the same fill; the weights w live in the
    features (u_i = w_i f_i, formed once per call), so a wave's coefficients are e
    scaled per voxel only: F_v = k_v sum_i e_iv u_i (k = alpha / S, or 1 in sum mode).
    """

    @staticmethod
    def forward(ctx, means, prec6, weight, feats, lo, hi, entry, start, g, dims, mode):
        run = _Pass(means, prec6, weight, feats, lo, hi, entry, start, g, dims)
        bv, c = run.bv, run.c
        out = torch.empty(run.nvox, c, **run.opts)
        occ = torch.empty(run.nvox, **run.opts)  # every voxel lies in one wave: fully written
        waves = _waves(start, bv, _wave_budget(run.nvox, c))
        work = _Workspace(waves, bv, 2, run.opts)
        for b0, b1, width in waves:
            nb = b1 - b0
            e, scratch = work.views(nb, width)
            ids = run.fill(e, b0, b1, width)
            _, _, alpha, k = _voxel_factors(e, run.wpad[ids], mode, scratch)
            occ[b0 * bv:b1 * bv].view(nb, bv).copy_(alpha)
            if k is not None:
                e.mul_(k[:, None, :])
            ub = torch.index_select(run.upad, 0, ids.reshape(-1)).view(nb, width, c)
            torch.bmm(e.transpose(1, 2), ub, out=out[b0 * bv:b1 * bv].view(nb, bv, c))
        ctx.mode, ctx.waves = mode, waves
        ctx.save_for_backward(means, prec6, weight, feats, lo, hi, entry, start, g, dims)
        return out, occ

    @staticmethod
    def backward(ctx, gout, gocc):
        """With D_iv = G_v . u_i (a GEMM), gm = sum_i e_i D_i / S = G . F / alpha and T_i the
        product of (1 - e_j) over j != i:

            probabilistic: dL/de_i = k (D_i - w_i gm) + T_i (g_occ + gm),
                           dL/dw_i |direct = -sum_v e_iv k gm,
            sum:           dL/de_i = D_i + w_i g_occ,  dL/dw_i |direct = sum_v e_iv g_occ;
            both:          dL/du_i = sum_v k e_iv G_v (a GEMM), df_i = w_i dL/du_i,
                           dw_i = f_i . dL/du_i + direct part,
                           de_i/dmu_i = e_i P_i d,  de_i/dP_i = -e_i d d^T / 2.

        Gradients to scales, rotations and opacities follow by torch autograd through
        the (K,)-sized precision and weight (see ``_prepare``).
        """
        run = _Pass(*ctx.saved_tensors)
        prob = ctx.mode == "probabilistic"
        bv, c, k_n, opts = run.bv, run.c, run.k, run.opts
        gout = torch.zeros(run.nvox, c, **opts) if gout is None else gout.contiguous()
        gocc = torch.zeros(run.nvox, **opts) if gocc is None else gocc.contiguous()
        gu = torch.zeros(k_n + 1, c, **opts)  # dL/du, the pad row last
        gw = torch.zeros(k_n + 1, **opts)  # direct part of dL/dw
        gpar = torch.empty(len(run.entry), 9, **opts)
        work = _Workspace(ctx.waves, bv, 4, opts)
        for b0, b1, width in ctx.waves:
            nb = b1 - b0
            e, scratch, d, a = work.views(nb, width)
            ids = run.fill(e, b0, b1, width)
            flat_ids, wt = ids.reshape(-1), run.wpad[ids]
            s, p, _, k = _voxel_factors(e, wt, ctx.mode, scratch)
            gblk = gout[b0 * bv:b1 * bv].view(nb, bv, c)
            gob = gocc[b0 * bv:b1 * bv].view(nb, bv)
            ub = torch.index_select(run.upad, 0, flat_ids).view(nb, width, c)
            torch.bmm(ub, gblk.transpose(1, 2), out=d)
            if prob:
                gm = torch.mul(e, d, out=a).sum(1)
                gm = torch.where(s > S_MIN, gm / s.clamp_min(S_MIN), torch.zeros_like(gm))
                torch.mul(e, k[:, None, :], out=a)
                gu.index_add_(0, flat_ids, torch.bmm(a, gblk).view(-1, c))
                gw.index_add_(0, flat_ids, torch.bmm(e, (k * gm)[:, :, None]).view(-1).neg_())
                t = _others_product(scratch, p, e)
                d.baddbmm_(wt[:, :, None], gm[:, None, :], alpha=-1.0).mul_(k[:, None, :])
                d.addcmul_(t, (gob + gm)[:, None, :])
            else:
                gu.index_add_(0, flat_ids, torch.bmm(e, gblk).view(-1, c))
                gw.index_add_(0, flat_ids, torch.bmm(e, gob[:, :, None]).view(-1))
                d.baddbmm_(wt[:, :, None], gob[:, None, :])
            run.entry_sums(d.mul_(e), b0, gpar)
        gp = torch.zeros(k_n, 9, **opts).index_add_(0, run.entry_l, gpar)
        gu = gu[:k_n]
        gweight = gw[:k_n] + (gu * run.feats).sum(1)
        return (gp[:, 0:3], gp[:, 3:9], gweight, gu * run.weight[:, None]) + (None,) * 7


def splat_taichi(field, grid, mode: str, scale_multiplier: float, min_radius: int):
    """Same function as :func:`engine.splat.splat` on Taichi (arguments already validated).

    Returns:
        features (X, Y, Z, C) and occupancy (X, Y, Z), in the field's dtype.
    """
    ensure_init()
    dtype, dev, c = field.dtype, field.device, field.num_channels
    keep = torch.nonzero(field.opacities != 0).squeeze(1)  # opacity exactly 0: skipped
    means, scales = field.means[keep], floor_scales(field.scales[keep])
    prec, weight = precision_and_weight(scales, field.rotations[keep], field.opacities[keep], mode)
    lo, hi = reach_cubes(means, scales, grid, scale_multiplier, min_radius)
    block = block_shape(grid.shape)
    entry, start = bin_gaussians(lo, hi, grid.shape, block)
    g, dims = pack_params(grid, block, dtype, dev)
    out, occ = _SplatFunction.apply(
        means.contiguous(), sym6(prec).contiguous(), weight.contiguous(), field.features[keep].contiguous(),
        lo.to(torch.int32).contiguous(), hi.to(torch.int32).contiguous(), entry, start, g, dims, mode)
    x, y, z = grid.shape
    return out.view(x, y, z, c), occ.view(x, y, z)
