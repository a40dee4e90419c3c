"""Time PanopticTrackingMetrics.update() on realistic 200x200x16 frames, both protocols.

Frames: ground classes on the two lowest layers, building blocks and
vegetation, ~30 moving car / pedestrian boxes (a few thousand thing voxels)
with persistent ids, a sparse valid mask (~16 % of voxels, like Occ3D's
mask_camera). Predictions: 5 % of voxels relabelled at random, a few id
switches and a split track. The baseline is the plain way of writing the same
update (np.add.at confusion, one np.unique per id array on the full grid, dict
merges), run on the same frames for the ratio.

    python tools/bench_metrics.py --frames 40 --out bench_metrics.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # no [Taichi] start-up lines (sgetaichi.cli)
os.environ.setdefault("TI_LOG_LEVEL", "warn")

from sgetaichi import provenance  # noqa: E402
from sgetaichi.classes import OCC3D_NUSCENES as T  # noqa: E402
from sgetaichi.metrics import PanopticTrackingMetrics  # noqa: E402

SHAPE = (200, 200, 16)


def make_frames(n: int, seed: int, n_tracks: int = 30, valid_frac: float = 0.16):
    """n frames of (gt_sem, gt_inst, pred_sem, pred_inst, valid), one scene, tracks moving 1 voxel/frame."""
    rng = np.random.default_rng(seed)
    X, Y, Z = SHAPE
    base = np.full(SHAPE, T.free_class, np.uint8)
    ground = rng.choice([T.id_of(c) for c in ("driveable_surface", "sidewalk", "terrain", "other_flat")],
                        size=(X // 10, Y // 10))
    base[:, :, 0] = np.kron(ground, np.ones((10, 10), np.int64))
    base[:, :, 1] = base[:, :, 0]
    for _ in range(25):
        x, y = rng.integers(0, X - 12, 2)
        h = rng.integers(4, 14)
        base[x:x + rng.integers(4, 12), y:y + rng.integers(4, 12), 2:2 + h] = \
            T.id_of("manmade") if rng.random() < 0.6 else T.id_of("vegetation")
    kinds = [(T.id_of("car"), (10, 5, 4)), (T.id_of("pedestrian"), (2, 2, 4)), (T.id_of("truck"), (20, 6, 8))]
    tracks = []
    for k in range(n_tracks):
        cls, size = kinds[0] if k % 3 == 0 else kinds[1] if k % 3 == 1 else kinds[0 if k % 6 else 2]
        tracks.append((k + 1, cls, size, rng.integers(20, X - 40, 2), rng.integers(-1, 2, 2)))
    valid = rng.random(SHAPE) < valid_frac
    frames = []
    for t in range(n):
        gs = base.copy()
        gi = np.zeros(SHAPE, np.uint16)
        for tid, cls, (sx, sy, sz), (x0, y0), (vx, vy) in tracks:
            x, y = x0 + vx * t, y0 + vy * t
            gs[x:x + sx, y:y + sy, 2:2 + sz] = cls
            gi[x:x + sx, y:y + sy, 2:2 + sz] = tid
        ps = gs.copy()
        noise = rng.random(SHAPE) < 0.05
        ps[noise] = rng.integers(0, T.num_classes, int(noise.sum()))
        pi = gi.astype(np.int32) * 3
        if t % (n // 2) >= n // 4:               # identity switch of a few tracks halfway through each scene
            for tid in (1, 2, 3):
                pi[gi == tid] = 1000 + tid
        pi[(gi == 4) & (np.arange(Z) >= 4)] = 2000      # track 4 split in two
        frames.append((gs, gi, ps, pi, valid))
    return frames


def baseline_update(state, scene, ps, pi, gs, gi, valid, C, things):
    """The plain way: np.add.at confusion and np.unique dict merges on the full grid (LaGS protocol)."""
    keep = valid & (gs != 255)
    np.add.at(state["conf"], (gs[keep].astype(np.int64), ps[keep].astype(np.int64)), 1)
    thing = np.isin(gs, things)
    gmask = keep & thing & (gi != 0)
    pmask = keep & (pi != 0) & ~(thing & (gi == 0))
    tables = state.setdefault(scene, ({}, {}, {}))
    for table, ids in ((tables[0], gi[gmask]), (tables[1], pi[pmask]),
                       (tables[2], gi[gmask & pmask].astype(np.int64) << 32 | pi[gmask & pmask])):
        u, c = np.unique(ids, return_counts=True)
        for k, v in zip(u.tolist(), c.tolist()):
            table[k] = table.get(k, 0) + v


def _timed(fn):
    """(wall ms, CPU ms of this process) of one call; CPU time is what a loaded shared machine distorts least."""
    w, c = time.perf_counter(), time.process_time()
    fn()
    return (time.perf_counter() - w) * 1e3, (time.process_time() - c) * 1e3


def time_metric(frames, protocol, repeats):
    times = []
    for _ in range(repeats):
        m = PanopticTrackingMetrics(T.num_classes, T.thing_classes, T.free_class, protocol=protocol)
        for i, (gs, gi, ps, pi, valid) in enumerate(frames):
            times.append(_timed(lambda: m.update(i // (len(frames) // 2), ps, pi, gs, gi, valid)))
        t_compute = _timed(m.compute)[0]
    return np.array(times), t_compute, m.compute()


def time_baseline(frames, repeats):
    times = []
    for _ in range(repeats):
        state = {"conf": np.zeros((T.num_classes,) * 2, np.int64)}
        for i, (gs, gi, ps, pi, valid) in enumerate(frames):
            times.append(_timed(lambda: baseline_update(state, i // (len(frames) // 2), ps, pi, gs, gi, valid,
                                                        T.num_classes, T.thing_classes)))
    return np.array(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=40, help="frames per run (two scenes)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="bench_metrics.json")
    args = p.parse_args(argv)
    if args.frames < 2:
        raise SystemExit("--frames must be >= 2")

    frames = make_frames(args.frames, args.seed)
    gs, gi, _, _, valid = frames[0]
    stats = {"thing_voxels": int(np.isin(gs, T.thing_classes).sum()), "tracks": int(len(np.unique(gi)) - 1),
             "valid_voxels": int(valid.sum()), "voxels": int(valid.size)}
    # warm-up (page faults, numpy first calls)
    time_metric(frames[:2], "lags", 1)
    base = time_baseline(frames, args.repeats)
    rows = []
    for protocol in ("lags", "step"):
        ms, t_compute, r = time_metric(frames, protocol, args.repeats)
        rows.append({"protocol": protocol,
                     "update_wall_ms_median": float(np.median(ms[:, 0])),
                     "update_wall_ms_p95": float(np.percentile(ms[:, 0], 95)),
                     "update_cpu_ms_median": float(np.median(ms[:, 1])),
                     "update_cpu_ms_mean": float(ms[:, 1].mean()),
                     "baseline_wall_ms_median": float(np.median(base[:, 0])),
                     "baseline_cpu_ms_median": float(np.median(base[:, 1])),
                     "speedup_vs_baseline_cpu": float(np.median(base[:, 1]) / np.median(ms[:, 1])),
                     "compute_ms": t_compute,
                     "STQ": r["STQ"], "AQ": r["AQ"], "AQ_1": r["AQ_1"], "mIoU": r["mIoU"]})
    print(f"frame {SHAPE}, {stats['tracks']} tracks, {stats['thing_voxels']} thing voxels, "
          f"{stats['valid_voxels']} valid voxels; {args.frames} frames x {args.repeats} repeats; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'protocol':<8} {'wall ms':>8} {'p95':>6} {'cpu ms':>7} {'baseline cpu':>13} {'ratio':>6} "
          f"{'compute ms':>11}   AQ / AQ_1")
    for row in rows:
        print(f"{row['protocol']:<8} {row['update_wall_ms_median']:8.2f} {row['update_wall_ms_p95']:6.2f} "
              f"{row['update_cpu_ms_median']:7.2f} {row['baseline_cpu_ms_median']:13.2f} "
              f"{row['speedup_vs_baseline_cpu']:6.2f} {row['compute_ms']:11.3f}   {row['AQ']:.3f} / {row['AQ_1']:.3f}")
    print("(medians per frame; ratio = baseline cpu / ours cpu)")
    out = {"shape": SHAPE, "frames": args.frames, "repeats": args.repeats, "seed": args.seed, **stats,
           "load_average": os.getloadavg()[0], "cpu_count": os.cpu_count(),
           "machine": platform.processor() or platform.machine(), "numpy": np.__version__, "rows": rows,
           "provenance": provenance.collect(argv=provenance.tool_command(__file__, argv))}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
