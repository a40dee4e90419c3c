"""The CPU's refresh in two Taichi launches: prune (EMC, eligibility, ranks, keys) and place.

On the CPU a Taichi launch costs about 0.1-0.2 ms and each ndarray argument tens of
microseconds more, while the work of a refresh over K = 8192 slots is a few hundred
thousand simple operations. So the whole slot-side step runs as ONE serial kernel over
packed tensors (no thread-pool wake-ups, no host round trip in between):

1. EMC p = T mu in float64, displacement p - mu, eligibility ((rho >= tau_rho or
   alpha >= tau_alpha) and inside the region box),
   compaction of the eligible slots in ascending order;
2. if more than ``budget`` are eligible: both ranks from stable LSD radix sorts of the
   eligible slots (8-bit digits of the order-preserving bit pattern of the value, so
   equal values keep slot order exactly as torch's stable sort does) and the policy's
   keys (Gumbel keys log r - log E, or the unique integer key of "topk").

torch.topk of the keys, a mask and one index_select gather the survivors' rows; new
slots are drawn by :func:`engine.state.sample_new` and written by ``place``.
The same function as the composed torch reference; tests hold the two together. CUDA
keeps the composed path (a serial kernel would crawl on one GPU thread).
"""
import functools

import taichi as ti

from ._common import NO_CLASS

_T, _BOX, _TAU, _HEAD = 0, 12, 18, 20  # offsets in the float64 parameter vector; u and keys follow


@functools.cache
def prune_kernel(real, sampled: bool, col_a: int, col_b: int):
    """Compiled once per (dtype, policy shape); ``col_a``/``col_b`` are the value columns ranked."""
    rbits, nbits, sign = (ti.u64, 64, 0x8000000000000000) if real == ti.f64 else (ti.u32, 32, 0x80000000)
    rf = ti.types.ndarray(dtype=real, ndim=2)
    i2 = ti.types.ndarray(dtype=ti.i64, ndim=2)

    @ti.func
    def ordered(v, bits_t: ti.template(), top: ti.template()):
        """Unsigned key with the order of the float v (-0.0 taken as +0.0, as torch compares them)."""
        u = ti.bit_cast(v, bits_t)
        if u == bits_t(top):
            u = bits_t(0)
        if (u & bits_t(top)) != 0:
            u = ~u
        else:
            u = u | bits_t(top)
        return u

    @ti.func
    def radix(work: ti.template(), n, src: ti.template(), col: ti.template(), passes: ti.template()):
        """Stable LSD sort of the eligible slots work[0, :n] by the value in column ``col``; the
        slots end in row 6. Each pass moves (key, slot) pairs (keys in rows 1 / 4, slots in 6 / 7),
        so only the first pass reads the values."""
        for j in range(n):
            e = work[0, j]
            work[6, j] = e
            work[1, j] = ti.bit_cast(ti.cast(ordered(src[e, col], rbits, sign), ti.u64), ti.i64)
        for p in ti.static(range(passes)):
            ka, kb, ia, ib = ti.static((1, 4, 6, 7) if p % 2 == 0 else (4, 1, 7, 6))
            for d in range(257):
                work[5, 1 + d] = 0
            for j in range(n):
                work[5, 2 + digit(work[ka, j], p)] += 1
            for d in range(256):
                work[5, 2 + d] += work[5, 1 + d]
            for j in range(n):
                key = work[ka, j]
                d = digit(key, p)
                dst = work[5, 1 + d]
                work[kb, dst], work[ib, dst] = key, work[ia, j]
                work[5, 1 + d] = dst + 1

    @ti.func
    def digit(key, p: ti.template()):
        return ti.cast((ti.bit_cast(key, ti.u64) >> ti.u64(8 * p)) & ti.u64(255), ti.i32)

    @ti.kernel
    def prune(src: rf, par: ti.types.ndarray(dtype=ti.f64, ndim=1), work: i2, out: rf, budget: ti.i32):
        # src (K, 6): mu xyz, rho, alpha, score
        # par: T (12, row-major top rows), box lo/hi (6), tau_rho, tau_alpha, u (K), then keys (K, written
        #      per slot when more than ``budget`` are eligible; -inf for the ineligible)
        # work rows: 0 the eligible slots ascending, 2/3 ranks, 5 [n eligible, histogram], 1/4 and 6/7 radix buffers
        # out (K, 11) per OLD slot: p xyz, p xyz, alpha, rho, displacement xyz (rows the caller gathers)
        for _ in range(1):
            k = src.shape[0]
            n = 0
            tau_rho, tau_alpha = ti.cast(par[_TAU], real), ti.cast(par[_TAU + 1], real)
            for s in range(k):
                inside = 1
                for c in ti.static(range(3)):
                    x = par[_T + 4 * c] * ti.cast(src[s, 0], ti.f64) \
                        + par[_T + 4 * c + 1] * ti.cast(src[s, 1], ti.f64) \
                        + par[_T + 4 * c + 2] * ti.cast(src[s, 2], ti.f64) + par[_T + 4 * c + 3]
                    xr = ti.cast(x, real)
                    out[s, c], out[s, 3 + c] = xr, xr
                    out[s, 8 + c] = ti.cast(x - ti.cast(src[s, c], ti.f64), real)
                    if not (ti.cast(xr, ti.f64) >= par[_BOX + c] and ti.cast(xr, ti.f64) < par[_BOX + 3 + c]):
                        inside = 0
                out[s, 6], out[s, 7] = src[s, 4], src[s, 3]
                if inside and (src[s, 3] >= tau_rho or src[s, 4] >= tau_alpha):  # the paper's OR
                    work[0, n] = s
                    n += 1
            if n > budget:
                radix(work, n, src, col_a, ti.static(8 if real == ti.f64 else 4))
                for j in range(n):
                    work[2, work[6, j]] = j + 1
                if ti.static(col_b != col_a):
                    radix(work, n, src, col_b, ti.static(8 if real == ti.f64 else 4))
                    for j in range(n):
                        work[3, work[6, j]] = j + 1
                for s in range(k):
                    par[_HEAD + k + s] = -ti.math.inf  # ineligible: never among the top keys
                for j in range(n):
                    s = work[0, j]
                    r = work[2, s]
                    if ti.static(col_b != col_a):
                        r = ti.max(r, work[3, s])
                    key = ti.cast(0.0, ti.f64)
                    if ti.static(sampled):
                        key = ti.log(ti.cast(r, ti.f64)) - ti.log(-ti.log(1.0 - par[_HEAD + s]))
                    else:  # unique: larger rank first, then the lower slot
                        key = ti.cast(r * k + (k - 1 - s), ti.f64)
                    par[_HEAD + k + s] = key
            work[5, 0] = n

    return prune


@functools.cache
def place_kernel(real):
    @ti.kernel
    def place(voxels: ti.types.ndarray(dtype=ti.i64, ndim=1), par: ti.types.ndarray(dtype=ti.f64, ndim=1),
              out: ti.types.ndarray(dtype=real, ndim=2), out_i: ti.types.ndarray(dtype=ti.i64, ndim=2)):
        # par: origin xyz, voxel size, ny, nz, first row, first id; centres computed in the state's
        # dtype as VoxelGrid.index_to_world does, so both backends place new slots identically
        ti.loop_config(serialize=True)
        for j in range(voxels.shape[0]):
            ny, nz = ti.cast(par[4], ti.i64), ti.cast(par[5], ti.i64)
            d = ti.cast(par[6], ti.i64) + j
            v = voxels[j]
            index = ti.Vector([v // (ny * nz), (v // nz) % ny, v % nz])
            for c in ti.static(range(3)):
                x = ti.cast(par[c], real) + (ti.cast(index[c], real) + 0.5) * ti.cast(par[3], real)
                out[d, c], out[d, 3 + c] = x, x
            out[d, 6], out[d, 7] = 0.0, 0.0
            out_i[d, 0], out_i[d, 1], out_i[d, 2] = NO_CLASS, 0, ti.cast(par[7], ti.i64) + j

    return place
