"""The issue's reference point for the splat forward: a plain atomic-add scatter, timed beside
``engine.splat`` in one run.

Issue 2 says that "a plain atomic-add scatter reaches about 13x" the forward's
memory-bandwidth floor on this machine. This script measures that baseline rather than
taking it as given: one Taichi thread per Gaussian walks its reach cube, evaluates
e_i(x) and atomically adds a_i e_i(x) f_i into every channel of the voxel (the "sum"
mode, the scatter without normalisation), on the scenes of ``bench_splat.py``. The
engine's binned splat in the same mode runs beside it on the same field; both are
reported against the bandwidth floor measured in the same run, and the scatter's result
is checked against the engine's (it must be the same function).

    python tools/bench_plain_scatter.py --scale paper --repeats 3 --out bench_plain_scatter.json
"""
# No `from __future__ import annotations`: Taichi reads kernel annotations as objects.

import argparse
import json
import os
import sys
import time

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # no [Taichi] start-up lines (sgetaichi.cli)
os.environ.setdefault("TI_LOG_LEVEL", "warn")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see bench_splat.py

import torch  # noqa: E402

import bench_splat  # noqa: E402
import engine  # noqa: E402
from engine._runtime import ti  # noqa: E402  (Taichi, or the fork in use)
from sgetaichi import provenance  # noqa: E402
from engine.demo import random_field  # noqa: E402
from engine.splat import splat  # noqa: E402
from engine.splat._prepare import precision_and_weight, reach_cubes, sym6  # noqa: E402


@ti.kernel
def _scatter(means: ti.types.ndarray(), prec: ti.types.ndarray(), weight: ti.types.ndarray(),
             feats: ti.types.ndarray(), lo: ti.types.ndarray(), hi: ti.types.ndarray(), g: ti.types.ndarray(),
             out: ti.types.ndarray(), occ: ti.types.ndarray()):
    """out[x, y, z, :] += a_i e_i f_i and occ += a_i e_i for every pair; one thread per Gaussian,
    ``+=`` on the shared outputs compiles to atomic adds. g: origin x y z, voxel size."""
    for i in range(means.shape[0]):
        for x in range(lo[i, 0], hi[i, 0] + 1):
            for y in range(lo[i, 1], hi[i, 1] + 1):
                for z in range(lo[i, 2], hi[i, 2] + 1):
                    d0 = g[0] + (x + 0.5) * g[3] - means[i, 0]
                    d1 = g[1] + (y + 0.5) * g[3] - means[i, 1]
                    d2 = g[2] + (z + 0.5) * g[3] - means[i, 2]
                    q = prec[i, 0] * d0 * d0 + prec[i, 1] * d1 * d1 + prec[i, 2] * d2 * d2 + 2.0 * (
                        prec[i, 3] * d0 * d1 + prec[i, 4] * d0 * d2 + prec[i, 5] * d1 * d2)
                    we = weight[i] * ti.exp(-0.5 * q)
                    occ[x, y, z] += we
                    for c in range(feats.shape[1]):
                        out[x, y, z, c] += we * feats[i, c]


def plain_scatter(field, grid):
    """The sum-mode splat as a plain scatter: (features (X, Y, Z, C), occupancy (X, Y, Z))."""
    keep = field.opacities != 0
    means, scales = field.means[keep].contiguous(), field.scales[keep]
    prec, weight = precision_and_weight(scales, field.rotations[keep], field.opacities[keep], "sum")
    lo, hi = reach_cubes(means, scales, grid, 3.0, 1)
    g = torch.tensor([*grid.origin, grid.voxel_size], dtype=field.dtype)
    out = torch.zeros(*grid.shape, field.num_channels, dtype=field.dtype)
    occ = torch.zeros(*grid.shape, dtype=field.dtype)
    _scatter(means, sym6(prec).contiguous(), weight.contiguous(), field.features[keep].contiguous(),
             lo.to(torch.int32).contiguous(), hi.to(torch.int32).contiguous(), g, out, occ)
    return out, occ


def bench(name: str, repeats: int, seed: int) -> dict:
    cfg = bench_splat.SCALES[name]
    grid, k, c = cfg["grid"], cfg["k"], cfg["c"]
    dev = torch.device("cpu")
    field = random_field(grid, k, c, torch.Generator().manual_seed(seed))
    lo, hi = bench_splat.reach(field, grid)
    pairs = int((hi - lo + 1).prod(dim=1).sum())
    out_bytes = bench_splat.output_bytes(grid, c)
    with torch.no_grad():
        f_s, o_s = plain_scatter(field, grid)  # compiles the kernel
        f_e, o_e = splat(field, grid, mode="sum")
        scale = float(f_e.abs().max())
        diff = max(float((f_s - f_e).abs().max()) / scale, float((o_s - o_e).abs().max()) / float(o_e.abs().max()))
        del f_s, o_s, f_e, o_e
        bw = bench_splat.copy_bandwidth(out_bytes, dev)
        t_scatter = bench_splat._median_seconds(lambda: plain_scatter(field, grid), dev, repeats)
        t_engine = bench_splat._median_seconds(lambda: splat(field, grid, mode="sum"), dev, repeats)
    floor = out_bytes / bw
    row = {"K": k, "C": c, "grid_shape": list(grid.shape), "pairs": pairs, "output_bytes": out_bytes,
           "copy_bandwidth_Bps": bw, "bandwidth_floor_s": floor, "max_relative_difference": diff,
           "plain_scatter_s": t_scatter, "engine_sum_forward_s": t_engine,
           "plain_scatter_over_bandwidth_floor": t_scatter / floor,
           "engine_over_bandwidth_floor": t_engine / floor,
           "plain_scatter_over_engine": t_scatter / t_engine}
    print(f"[{name}] K={k} C={c} {pairs} pairs: plain atomic scatter {t_scatter:.3f} s "
          f"({row['plain_scatter_over_bandwidth_floor']:.1f}x the bandwidth floor {floor:.3f} s at "
          f"{bw / 1e9:.1f} GB/s); engine.splat (sum) {t_engine:.3f} s "
          f"({row['engine_over_bandwidth_floor']:.1f}x); scatter / engine {row['plain_scatter_over_engine']:.1f}x; "
          f"max relative difference {diff:.1e}", flush=True)
    if diff > 1e-3:
        raise SystemExit(f"the plain scatter differs from engine.splat by {diff:.1e}: not the same function")
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description="A plain atomic-add scatter beside engine.splat (CPU, sum mode).")
    p.add_argument("--scale", default="paper", choices=("small", "paper", "both"))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    args = p.parse_args(argv)
    engine.init("cpu")
    names = ["small", "paper"] if args.scale == "both" else [args.scale]
    t0 = time.perf_counter()
    results = {n: bench(n, args.repeats, args.seed) for n in names}
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"meta": {"argv": sys.argv[1:] if argv is None else list(argv), "threads": torch.get_num_threads(),
                                "seconds": time.perf_counter() - t0}, "results": results,
                       "provenance": provenance.collect(argv=provenance.tool_command(__file__, argv))}, f, indent=2)
        print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
