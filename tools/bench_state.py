"""Benchmark one GaussianState refresh: the Taichi backend against the torch reference, step by step.

K = 8192 slots, M = 2048 new per refresh, the Occ3D-nuScenes grid (200 x 200 x 16) as the
priority volume, a 6-camera ring. Prints a table (milliseconds, median and best of the
repeats, torch / taichi ratios) and writes JSON with ``--out``.

    python tools/bench_state.py --repeat 20 --out /tmp/bench_state.json
"""
import argparse
import json
import math
import os
import platform
import statistics
import sys
import time

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

import engine  # noqa: E402
from engine.state import (GaussianState, StateConfig, confidence_step, propagate, sample_new,  # noqa: E402
                          select_survivors)


def ring_cameras(n, width, height, device):
    """n pinhole cameras at the ego origin facing outwards around z (nuScenes-like, 70 deg fov)."""
    f = width / 2 / math.tan(math.radians(35))
    intr = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=torch.float64).repeat(n, 1, 1)
    w2c = []
    for c in range(n):
        a = 2 * math.pi * c / n
        t = torch.eye(4, dtype=torch.float64)
        t[:3, :3] = torch.tensor([[math.sin(a), -math.cos(a), 0], [0, 0, -1], [math.cos(a), math.sin(a), 0]],
                                 dtype=torch.float64)
        t[2, 3] = -1.5  # cameras 1.5 m above the ego origin
        w2c.append(t)
    return engine.Cameras(intr, torch.stack(w2c), width, height).to(torch.float32, device)


def timed(fn, repeat):
    fn()  # warm-up: compiles (or loads from the offline cache) the kernels
    times, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    # wall time suffers when other processes share the cores; process CPU time (all threads,
    # spin-waits included) much less so, and is reported beside it
    return {"median_ms": statistics.median(times), "best_ms": min(times), "cpu_best_ms": min(cpu),
            "cpu_median_ms": statistics.median(cpu)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--slots", type=int, default=8192)
    ap.add_argument("--new", type=int, default=2048)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--arch", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    arch = engine.init(args.arch)
    device = torch.device("cuda" if arch == "cuda" else "cpu")
    grid = engine.VoxelGrid.occ3d()
    cfg = StateConfig(num_slots=args.slots, num_new=args.new)
    g = torch.Generator(device=device).manual_seed(args.seed)
    k = cfg.num_slots
    # the model's priority: |f|_2 of a lifted feature volume (a random stand-in, about 30 % empty)
    prio = torch.rand(grid.shape, generator=g, device=device) * (torch.rand(grid.shape, generator=g, device=device) > 0.3)
    cams = ring_cameras(6, 800, 320, device)
    state, _ = GaussianState.fresh(prio, grid, g, cfg)
    state = state.with_decoded(state.ref_positions + 0.2 * torch.randn(k, 3, generator=g, device=device),
                               torch.rand(k, generator=g, device=device),
                               torch.randint(0, 17, (k,), generator=g, device=device))
    state = GaussianState(grid, cfg, state.ref_positions, state.means, state.opacities, state.classes,
                          torch.rand(k, generator=g, device=device), state.age, state.slot_id, state.next_id)
    motion = torch.eye(4, dtype=torch.float64)
    motion[0, 3] = 0.5
    motion[:2, :2] = torch.tensor([[math.cos(0.02), -math.sin(0.02)], [math.sin(0.02), math.cos(0.02)]])
    dyn = [2, 3, 4, 5, 6, 7, 9, 10]
    means = propagate(state.means, motion)[0]
    _, _, _, elig = confidence_step(state.rho, state.opacities, means, state.classes, cams, dyn, grid, backend="torch")

    steps = {
        "propagate (torch, both)": lambda b: (propagate(state.ref_positions, motion), propagate(state.means, motion)),
        "confidence_step (fov x6, obs, update, decay, eligible)":
            lambda b: confidence_step(state.rho, state.opacities, means, state.classes, cams, dyn, grid, backend=b),
        "select_survivors (multinomial, budget K-M)":
            lambda b: select_survivors(state.rho, state.opacities, means, grid, k - cfg.num_new, "multinomial",
                                       torch.Generator(device=device).manual_seed(1), backend=b),
        "sample_new (M of 640000 voxels)":
            lambda b: sample_new(prio, cfg.num_new, torch.Generator(device=device).manual_seed(2), backend=b),
        "refresh (all of the above + assemble)":
            lambda b: state.refresh(motion, cams, prio, torch.Generator(device=device).manual_seed(3),
                                    dynamic_classes=dyn, backend=b),
    }
    rows = []
    for name, fn in steps.items():
        res = {b: timed(lambda: fn(b), args.repeat) for b in ("taichi", "torch")}
        rows.append({"step": name, "taichi": res["taichi"], "torch": res["torch"],
                     "ratio_median": res["torch"]["median_ms"] / res["taichi"]["median_ms"],
                     "ratio_best": res["torch"]["best_ms"] / res["taichi"]["best_ms"]})

    info = {"K": k, "M": cfg.num_new, "grid": list(grid.shape), "cameras": 6, "arch": arch,
            "eligible": int(elig.sum()), "repeat": args.repeat, "torch_threads": torch.get_num_threads(),
            "cpu_count": os.cpu_count(), "load_avg": os.getloadavg(), "python": platform.python_version(),
            "torch": torch.__version__}
    print(f"GaussianState refresh, K={k}, M={cfg.num_new}, grid {grid.shape}, 6 cameras, arch={arch}, "
          f"{info['eligible']} eligible, load {info['load_avg'][0]:.1f} on {info['cpu_count']} cores")
    print(f"{'step':56s} {'taichi wall ms':>18s} {'torch wall ms':>18s} {'torch/taichi':>13s} "
          f"{'cpu ms taichi / torch':>22s}")
    print(f"{'':56s} {'median / best':>18s} {'median / best':>18s} {'median, best':>13s}")
    for r in rows:
        ti_, to = r["taichi"], r["torch"]
        print(f"{r['step']:56s} {ti_['median_ms']:8.2f} / {ti_['best_ms']:7.2f} {to['median_ms']:8.2f} / {to['best_ms']:7.2f}"
              f"  {r['ratio_median']:5.2f}x {r['ratio_best']:5.2f}x {ti_['cpu_median_ms']:9.2f} / {to['cpu_median_ms']:8.2f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"config": info, "results": rows}, f, indent=2)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
