"""New slots: voxels drawn without replacement in proportion to a priority volume.

Weights are w = priority (or priority * exp(-beta * density)). The draw is exact
sequential sampling without replacement, done by rejection: i.i.d. draws from the
categorical distribution of w (inverse CDF, float64), keeping each voxel the first
time it comes up. Given the voxels taken so far, the next new voxel is distributed
as w restricted to the others, which is the sequential scheme's law, so the result
is exact. Draws come in runs of about 1.06 * (n still needed) + 16; when a run ends
short with more than half of it repeats, the distribution is rebuilt without the
voxels taken, so heavy voxels cannot stall the draw (a rule on integer counts, the
same for both backends). This needs O(n) random numbers instead of one per voxel
(640 000 on the Occ3D grid, where torch's CPU generator alone would take about 5 ms).
Once every voxel of positive weight is taken, the rest are drawn uniformly among the
others the same way.

Taichi: no prefix sum over the whole volume is written. One parallel pass sums the
weights of blocks of 64 voxels (and checks the priority); on the CPU the same kernel
then takes the serial prefix over the 10 000 block sums (torch.cumsum on CUDA). A
draw binary-searches the block prefix and walks the one block, recomputing its 64
weights; a second mask row holds the voxels excluded when the blocks were summed, so
the walk sees exactly the distribution the sums describe. Keeping first occurrences
is one serial loop (fused with the search on the CPU). That reads the priority once
(2.5 MB) instead of writing a 5 MB float64 CDF, and packs the kernels' arguments
into few tensors (each ndarray argument costs tens of microseconds of launch).
The torch reference keeps the plain global cumsum / searchsorted / unique and consumes
the same random numbers; both compute the same inverse CDF, so they agree draw for
draw except where a uniform falls within float64 rounding of a CDF step (a chance
of order 1e-10 per draw).
"""
import functools

import taichi as ti
import torch

from ._common import check_backend, check_count, check_generator, check_real, ti_real, validate_tensor

BLOCK = 64  # voxels per block: the block prefix fits in cache, a walk reads one or two cache lines


@functools.cache
def _kernels(real, cpu: bool, use_dens: bool, uniform: bool, first: bool):
    """(scan, draw) specialised at compile time: ``first`` = the first scan (nothing excluded yet,
    and the priority is checked), ``uniform`` = weight 1 for every voxel not excluded."""
    arr = ti.types.ndarray(dtype=real, ndim=1)
    f64 = ti.types.ndarray(dtype=ti.f64, ndim=1)
    i64 = ti.types.ndarray(dtype=ti.i64, ndim=1)
    u8_2 = ti.types.ndarray(dtype=ti.u8, ndim=2)
    # a float is finite and >= 0 (or -0.0) exactly when its bits, unsigned, are at most the
    # largest finite positive one, or are those of -0.0; tested on the bits since fast-math folds isnan
    ubits, top, negzero = (ti.u64, 0x7FEFFFFFFFFFFFFF, 0x8000000000000000) if real == ti.f64 else \
        (ti.u32, 0x7F7FFFFF, 0x80000000)

    @ti.func
    def weight(prio: ti.template(), dens: ti.template(), beta, masks: ti.template(), i):
        w = ti.cast(1.0, ti.f64)
        if ti.static(not uniform):
            w = ti.cast(prio[i], ti.f64)
            if ti.static(use_dens):
                w = w * ti.exp(-beta * ti.cast(dens[i], ti.f64))
        if ti.static(not first):  # row 1: the voxels excluded when the blocks were summed
            w = ti.select(masks[1, i] == 0, w, 0.0)
        return ti.select(w > 0, w, 0.0)

    @ti.kernel
    def scan(prio: arr, dens: arr, beta: ti.f64, masks: u8_2, blk: f64):
        # blk: [0, nb) block sums, then (serially) their inclusive prefix; [nb, 2 nb) bad values
        # per block; [2 nb] the total weight; [2 nb + 1] the number of blocks with a bad value
        n = prio.shape[0]
        nb = (blk.shape[0] - 2) // 2
        for b in range(nb):
            acc = ti.cast(0.0, ti.f64)
            bad = 0
            lo = b * BLOCK
            if lo + BLOCK <= n:  # a constant trip count: the common, full block
                for k in range(BLOCK):
                    if ti.static(first):
                        bits = ti.bit_cast(prio[lo + k], ubits)
                        bad |= ti.cast(bits > ubits(top) and bits != ubits(negzero), ti.i32)
                    acc += weight(prio, dens, beta, masks, lo + k)
            else:
                for i in range(lo, n):
                    if ti.static(first):
                        bits = ti.bit_cast(prio[i], ubits)
                        bad |= ti.cast(bits > ubits(top) and bits != ubits(negzero), ti.i32)
                    acc += weight(prio, dens, beta, masks, i)
            blk[b] = acc
            blk[nb + b] = ti.cast(bad, ti.f64)
        if ti.static(cpu):  # the serial prefix in the same launch; on CUDA torch does it
            for _ in range(1):
                run, bad = ti.cast(0.0, ti.f64), ti.cast(0.0, ti.f64)
                for b in range(nb):
                    run += blk[b]
                    blk[b] = run
                    bad += blk[nb + b]
                blk[2 * nb], blk[2 * nb + 1] = run, bad

    @ti.func
    def last_positive(prio: ti.template(), dens: ti.template(), beta, masks: ti.template(), blk: ti.template(),
                      b):
        """The last voxel of positive weight in block b or before (-1 if none)."""
        hit = ti.cast(-1, ti.i64)
        while b >= 0 and hit < 0:
            if blk[b] > ti.select(b > 0, blk[b - 1], 0.0):
                i = ti.min(b * BLOCK + BLOCK, prio.shape[0]) - 1
                while i >= b * BLOCK and hit < 0:
                    if weight(prio, dens, beta, masks, i) > 0:
                        hit = ti.cast(i, ti.i64)
                    i -= 1
            b -= 1
        return hit

    @ti.func
    def search(prio: ti.template(), dens: ti.template(), beta, masks: ti.template(), blk: ti.template(), x):
        """First voxel whose inclusive prefix of weights exceeds x (x in [0, total))."""
        nb = (blk.shape[0] - 2) // 2
        lo, hi = 0, nb
        while lo < hi:
            mid = (lo + hi) // 2
            if blk[mid] > x:
                hi = mid
            else:
                lo = mid + 1
        hit = ti.cast(-1, ti.i64)
        if lo < nb:
            run = ti.select(lo > 0, blk[lo - 1], 0.0)
            for i in range(lo * BLOCK, ti.min(lo * BLOCK + BLOCK, prio.shape[0])):
                run += weight(prio, dens, beta, masks, i)
                if run > x:
                    hit = ti.cast(i, ti.i64)
                    break
        if hit < 0:  # x rounded up to the block's (or the total's) sum: the last positive voxel
            hit = last_positive(prio, dens, beta, masks, blk, ti.min(lo, nb - 1))
        return hit

    @ti.kernel
    def draw(prio: arr, dens: arr, beta: ti.f64, masks: u8_2, blk: f64, u: f64, hit: i64, res: i64,
             filled: ti.i64):
        # res[:n] the voxels drawn, res[n] how many filled, res[n + 1] how many new in this run
        total = blk[blk.shape[0] - 2]
        n = res.shape[0] - 2
        if ti.static(not cpu):  # parallel searches, then the serial first-occurrence pass
            for j in range(u.shape[0]):
                hit[j] = search(prio, dens, beta, masks, blk, u[j] * total)
        for _ in range(1):
            c = filled
            new = ti.cast(0, ti.i64)
            for j in range(u.shape[0]):
                i = ti.cast(0, ti.i64)
                if ti.static(cpu):  # a few thousand searches: one thread beats waking the pool
                    i = search(prio, dens, beta, masks, blk, u[j] * total)
                else:
                    i = hit[j]
                if c < n and masks[0, i] == 0:
                    masks[0, i] = ti.u8(1)
                    res[c] = i
                    c += 1
                    new += 1
            res[n], res[n + 1] = c, new

    return scan, draw


_SCRATCH = {}


def _scratch(size: int, device: torch.device):
    """Reused (masks (2, size) uint8, block table (2 blocks + 2,) float64): fresh buffers per call
    cost page faults. Safe because Taichi calls stay on one thread; only the result leaves sample_new.
    """
    key = (size, str(device))
    if key not in _SCRATCH:
        if len(_SCRATCH) > 4:
            _SCRATCH.clear()
        nb = -(-size // BLOCK)
        _SCRATCH[key] = (torch.empty(2, size, dtype=torch.uint8, device=device),
                         torch.empty(2 * nb + 2, dtype=torch.float64, device=device))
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
    if backend == "taichi":
        return _sample_taichi(prio, dens, density is not None and beta != 0.0, beta, n, generator)
    taken = torch.zeros(size, dtype=torch.bool, device=device)
    out = torch.empty(n, dtype=torch.int64, device=device)
    w = prio.double()
    if density is not None:
        w = w * torch.exp(-beta * dens.double())
    bad = int((~(torch.isfinite(prio) & (prio >= 0))).sum())
    if bad:
        raise ValueError(f"priority must be finite and non-negative; {bad} voxels are not")
    uniform = False
    cdf, total, last, count = _scan_torch(w, taken, uniform)
    filled = 0
    while filled < n:
        if count == 0:  # every voxel of positive weight is taken: uniform among the rest
            uniform = True
            cdf, total, last, count = _scan_torch(w, taken, uniform)
        need = n - filled
        length = need + need // 16 + 16  # a few repeats are expected; more runs are cheap
        u = torch.rand(length, generator=generator, dtype=torch.float64, device=device)
        filled, new = _draw_torch(cdf, total, last, u, taken, out, filled)
        if filled < n and 2 * new < length:  # mostly repeats: rebuild the CDF without the taken voxels
            cdf, total, last, count = _scan_torch(w, taken, uniform)
    return out


def _sample_taichi(prio, dens, use_dens, beta, n, generator, cpu=None):
    """The Taichi twin of the loop above (same runs, same random numbers); see the module docstring.

    ``cpu``: the CPU's kernels (serial prefix and searches) or CUDA's (parallel searches, prefix
    by torch); by default the device's. Tests run CUDA's shape on the CPU too.
    """
    size, device = prio.shape[0], prio.device
    cpu = device.type == "cpu" if cpu is None else cpu
    real = ti_real(prio.dtype)
    masks, blk = _scratch(size, device)  # masks[0]: taken so far; masks[1]: taken at the last scan
    masks.zero_()
    res = torch.empty(n + 2, dtype=torch.int64, device=device)
    hit = res if cpu else None  # the CPU fuses the searches into the serial pass: no hit buffer
    nb = (blk.shape[0] - 2) // 2
    excluded = False  # whether masks[1] holds anything (else the kernels skip reading it)

    def rescan(uniform):
        nonlocal excluded
        if filled:
            masks[1].copy_(masks[0])
            excluded = True
        _kernels(real, cpu, use_dens, uniform, not excluded)[0](prio, dens, beta, masks, blk)
        if not cpu:
            blk[:nb] = torch.cumsum(blk[:nb], 0)
            blk[2 * nb], blk[2 * nb + 1] = blk[nb - 1], blk[nb:2 * nb].sum()
        total, bad = blk[2 * nb:].tolist()
        return total, int(bad)

    filled, uniform = 0, False
    total, bad = rescan(uniform)
    if bad:
        raise ValueError("priority must be finite and non-negative; "
                         f"{int((~(torch.isfinite(prio) & (prio >= 0))).sum())} voxels are not")
    while filled < n:
        if not total > 0:  # every voxel of positive weight is taken: uniform among the rest
            uniform = True
            total, _ = rescan(uniform)
        need = n - filled
        length = need + need // 16 + 16
        u = torch.rand(length, generator=generator, dtype=torch.float64, device=device)
        draw_k = _kernels(real, cpu, use_dens, uniform, not excluded)[1]
        draw_k(prio, dens, beta, masks, blk, u,
               hit if hit is not None else torch.empty(length, dtype=torch.int64, device=device), res, filled)
        filled, new = res[n:].tolist()
        if filled < n and 2 * new < length:  # mostly repeats: rebuild without the taken voxels
            total, _ = rescan(uniform)
    return res[:n]
