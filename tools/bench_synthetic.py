"""Time and size of the synthetic world's generation, per preset, and its Taichi kernels against their numpy twins.

    python tools/bench_synthetic.py --presets test tiny --full-frames 1 --json bench_synthetic.json

For "test" and "tiny" every scene is generated (in memory, nothing written); for "full" only
``--full-frames`` keyframes of one scene, and the whole preset is extrapolated from them.
Times are wall-clock (and CPU seconds summed over threads, which a busy machine inflates less).
Sizes: in memory (every array of a FrameRecord) and as compressed npz (labels; images and
LiDAR raw), per frame.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import time

import numpy as np

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # no [Taichi] start-up lines (sgetaichi.cli)
os.environ.setdefault("TI_LOG_LEVEL", "warn")


def _frame_bytes(f) -> tuple[int, int]:
    arrays = [f.semantics, f.instances, f.mask_lidar, f.mask_camera, f.lidar_points, *f.images]
    mem = sum(a.nbytes for a in arrays)
    buf = io.BytesIO()
    np.savez_compressed(buf, semantics=f.semantics, instances=f.instances, mask_lidar=f.mask_lidar,
                        mask_camera=f.mask_camera, lidar=f.lidar_points, **{f"img{i}": im for i, im in enumerate(f.images)})
    return mem, buf.getbuffer().nbytes


def bench_preset(name: str, seed: int, max_frames: int | None):
    from sgetaichi.data.synthetic import build_scene, get_preset, render_frame

    p = get_preset(name)
    scenes = p.num_train + p.num_val
    t_build, t_frames, cpu_frames, mems, npzs, n = 0.0, 0.0, 0.0, [], [], 0
    for si in range(scenes if max_frames is None else 1):
        t0 = time.perf_counter()
        sc = build_scene(p, si, seed)
        t_build += time.perf_counter() - t0
        for k in range(p.frames if max_frames is None else min(max_frames, p.frames)):
            t0, c0 = time.perf_counter(), time.process_time()
            f = render_frame(p, sc, k, seed, si)
            t_frames += time.perf_counter() - t0
            cpu_frames += time.process_time() - c0
            m, z = _frame_bytes(f)
            mems.append(m)
            npzs.append(z)
            n += 1
        done_scenes = si + 1
    per_frame = t_frames / n
    total = scenes * (t_build / done_scenes) + scenes * p.frames * per_frame
    return {"preset": name, "scenes": scenes, "frames_per_scene": p.frames, "image_size": list(p.image_size),
            "grid_shape": list(p.grid_shape), "frames_timed": n, "build_s_per_scene": t_build / done_scenes,
            "frame_s": per_frame, "frame_cpu_s": cpu_frames / n, "total_s": total, "extrapolated": max_frames is not None,
            "mem_mb_per_frame": float(np.mean(mems)) / 1e6, "npz_mb_per_frame": float(np.mean(npzs)) / 1e6}


def bench_kernels(seed: int):
    """Taichi kernels vs their numpy references on one "test" frame."""
    from sgetaichi.data.synthetic import build_scene, cast_rays, frame_world, get_preset, observe, thing_kinds, voxelize
    from sgetaichi.data.synthetic.raycast import _cast_rays_reference
    from sgetaichi.data.synthetic.voxelize import _observe_reference, _voxelize_reference

    p = get_preset("test")
    fw = frame_world(build_scene(p, 0, seed), 0.0, 130.0)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.array([0.9, 0.0, 1.8])
    th = thing_kinds(p.class_table)
    occ = voxelize(fw, p.grid_range, p.voxel_size, th)[1] >= 0
    rows = []
    for name, fast, ref in (
        ("cast_rays 20k rays", lambda: cast_rays(fw, o, d), lambda: _cast_rays_reference(fw, o, d)),
        ("voxelize 40x40x8", lambda: voxelize(fw, p.grid_range, p.voxel_size, th),
         lambda: _voxelize_reference(fw, p.grid_range, p.voxel_size, th)),
        ("observe 2k rays", lambda: observe(occ, o, d[:2000], 1e6, p.grid_range, p.voxel_size),
         lambda: _observe_reference(occ, o, d[:2000], 1e6, p.grid_range, p.voxel_size)),
    ):
        fast()
        t0 = time.perf_counter()
        fast()
        tf = time.perf_counter() - t0
        t0 = time.perf_counter()
        ref()
        tr = time.perf_counter() - t0
        rows.append({"op": name, "taichi_s": tf, "numpy_s": tr, "speedup": tr / tf})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["test", "tiny"])
    ap.add_argument("--full-frames", type=int, default=1, help="keyframes of 'full' to time (0: skip full)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="bench_synthetic.json")
    a = ap.parse_args(argv)
    import engine

    engine.init("cpu")
    out = {"kernels": bench_kernels(a.seed), "presets": []}
    for r in out["kernels"]:
        print(f"{r['op']:<22} taichi {r['taichi_s']:.4f} s   numpy {r['numpy_s']:.4f} s   x{r['speedup']:.1f}")
    names = list(a.presets) + (["full"] if a.full_frames > 0 else [])
    for name in names:
        r = bench_preset(name, a.seed, a.full_frames if name == "full" else None)
        out["presets"].append(r)
        print(f"{name:<5} {r['scenes']} scenes x {r['frames_per_scene']} frames  build {r['build_s_per_scene']:.1f} s/scene  "
              f"frame {r['frame_s']:.2f} s ({r['frame_cpu_s']:.2f} CPU-s)  total {r['total_s'] / 60:.1f} min{' (extrapolated)' if r['extrapolated'] else ''}  "
              f"mem {r['mem_mb_per_frame']:.2f} MB/frame  npz {r['npz_mb_per_frame']:.2f} MB/frame")
    from sgetaichi import provenance

    out["provenance"] = provenance.collect(argv=provenance.tool_command(__file__, argv))
    with open(a.json, "w") as fh:
        json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
