"""Benchmark depth rendering: tiled Taichi kernels against the brute-force torch reference.

A nuScenes-like ring of 6 cameras around the ego origin (x forward, y left, z up),
K Gaussians in front of the rig (scales log-uniform in [0.1, 1.5] m, random
rotations, opacities U(0, 1)), rendered at 800 x 320 and at a quarter of that
(200 x 80, the depth-loss resolution). Forward and forward+backward (loss = sum of
depth and alpha, gradients for means, scales, rotations, opacities) are timed for
both backends in the same run; prints a table and writes JSON.

The brute-force reference costs O(K H W); by default it runs only at the quarter
resolution (``--ref-full`` adds it at full resolution: many minutes on 2 cores).
OpenMP's wait policy is set to PASSIVE for both backends (see below).

    python tools/bench_raster.py --out bench_raster.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # no [Taichi] start-up lines (sgetaichi.cli)
os.environ.setdefault("TI_LOG_LEVEL", "warn")
# torch's OpenMP workers spin-wait after each op and take the cores from the Taichi threads that
# run next; on 2 cores this alone made quarter-res forward+backward 2-6x slower and noisy. Must be
# set before torch loads; --omp-active keeps the default policy.
if "--omp-active" not in sys.argv:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

import engine  # noqa: E402
from sgetaichi import provenance  # noqa: E402
from engine import Cameras, GaussianField  # noqa: E402
from engine.geometry import random_rotations  # noqa: E402
from engine.raster import bin_gaussians, project_gaussians  # noqa: E402

# nuScenes camera yaws (degrees, ego frame): FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT
_YAWS = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)


def make_rig(width: int = 800, height: int = 320, dtype=torch.float32) -> Cameras:
    """Six cameras 1 m from the origin at 1.6 m height looking outwards; the back one wider."""
    ks, w2cs = [], []
    for i, yaw in enumerate(math.radians(y) for y in _YAWS):
        f = (0.5 if i == 3 else 0.7) * width  # ~71 deg horizontal FoV, ~90 deg at the back
        ks.append(torch.tensor([[f, 0, 0.505 * width], [0, f, 0.47 * height], [0, 0, 1]], dtype=torch.float64))
        fwd = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0], dtype=torch.float64)
        right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0], dtype=torch.float64)
        down = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
        cam_to_ego = torch.stack([right, down, fwd], dim=1)
        pos = fwd * 1.0 + torch.tensor([0.0, 0.0, 1.6], dtype=torch.float64)
        w2c = torch.eye(4, dtype=torch.float64)
        w2c[:3, :3] = cam_to_ego.T
        w2c[:3, 3] = -cam_to_ego.T @ pos
        w2cs.append(w2c)
    return Cameras(torch.stack(ks).to(dtype), torch.stack(w2cs).to(dtype), width, height)


def make_field(k: int, generator: torch.Generator, dtype=torch.float32) -> GaussianField:
    """K Gaussians on a ring 3-40 m around the ego origin, heights -1..4 m."""
    r = 3.0 + 37.0 * torch.rand(k, generator=generator, dtype=torch.float64)
    theta = 2 * math.pi * torch.rand(k, generator=generator, dtype=torch.float64)
    z = -1.0 + 5.0 * torch.rand(k, generator=generator, dtype=torch.float64)
    means = torch.stack([r * torch.cos(theta), r * torch.sin(theta), z], dim=1)
    scales = torch.exp(math.log(0.1) + (math.log(1.5) - math.log(0.1)) * torch.rand(k, 3, generator=generator,
                                                                                     dtype=torch.float64))
    rots = random_rotations(k, generator, torch.float64)
    opac = torch.rand(k, generator=generator, dtype=torch.float64)
    return GaussianField(*(t.to(dtype) for t in (means, scales, rots, opac)))


def _params(field: GaussianField):
    return [t.detach().clone().requires_grad_() for t in (field.means, field.scales, field.rotations, field.opacities)]


def _time(fn, repeat: int):
    """Median wall time and median process CPU time (s): the CPU is shared, so both are kept."""
    walls, cpus = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def bench_one(field, cams, backend: str, repeat: int):
    params = _params(field)

    def fwd():
        with torch.no_grad():
            return GaussianField(*params).render_depth(cams, backend=backend)

    def fwd_bwd():
        d, a = GaussianField(*params).render_depth(cams, backend=backend)
        (d.sum() + a.sum()).backward()

    fwd()  # compile / warm caches
    out = fwd()
    f_wall, f_cpu = _time(fwd, repeat)
    fb_wall, fb_cpu = _time(fwd_bwd, repeat)
    return {"forward_s": f_wall, "forward_backward_s": fb_wall, "forward_cpu_s": f_cpu,
            "forward_backward_cpu_s": fb_cpu}, out


def scene_stats(field, cams):
    proj = project_gaussians(field.means, field.scales, field.rotations, cams.intrinsics, cams.world_to_cam,
                             cams.width, cams.height, 0.01, 1e10)
    opac = field.opacities.expand(len(cams), -1)
    bins = bin_gaussians(proj.means2d, proj.variances, proj.depths, opac, proj.valid, cams.width, cams.height)
    per_tile = bins.offsets[1:] - bins.offsets[:-1]
    return {"pairs": int(bins.ids.numel()), "mean_per_tile": float(per_tile.float().mean()),
            "max_per_tile": int(per_tile.max())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--k", type=int, default=8192, help="number of Gaussians")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per Taichi measurement (median)")
    ap.add_argument("--ref-repeat", type=int, default=1, help="timed runs per reference measurement")
    ap.add_argument("--ref-full", action="store_true", help="also run the reference at full resolution (slow)")
    ap.add_argument("--arch", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--omp-active", action="store_true", help="keep OpenMP's default (spinning) wait policy")
    ap.add_argument("--out", default="bench_raster.json", help="JSON output path")
    args = ap.parse_args(argv)

    engine.init(args.arch)
    device = torch.device("cuda" if args.arch == "cuda" else "cpu")
    gen = torch.Generator().manual_seed(args.seed)
    field = make_field(args.k, gen)
    field = GaussianField(*(t.to(device) for t in (field.means, field.scales, field.rotations, field.opacities)))
    full = make_rig().to(device=device)
    rows = []
    for name, cams in (("800x320", full), ("200x80", full.scaled(0.25))):
        row = {"resolution": name, "cameras": len(cams), "K": args.k, **scene_stats(field, cams)}
        tai, (d_t, a_t) = bench_one(field, cams, "taichi", args.repeat)
        row["taichi"] = tai
        if name == "200x80" or args.ref_full:
            ref, (d_r, a_r) = bench_one(field, cams, "torch", args.ref_repeat)
            row["torch"] = ref
            row["ratio_forward"] = ref["forward_s"] / tai["forward_s"]
            row["ratio_forward_backward"] = ref["forward_backward_s"] / tai["forward_backward_s"]
            row["ratio_forward_cpu"] = ref["forward_cpu_s"] / tai["forward_cpu_s"]
            row["ratio_forward_backward_cpu"] = ref["forward_backward_cpu_s"] / tai["forward_backward_cpu_s"]
            row["max_abs_diff_depth_m"] = float((d_t - d_r).abs().max())
            row["max_abs_diff_alpha"] = float((a_t - a_r).abs().max())
        rows.append(row)

    print(f"\nrender_depth, K={args.k}, 6 cameras, float32, {args.arch}, torch threads {torch.get_num_threads()}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'default')}; "
          "wall seconds (median), ratios = torch / taichi (CPU-time ratios in the JSON)")
    print(f"{'res':>8} {'pairs':>8} {'per tile':>8} | {'taichi fwd':>10} {'fwd+bwd':>9} | "
          f"{'torch fwd':>9} {'fwd+bwd':>9} | {'x fwd':>7} {'x f+b':>7} | {'max|dD|':>8}")
    for r in rows:
        t, ref = r["taichi"], r.get("torch")
        tail = (f"{ref['forward_s']:9.3f} {ref['forward_backward_s']:9.3f} | {r['ratio_forward']:7.1f} "
                f"{r['ratio_forward_backward']:7.1f} | {r['max_abs_diff_depth_m']:8.1e}") if ref else \
            f"{'-':>9} {'-':>9} | {'-':>7} {'-':>7} | {'-':>8}"
        print(f"{r['resolution']:>8} {r['pairs']:8d} {r['mean_per_tile']:8.1f} | {t['forward_s']:10.4f} "
              f"{t['forward_backward_s']:9.4f} | {tail}")
    result = {"benchmark": "render_depth", "arch": args.arch, "dtype": "float32", "seed": args.seed,
              "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
              "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),
              "platform": platform.platform(), "rows": rows,
              "provenance": provenance.collect(argv=provenance.tool_command(__file__, argv))}
    with open(args.out, "w") as fh:
        json.dump(result, fh, indent=2)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
