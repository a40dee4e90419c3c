"""Benchmark voxel splatting: the Taichi backend against the torch reference, in one run.

Scenes (float32, random field from ``engine.demo.random_field``: means uniform
in the grid, scales log-uniform in [0.1, 1.5] m, random rotations, opacities
U(0, 1), standard-normal features):

- paper: K = 8192, C = 128, the Occ3D grid 200 x 200 x 16 at 0.4 m;
- small: K = 1024, C = 32, a 100 x 100 x 8 grid at 0.4 m.

Per backend: forward time (autograd on, as in training), forward+backward time
(backward of sum(features * G) + sum(occupancy * g) with fixed random G, g),
peak memory, and (Gaussian, voxel) pairs per second. The machine's copy
bandwidth is measured in the same run (``dst.copy_(src)`` on preallocated
buffers the size of the output); the bandwidth floor is the time to copy the
output tensors once at that rate. Three more bounds are measured and printed
beside it: writing a freshly allocated output once (on the CPU the kernel
faults in every new page on first touch, which a copy between warm buffers
never pays); the pair GEMM floor, one multiply-add per (Gaussian, voxel)
pair and channel at the rate the machine's batched GEMM reaches on the
splat's wave shape (see :func:`gemm_flops`); and the design's own GEMM, the
same rate over the coefficient slots the Taichi forward multiplies (pairs
plus the padding of reach cubes to blocks and of blocks to their wave's
widest bin, see :func:`coefficient_slots`). The roofline floor is the larger of the
bandwidth floor and the pair GEMM floor: the forward's arithmetic intensity (2 x
pairs x C FLOP over the output bytes) against the machine's ridge point (GEMM
FLOP/s over copy bytes/s) says which of the two binds.

Memory method: torch's CPU allocations are invisible to tracemalloc, so the
peak is the process's resident high-water mark (``VmHWM``, reset through
``/proc/self/clear_refs``) minus the resident size just before the call, with
inputs and G, g already allocated. Reported as a ratio to the output bytes. On
CUDA, torch.cuda.max_memory_allocated is used instead.

Timings are medians over ``--repeats`` (``--ref-repeats`` for the slow torch
reference); process CPU time is recorded too, since the 2-core machine may be
shared. ``OMP_WAIT_POLICY=PASSIVE`` is set unless given (see below). Writes JSON with ``--out``.

    python tools/bench_splat.py --scale both --repeats 3 --ref-repeats 1 --out bench_splat.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # no [Taichi] start-up lines (sgetaichi.cli)
os.environ.setdefault("TI_LOG_LEVEL", "warn")
# Idle OpenMP workers of torch spin by default and starve Taichi's threads between the
# GEMMs and the kernels of one splat (measured: ~1.5x CPU time); must be set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# As engine/_runtime.py sets it (this script imports torch first): huge pages for big tensors.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

import torch  # noqa: E402

import engine  # noqa: E402
from sgetaichi import provenance  # noqa: E402
from engine import GaussianField, VoxelGrid  # noqa: E402
from engine.demo import random_field  # noqa: E402
from engine.splat import splat  # noqa: E402
from engine.splat._prepare import reach_cubes  # noqa: E402
from engine.splat._taichi import _wave_budget, _waves, bin_gaussians, block_shape  # noqa: E402

SCALES = {
    "small": dict(k=1024, c=32, grid=VoxelGrid((-20.0, -20.0, -1.0), 0.4, (100, 100, 8))),
    "paper": dict(k=8192, c=128, grid=VoxelGrid.occ3d()),
}


def _proc_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{key} not in /proc/self/status")


class PeakMemory:
    """Peak bytes allocated above the level at entry (RSS high-water mark on CPU)."""

    def __init__(self, device):
        self.cuda = device.type == "cuda"

    def __enter__(self):
        if self.cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.base = torch.cuda.memory_allocated()
        else:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # resets VmHWM to the current RSS
            self.base = _proc_kb("VmRSS") * 1024
        return self

    def __exit__(self, *exc):
        if self.cuda:
            torch.cuda.synchronize()
            self.peak = torch.cuda.max_memory_allocated() - self.base
        else:
            self.peak = _proc_kb("VmHWM") * 1024 - self.base
        return False


def _median_seconds(fn, device, repeats: int) -> float:
    """Median wall seconds of ``fn()`` over ``repeats`` runs, synchronised on CUDA."""
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def copy_bandwidth(nbytes: int, device, repeats: int = 5) -> float:
    """Bytes per second copied by dst.copy_(src) of ``nbytes`` buffers (median)."""
    n = max(1, nbytes // 4)
    src = torch.rand(n, device=device)
    dst = torch.empty_like(src)
    dst.copy_(src)  # touch the pages once
    return n * 4 / _median_seconds(lambda: dst.copy_(src), device, repeats)


def fresh_write_seconds(nbytes: int, device, repeats: int = 3) -> float:
    """Seconds to allocate a fresh tensor of ``nbytes`` and write it once (median).

    Unlike the copy bandwidth this pays what a new output really costs on the CPU: the
    kernel faults in and zeroes every fresh page on first touch."""
    n = max(1, nbytes // 4)
    return _median_seconds(lambda: torch.empty(n, device=device).fill_(1.0), device, repeats)


def gemm_flops(device, c: int, repeats: int = 5) -> float:
    """Float32 FLOP/s of the batched GEMM shape the Taichi splat runs per wave: 128 blocks of
    (128 voxels x 96 entries) by (96 entries x C), the coefficients a transposed view as
    in the splat, into a preallocated output."""
    a = torch.rand(128, 96, 128, device=device)
    b = torch.rand(128, 96, c, device=device)
    out = torch.empty(128, 128, c, device=device)
    torch.bmm(a.transpose(1, 2), b, out=out)
    return 2 * 128 * 128 * 96 * c / _median_seconds(lambda: torch.bmm(a.transpose(1, 2), b, out=out), device, repeats)


def coefficient_slots(lo: torch.Tensor, hi: torch.Tensor, grid: VoxelGrid, channels: int) -> int:
    """(voxel, entry) coefficient slots the Taichi splat's forward GEMMs multiply for the
    reach cubes lo, hi (see :func:`reach`): every block's voxels times the widest bin of
    its wave (its design's padding included)."""
    block = block_shape(grid.shape)
    _, start = bin_gaussians(lo, hi, grid.shape, block)
    bv = block[0] * block[1] * block[2]
    waves = _waves(start, bv, _wave_budget(grid.num_voxels, channels))
    return sum((b1 - b0) * bv * width for b0, b1, width in waves)


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def output_bytes(grid: VoxelGrid, channels: int) -> int:
    """Bytes of the splat's float32 outputs: features (X, Y, Z, C) and occupancy (X, Y, Z)."""
    return grid.num_voxels * (channels + 1) * 4


def reach(field: GaussianField, grid: VoxelGrid):
    """Inclusive reach cubes (lo, hi) of the Gaussians the splat keeps (opacity != 0), at its defaults."""
    keep = field.opacities != 0
    return reach_cubes(field.means[keep], field.scales[keep], grid, 3.0, 1)


def bench_backend(field, grid, backend, repeats, gf, go):
    params = [t.detach().clone().requires_grad_() for t in
              (field.means, field.scales, field.rotations, field.opacities, field.features)]
    dev = field.device

    def forward():
        return splat(GaussianField(*params), grid, backend=backend)

    def fwd_bwd():
        f, o = forward()
        torch.autograd.backward((f, o), (gf, go))
        for p in params:
            p.grad = None

    res = {}
    for name, fn in (("forward", forward), ("forward_backward", fwd_bwd)):
        walls, cpus = [], []
        for r in range(repeats):
            with PeakMemory(dev) as mem:
                _sync(dev)
                t0, c0 = time.perf_counter(), time.process_time()
                out = fn()
                _sync(dev)
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
                del out
            res.setdefault(f"{name}_peak_bytes", 0)
            res[f"{name}_peak_bytes"] = max(res[f"{name}_peak_bytes"], mem.peak)
            print(f"  {backend:6s} {name:16s} run {r + 1}/{repeats}: {walls[-1]:.3f} s wall, "
                  f"{cpus[-1]:.3f} s CPU, peak +{mem.peak / 2**20:.0f} MiB", flush=True)
        res[f"{name}_s"] = statistics.median(walls)
        res[f"{name}_cpu_s"] = statistics.median(cpus)
        res[f"{name}_all_s"] = walls
    return res


def bench_scale(name, arch, repeats, ref_repeats, seed):
    cfg = SCALES[name]
    grid, k, c = cfg["grid"], cfg["k"], cfg["c"]
    dev = torch.device("cuda" if arch == "cuda" else "cpu")
    gen = torch.Generator().manual_seed(seed)
    field = random_field(grid, k, c, gen, device=dev)
    gf = torch.randn(*grid.shape, c, generator=gen).to(dev)
    go = torch.randn(*grid.shape, generator=gen).to(dev)
    out_bytes = output_bytes(grid, c)
    lo, hi = reach(field, grid)
    pairs = int((hi - lo + 1).prod(dim=1).sum())
    print(f"[{name}] K={k} C={c} grid={grid.shape}: {pairs} (Gaussian, voxel) pairs, "
          f"output {out_bytes / 2**20:.0f} MiB", flush=True)
    # Warm-up: compiles (or loads from the offline cache) the Taichi kernels.
    params = [t.detach().clone().requires_grad_() for t in
              (field.means, field.scales, field.rotations, field.opacities, field.features)]
    f, o = splat(GaussianField(*params), grid)
    torch.autograd.backward((f, o), (gf, go))
    # The reference's first call in a process pays one-off start-up costs (small scale: 2.4 s
    # cold against 0.5 s warm; a warm-up on 64 Gaussians left 1.0 s): warm it on up to 1024
    # Gaussians, the whole small scene and an eighth of the paper one.
    f, o = splat(GaussianField(*(p[:1024] for p in params)), grid, backend="torch")
    torch.autograd.backward((f, o), (gf, go))
    del f, o, params
    bw = copy_bandwidth(out_bytes, dev)
    floor = out_bytes / bw
    # Three more floors that bound the forward (reported, not targets): writing a fresh
    # output (page faults included), one multiply-add per (pair, channel) at the
    # machine's GEMM rate, and that rate over the design's coefficient slots.
    fresh = fresh_write_seconds(out_bytes, dev)
    flops = gemm_flops(dev, c)
    slots = coefficient_slots(lo, hi, grid, c)
    pair_flop = 2.0 * pairs * c  # one multiply-add per (pair, channel)
    row = {"K": k, "C": c, "grid_shape": list(grid.shape), "pairs": pairs, "output_bytes": out_bytes,
           "copy_bandwidth_Bps": bw, "bandwidth_floor_s": floor, "fresh_output_write_s": fresh,
           "gemm_flops": flops, "pair_gemm_floor_s": pair_flop / flops,
           "coefficient_slots": slots, "slot_gemm_s": 2.0 * slots * c / flops,
           "arithmetic_intensity_flop_per_byte": pair_flop / out_bytes, "ridge_flop_per_byte": flops / bw}
    row["roofline_floor_s"] = max(floor, row["pair_gemm_floor_s"])
    row["taichi"] = bench_backend(field, grid, "taichi", repeats, gf, go)
    row["torch"] = bench_backend(field, grid, "torch", ref_repeats, gf, go)
    for b in ("taichi", "torch"):
        r = row[b]
        r["forward_pairs_per_s"] = pairs / r["forward_s"]
        r["forward_backward_pairs_per_s"] = pairs / r["forward_backward_s"]
        r["forward_peak_over_output"] = r["forward_peak_bytes"] / out_bytes
        r["forward_backward_peak_over_output"] = r["forward_backward_peak_bytes"] / out_bytes
    t, ref = row["taichi"], row["torch"]
    row["ratios"] = {
        "forward_speedup_vs_torch": ref["forward_s"] / t["forward_s"],
        "forward_backward_speedup_vs_torch": ref["forward_backward_s"] / t["forward_backward_s"],
        "taichi_forward_over_bandwidth_floor": t["forward_s"] / floor,
        "taichi_forward_over_fresh_write_plus_gemm_floor": t["forward_s"] / (fresh + row["pair_gemm_floor_s"]),
        "taichi_forward_over_fresh_write_plus_slot_gemm": t["forward_s"] / (fresh + row["slot_gemm_s"]),
        "slot_gemm_over_bandwidth_floor": row["slot_gemm_s"] / floor,
        "taichi_forward_over_roofline_floor": t["forward_s"] / row["roofline_floor_s"],
        "taichi_forward_peak_over_output": t["forward_peak_over_output"],
        "taichi_forward_backward_peak_over_output": t["forward_backward_peak_over_output"],
    }
    return row


def print_table(results):
    print()
    hdr = (f"{'scale':6s} {'backend':7s} {'fwd s':>8s} {'fwd+bwd s':>10s} {'fwd peak/out':>13s} "
           f"{'f+b peak/out':>13s} {'Mpairs/s fwd':>13s} {'Mpairs/s f+b':>13s}")
    print(hdr)
    print("-" * len(hdr))
    for name, row in results.items():
        for b in ("taichi", "torch"):
            r = row[b]
            print(f"{name:6s} {b:7s} {r['forward_s']:8.3f} {r['forward_backward_s']:10.3f} "
                  f"{r['forward_peak_over_output']:13.2f} {r['forward_backward_peak_over_output']:13.2f} "
                  f"{r['forward_pairs_per_s'] / 1e6:13.1f} {r['forward_backward_pairs_per_s'] / 1e6:13.1f}")
        q = row["ratios"]
        print(f"{name:6s} ratios : fwd speed-up {q['forward_speedup_vs_torch']:.1f}x, fwd+bwd speed-up "
              f"{q['forward_backward_speedup_vs_torch']:.1f}x (target >= 10), fwd / bandwidth floor "
              f"{q['taichi_forward_over_bandwidth_floor']:.1f}x (target <= 5; floor {row['bandwidth_floor_s']:.3f} s "
              f"at {row['copy_bandwidth_Bps'] / 1e9:.1f} GB/s), peak/output fwd "
              f"{q['taichi_forward_peak_over_output']:.2f} f+b {q['taichi_forward_backward_peak_over_output']:.2f} "
              f"(target <= 1.5)")
        print(f"{name:6s} bounds : a fresh output written once {row['fresh_output_write_s']:.3f} s (page faults "
              f"included), one FMA per (pair, channel) at the GEMM rate {row['gemm_flops'] / 1e9:.0f} GFLOP/s "
              f"{row['pair_gemm_floor_s']:.3f} s; fwd / their sum "
              f"{q['taichi_forward_over_fresh_write_plus_gemm_floor']:.1f}x")
        print(f"{name:6s} design : the forward's GEMMs multiply {row['coefficient_slots'] / 1e6:.1f} M coefficient "
              f"slots ({row['pairs'] / row['coefficient_slots']:.0%} of them pairs): {row['slot_gemm_s']:.3f} s at "
              f"that rate = {q['slot_gemm_over_bandwidth_floor']:.1f}x the bandwidth floor on their own; fwd / "
              f"(fresh write + slot GEMM) {q['taichi_forward_over_fresh_write_plus_slot_gemm']:.1f}x")
        ai, ridge = row["arithmetic_intensity_flop_per_byte"], row["ridge_flop_per_byte"]
        print(f"{name:6s} roofline: {ai:.1f} FLOP per output byte against this machine's ridge point "
              f"{ridge:.1f} ({'compute' if ai > ridge else 'bandwidth'}-bound): floor "
              f"{row['roofline_floor_s']:.3f} s, fwd / roofline floor {q['taichi_forward_over_roofline_floor']:.1f}x")


def main(argv=None):
    p = argparse.ArgumentParser(description="Benchmark engine.splat: Taichi vs the torch reference.")
    p.add_argument("--arch", default="cpu", choices=("cpu", "cuda", "auto"))
    p.add_argument("--scale", default="both", choices=("small", "paper", "both"))
    p.add_argument("--repeats", type=int, default=3, help="timed runs of the Taichi backend")
    p.add_argument("--ref-repeats", type=int, default=1, help="timed runs of the torch reference (slow)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    arch = engine.init(args.arch)
    names = ["small", "paper"] if args.scale == "both" else [args.scale]
    results = {n: bench_scale(n, arch, args.repeats, args.ref_repeats, args.seed) for n in names}
    print_table(results)
    meta = {"arch": arch, "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
            "thp_mem_alloc_enable": os.environ.get("THP_MEM_ALLOC_ENABLE"), "torch": torch.__version__, "threads": torch.get_num_threads(),
            "cpu_count": os.cpu_count(), "platform": platform.platform(),
            "loadavg_at_end": os.getloadavg(), "argv": sys.argv[1:] if argv is None else list(argv)}
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "results": results,
                       "provenance": provenance.collect(argv=provenance.tool_command(__file__, argv))}, f, indent=2)
        print(f"\nwrote {args.out}")
    return results


if __name__ == "__main__":
    main()
