"""New slots: voxels drawn without replacement in proportion to a priority volume.

Weights are w = priority (or priority * exp(-beta * density)). The draw is exact
sequential sampling without replacement, done by rejection: i.i.d. draws from the
categorical distribution of w (inverse CDF on a float64 prefix sum), keeping each
voxel the first time it comes up. Given the voxels taken so far, the next new voxel
is distributed as w restricted to the others, which is the sequential scheme's law,
so the result is exact. Draws come in runs of about 1.06 * (n still needed) + 16;
when a run ends short with more than half of it repeats, the prefix sum is rebuilt
without the voxels taken, so heavy voxels cannot stall the draw (a rule on integer
counts, the same for both backends). This needs O(n) random numbers
instead of one per voxel (640 000 on the Occ3D grid, where torch's CPU generator
alone would take about 5 ms). Once every voxel of positive weight is taken, the rest
are drawn uniformly among the others the same way.

Taichi: one serial kernel fuses the weights, the input checks and the prefix sum (on
CUDA, where one thread would crawl, the prefix sum is torch.cumsum instead); one kernel
binary-searches the draws in parallel and then keeps the first occurrences serially.
The torch reference uses cumsum / searchsorted / unique and consumes the same random
numbers, so the two backends agree draw for draw.
"""
import functools
import math

import taichi as ti
import torch

from ._common import check_backend, check_count, check_generator, check_real, ti_real, validate_tensor


@functools.cache
def _kernels(real, serial_search: bool):
    arr = ti.types.ndarray(dtype=real, ndim=1)
    f64 = ti.types.ndarray(dtype=ti.f64, ndim=1)
    i64 = ti.types.ndarray(dtype=ti.i64, ndim=1)
    u8 = ti.types.ndarray(dtype=ti.u8, ndim=1)

    ibits, expo = (ti.i64, 0x7FF0000000000000) if real == ti.f64 else (ti.i32, 0x7F800000)

    @ti.kernel
    def scan(prio: arr, dens: arr, beta: ti.f64, use_dens: ti.i32, uniform: ti.i32, first: ti.i32,
             taken: u8, cdf: f64, stats: f64):
        # stats: total weight, last index of positive weight, number positive, number of bad priorities.
        # first: also clear ``taken`` (saves a pass over the volume).
        for _ in range(1):  # one thread: a prefix sum
            acc, last = ti.cast(0.0, ti.f64), ti.cast(-1.0, ti.f64)
            count, bad = ti.cast(0.0, ti.f64), ti.cast(0.0, ti.f64)
            for i in range(prio.shape[0]):
                if first:
                    taken[i] = ti.u8(0)
                # exponent bits all set = inf or NaN; tested on the bits since fast-math folds isnan
                if (ti.bit_cast(prio[i], ibits) & ibits(expo)) == ibits(expo) or prio[i] < 0:
                    bad += 1
                p = ti.cast(prio[i], ti.f64)
                w = p
                if uniform:
                    w = 1.0
                elif use_dens:
                    w = p * ti.exp(-beta * ti.cast(dens[i], ti.f64))
                if taken[i] or not (w > 0):
                    w = 0.0
                else:
                    last = ti.cast(i, ti.f64)
                    count += 1
                acc += w
                cdf[i] = acc
            stats[0], stats[1], stats[2], stats[3] = acc, last, count, bad

    @ti.kernel
    def draw(cdf: f64, total: ti.f64, last: ti.i64, u: f64, hit: i64, taken: u8, out: i64,
             filled: ti.i64, state: i64):
        # a few thousand searches: on the CPU one thread beats waking the thread pool
        ti.loop_config(serialize=serial_search)
        for j in range(u.shape[0]):  # inverse CDF: first i with cdf[i] > u * total
            n = cdf.shape[0]
            x = u[j] * total
            lo, hi = 0, n
            while lo < hi:
                mid = (lo + hi) // 2
                if cdf[mid] > x:
                    hi = mid
                else:
                    lo = mid + 1
            hit[j] = ti.select(lo < n, ti.cast(lo, ti.i64), last)
        for _ in range(1):  # one thread, in draw order: keep first occurrences
            c = filled
            new = ti.cast(0, ti.i64)
            for j in range(u.shape[0]):
                i = hit[j]
                if c < out.shape[0] and taken[i] == 0:
                    taken[i] = ti.u8(1)
                    out[c] = i
                    c += 1
                    new += 1
            state[0], state[1] = c, new

    return scan, draw


_SCRATCH = {}


def _scratch(size: int, device: torch.device):
    """Reused (taken (size,) bool, cdf (size,) float64) buffers: fresh 5 MB per call costs page faults.

    Safe because Taichi calls stay on one thread; only the result tensor leaves sample_new.
    """
    key = (size, str(device))
    if key not in _SCRATCH:
        if len(_SCRATCH) > 4:
            _SCRATCH.clear()
        _SCRATCH[key] = (torch.empty(size, dtype=torch.bool, device=device),
                         torch.empty(size, dtype=torch.float64, device=device))
    return _SCRATCH[key]


def _scan_torch(w, taken, uniform):
    if uniform:
        w = torch.ones_like(w)
    w = torch.where(taken | ~(w > 0), torch.zeros_like(w), w)
    cdf = torch.cumsum(w, 0)
    pos = torch.nonzero(w > 0).flatten()
    last = int(pos[-1]) if pos.numel() else -1
    return cdf, float(cdf[-1]), last, int(pos.numel())


def _draw_torch(cdf, total, last, u, taken, out, filled):
    hit = torch.searchsorted(cdf, u * total, right=True).clamp_(max=last)
    hit = hit[~taken[hit]]
    if hit.numel() == 0:
        return filled, 0
    uniq, inv = torch.unique(hit, return_inverse=True)
    first = torch.full((uniq.shape[0],), hit.shape[0], dtype=torch.int64, device=hit.device)
    first.scatter_reduce_(0, inv, torch.arange(hit.shape[0], device=hit.device), "amin")
    new = uniq[torch.sort(first).indices][: out.shape[0] - filled]
    taken[new] = True
    out[filled:filled + new.shape[0]] = new
    return filled + new.shape[0], new.shape[0]


def sample_new(priority: torch.Tensor, n: int, generator: torch.Generator, density=None, beta: float = 0.0,
               backend: str = "taichi") -> torch.Tensor:
    """Draw ``n`` distinct voxels, sequentially without replacement, with probability ∝ weight.

    Args:
        priority: (X, Y, Z) non-negative, finite (the model passes |f|_2 of the lifted features).
        n: how many voxels, 0 <= n <= X*Y*Z.
        generator: torch.Generator on the priority's device (all randomness; float64 uniforms).
        density: optional (X, Y, Z); the weight becomes priority * exp(-beta * density).
        beta: finite; only used with ``density``.
        backend: "taichi" or "torch" (the reference; same random numbers, same result).

    Returns:
        int64 (n,) flat row-major indices into ``priority`` ((x * Y + y) * Z + z, as
        :meth:`engine.VoxelGrid.flat_index`), in draw order. Where fewer than n voxels have
        positive weight (weights that underflow to 0 in float64 count as 0), all of those come
        first and the rest are drawn uniformly among the others.

    Raises:
        ValueError: bad shapes, negative or non-finite priority, n larger than the grid.
    """
    validate_tensor(priority, "priority", (None, None, None), finite=False)
    device = priority.device
    n = check_count(n, "n")
    size = priority.numel()
    if n > size:
        raise ValueError(f"n = {n} is larger than the priority volume's {size} voxels {tuple(priority.shape)}")
    if density is not None:
        validate_tensor(density, "density", tuple(priority.shape), priority.dtype, device)
    beta = check_real(beta, "beta")
    check_generator(generator, device)
    check_backend(backend, (priority, "priority"))
    prio = priority.reshape(-1).contiguous()
    dens = density.reshape(-1).contiguous() if density is not None else prio
    fused_scan = backend == "taichi" and device.type != "cuda"
    if fused_scan:
        taken, cdf = _scratch(size, device)  # the first scan clears ``taken``
    else:
        taken = torch.zeros(size, dtype=torch.bool, device=device)
    out = torch.empty(n, dtype=torch.int64, device=device)
    scan_k, draw_k = _kernels(ti_real(priority.dtype), device.type == "cpu") if backend == "taichi" else (None, None)
    taken_u8 = taken.view(torch.uint8)
    state = torch.empty(2, dtype=torch.int64, device=device)
    if fused_scan:
        stats = torch.empty(4, dtype=torch.float64, device=device)

        calls = [0]

        def rescan(uniform):
            scan_k(prio, dens, beta, int(density is not None), int(uniform), int(calls[0] == 0), taken_u8, cdf, stats)
            calls[0] += 1
            total, last, count, bad = stats.tolist()
            return total, int(last), int(count), int(bad)
    else:
        w = prio.double()
        if density is not None:
            w = w * torch.exp(-beta * dens.double())
        bad = int((~(torch.isfinite(prio) & (prio >= 0))).sum())

        def rescan(uniform):
            nonlocal cdf
            cdf, total, last, count = _scan_torch(w, taken, uniform)
            return total, last, count, bad

    uniform = False
    total, last, count, bad = rescan(uniform)
    if bad:
        raise ValueError(f"priority must be finite and non-negative; {bad} voxels are not")
    filled = 0
    while filled < n:
        if count == 0:  # every voxel of positive weight is taken: uniform among the rest
            uniform = True
            total, last, count, _ = rescan(uniform)
        need = n - filled
        length = need + need // 16 + 16  # a few repeats are expected; more runs are cheap
        u = torch.rand(length, generator=generator, dtype=torch.float64, device=device)
        if backend == "taichi":
            hit = torch.empty(length, dtype=torch.int64, device=device)
            draw_k(cdf, total, last, u, hit, taken_u8, out, filled, state)
            filled, new = state.tolist()
        else:
            filled, new = _draw_torch(cdf, total, last, u, taken, out, filled)
        if filled < n and 2 * new < length:  # mostly repeats: rebuild the CDF without the taken voxels
            total, last, count, _ = rescan(uniform)
    return out
