"""Benchmark the GaussianState step: the Taichi backend against the torch reference, stage by stage.

K = 8192 slots, M = 2048 new per refresh, the Occ3D-nuScenes grid (200 x 200 x 16 = 640 000
voxels of priority), a 6-camera ring. Times the full ``refresh`` (EMC + eligibility ->
select_survivors -> sample_new -> assemble) and, separately, ``with_decoded`` (the fused
confidence pass), plus each refresh stage on its own with the refresh's inputs, so the
breakdown says where the time goes ("glue" = refresh minus its stages). Prints a table
(milliseconds, median and best of the repeats, torch / taichi ratios) and writes JSON with
``--out``; the issue's target (refresh <= 10 ms median and >= 3x the reference) is checked
and reported, not asserted.

    nice python tools/bench_state.py --repeat 30 --out /tmp/bench_state.json
"""
import argparse
import json
import math
import os
import platform
import statistics
import time

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # no [Taichi] start-up lines (sgetaichi.cli)
os.environ.setdefault("TI_LOG_LEVEL", "warn")

import engine  # noqa: E402
from sgetaichi import provenance  # noqa: E402  (before torch: it sets torch's OpenMP wait policy)
import torch  # noqa: E402
from engine.state import (GaussianState, StateConfig, eligible, propagate, pruning_region,  # noqa: E402
                          sample_new)
from engine.state.selection import select_from_eligible  # noqa: E402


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


def bench_setup(k, m, device, seed):
    """A decoded state of K slots on the Occ3D grid, its priority volume, cameras and ego motion."""
    grid = engine.VoxelGrid.occ3d()
    cfg = StateConfig(num_slots=k, num_new=m)
    g = torch.Generator(device=device).manual_seed(seed)
    # the model's priority: |f|_2 of a lifted feature volume (a random stand-in, about 30 % empty)
    prio = torch.rand(grid.shape, generator=g, device=device) * (torch.rand(grid.shape, generator=g, device=device) > 0.3)
    cams = ring_cameras(6, 800, 320, device)
    state, _ = GaussianState.fresh(prio, grid, g, cfg)
    decoded = (state.ref_positions + 0.2 * torch.randn(k, 3, generator=g, device=device),
               torch.rand(k, generator=g, device=device), torch.randint(0, 17, (k,), generator=g, device=device))
    state = state.with_decoded(*decoded, cams, DYNAMIC)
    # a state several frames old: confidences spread over [0, 1] (nearly all slots eligible)
    state = GaussianState(grid, cfg, state.ref_positions, state.means, state.opacities, state.classes,
                          torch.rand(k, generator=g, device=device), state.age, state.slot_id, state.next_id)
    motion = torch.eye(4, dtype=torch.float64)
    motion[0, 3] = 0.5
    motion[:2, :2] = torch.tensor([[math.cos(0.02), -math.sin(0.02)], [math.sin(0.02), math.cos(0.02)]])
    return grid, cfg, prio, cams, state, decoded, motion


DYNAMIC = [2, 3, 4, 5, 6, 7, 9, 10]  # Occ3D-nuScenes' dynamic classes (the engine itself knows none)


def stage_functions(grid, cfg, prio, cams, state, decoded, motion, device):
    """name -> fn(backend): the refresh's stages on the refresh's own inputs, then the whole steps."""
    k = cfg.num_slots
    box = pruning_region(grid, cfg.margin_xy, cfg.margin_z)
    pos = propagate(state.means, motion)[0]
    elig = eligible(state.rho, state.opacities, pos, box, cfg.tau_rho, cfg.tau_alpha)
    keep = select_from_eligible(elig, state.rho, state.opacities, k - cfg.num_new, cfg.policy,
                                torch.Generator(device=device).manual_seed(1), backend="torch")
    n_new = k - keep.numel()
    voxels = sample_new(prio, n_new, torch.Generator(device=device).manual_seed(2), backend="torch")

    def prune(b):
        if b == "torch":
            p = propagate(state.means, motion)[0]
            el = eligible(state.rho, state.opacities, p, box, cfg.tau_rho, cfg.tau_alpha)
            return select_from_eligible(el, state.rho, state.opacities, k - cfg.num_new, cfg.policy,
                                        torch.Generator(device=device).manual_seed(1), backend=b)
        if device.type == "cpu":  # the fused kernel: EMC, eligibility, ranks, policy, survivors' rows
            return state._prune_fused(motion, torch.Generator(device=device).manual_seed(1), None, box)
        _, _, el = state._emc(motion, box)
        return select_from_eligible(el, state.rho, state.opacities, k - cfg.num_new, cfg.policy,
                                    torch.Generator(device=device).manual_seed(1), backend=b)

    fused = state._prune_fused(motion, torch.Generator(device=device).manual_seed(1), None, box) \
        if device.type == "cpu" else None

    def place(b):
        if b == "taichi" and fused is not None:  # writes the new slots into the packed rows S..
            return state._place_fused(fused[0], fused[1], voxels)
        return GaussianState._assemble(grid, cfg, keep, voxels, pos, state.opacities, state.classes, state.rho,
                                       state.age, state.slot_id, state.next_id, state.dtype, device, b)

    stages = {
        "1 prune: EMC + eligibility + policy (+ survivors' rows)": prune,
        f"2 sample_new ({n_new} of {grid.num_voxels} voxels)":
            lambda b: sample_new(prio, n_new, torch.Generator(device=device).manual_seed(2), backend=b),
        "3 assemble / place the new slots": place,
    }
    whole = {
        "refresh (all of the above + glue)":
            lambda b: state.refresh(motion, prio, torch.Generator(device=device).manual_seed(3), backend=b),
        "with_decoded (fov x6, obs, update, decay)":
            lambda b: state.with_decoded(*decoded, cams, DYNAMIC, backend=b),
    }
    return stages, whole, int(elig.sum()), n_new


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--slots", type=int, default=8192)
    ap.add_argument("--new", type=int, default=2048)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--arch", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    arch = engine.init(args.arch)
    device = torch.device("cuda" if arch == "cuda" else "cpu")
    setup = bench_setup(args.slots, args.new, device, args.seed)
    grid, cfg = setup[0], setup[1]
    stages, whole, n_elig, n_new = stage_functions(*setup, device)
    rows = []
    for kind, steps in (("stage", stages), ("whole", whole)):
        for name, fn in steps.items():
            res = {b: timed(lambda: fn(b), args.repeat) for b in ("taichi", "torch")}
            rows.append({"step": name, "kind": kind, "taichi": res["taichi"], "torch": res["torch"],
                         "ratio_median": res["torch"]["median_ms"] / res["taichi"]["median_ms"],
                         "ratio_best": res["torch"]["best_ms"] / res["taichi"]["best_ms"]})
    refresh = next(r for r in rows if r["step"].startswith("refresh"))
    glue = {b: refresh[b]["median_ms"] - sum(r[b]["median_ms"] for r in rows if r["kind"] == "stage")
            for b in ("taichi", "torch")}
    # on a shared host wall medians of the parts need not add up; process CPU time does, nearly
    glue_cpu = {b: refresh[b]["cpu_median_ms"] - sum(r[b]["cpu_median_ms"] for r in rows if r["kind"] == "stage")
                for b in ("taichi", "torch")}
    stage_rows = [r for r in rows if r["kind"] == "stage"]
    bound = max(stage_rows, key=lambda r: r["taichi"]["cpu_median_ms"])
    target = {"refresh_median_ms_max": 10.0, "ratio_min": 3.0,
              "refresh_median_ms": refresh["taichi"]["median_ms"], "ratio_median": refresh["ratio_median"],
              "met": refresh["taichi"]["median_ms"] <= 10.0 and refresh["ratio_median"] >= 3.0,
              "cpu_ratio_median": refresh["torch"]["cpu_median_ms"] / refresh["taichi"]["cpu_median_ms"],
              "largest_stage": bound["step"],
              "largest_stage_cpu_share": bound["taichi"]["cpu_median_ms"] / refresh["taichi"]["cpu_median_ms"]}

    info = {"K": cfg.num_slots, "M": cfg.num_new, "grid": list(grid.shape), "cameras": 6, "arch": arch,
            "eligible": n_elig, "new_slots": n_new, "repeat": args.repeat, "torch_threads": torch.get_num_threads(),
            "cpu_count": os.cpu_count(), "load_avg": os.getloadavg(), "python": platform.python_version(),
            "torch": torch.__version__}
    print(f"GaussianState step, K={cfg.num_slots}, M={cfg.num_new}, grid {grid.shape}, 6 cameras, arch={arch}, "
          f"{n_elig} eligible, {n_new} new, load {info['load_avg'][0]:.1f} on {info['cpu_count']} cores")
    print(f"{'step':56s} {'taichi wall ms':>18s} {'torch wall ms':>18s} {'torch/taichi':>13s} "
          f"{'cpu ms taichi / torch':>22s}")
    print(f"{'':56s} {'median / best':>18s} {'median / best':>18s} {'median, best':>13s}")
    for r in rows:
        ti_, to = r["taichi"], r["torch"]
        print(f"{r['step']:56s} {ti_['median_ms']:8.2f} / {ti_['best_ms']:7.2f} {to['median_ms']:8.2f} / {to['best_ms']:7.2f}"
              f"  {r['ratio_median']:5.2f}x {r['ratio_best']:5.2f}x {ti_['cpu_median_ms']:9.2f} / {to['cpu_median_ms']:8.2f}")
        if r["kind"] == "stage" and r is stage_rows[-1]:
            print(f"{'4 glue (refresh - stages 1-3; wall, then cpu medians)':56s} {glue['taichi']:8.2f}{'':10s} "
                  f"{glue['torch']:8.2f}{'':23s}{glue_cpu['taichi']:9.2f} / {glue_cpu['torch']:8.2f}")
    print(f"target: refresh <= 10 ms median and >= 3x the reference: {'met' if target['met'] else 'NOT met'} "
          f"({target['refresh_median_ms']:.2f} ms, {target['ratio_median']:.2f}x wall, "
          f"{target['cpu_ratio_median']:.2f}x cpu); largest stage: {target['largest_stage']} "
          f"({100 * target['largest_stage_cpu_share']:.0f} % of the refresh's cpu time)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"config": info, "results": rows, "glue_ms": glue, "glue_cpu_ms": glue_cpu, "target": target,
                       "provenance": provenance.collect(argv=provenance.tool_command(__file__, argv))}, f, indent=2)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
