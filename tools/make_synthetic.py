#!/usr/bin/env python
"""Generate the synthetic driving world and write it in the nuScenes or Waymo layout.

    python tools/make_synthetic.py --preset tiny --format nuscenes --out data/synth_nusc --seed 0
    python tools/make_synthetic.py --preset test --format waymo --out /tmp/w --seed 1 --image-size 128 64

Writes ``<out>/synthetic_meta.json`` (preset, seed, timing, disk size) beside the dataset.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def disk_size(root: str) -> int:
    """Bytes of all files under ``root``."""
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(root) for f in fs)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=["test", "tiny", "full"], required=True)
    ap.add_argument("--format", choices=["nuscenes", "waymo"], required=True)
    ap.add_argument("--out", required=True, help="output dataset root (must be empty or absent)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), help="override the camera image size")
    ap.add_argument("--frames", type=int, help="override keyframes per scene")
    ap.add_argument("--num-train", type=int, help="override the number of train scenes")
    ap.add_argument("--num-val", type=int, help="override the number of val scenes")
    ap.add_argument("--voxel-size", type=float, help="override the voxel size (metres)")
    ap.add_argument("--version", default="v1.0-trainval", help="nuScenes version folder name")
    ap.add_argument("--jpeg-quality", type=int, default=92)
    ap.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "auto"], help="Taichi arch for ray casting")
    ap.add_argument("--write-info", action="store_true",
                    help="nuScenes: also write <out>/sgetaichi_infos_{split}.json with the devkit, so that readers "
                         "need no devkit (build_dataset(..., info_file=...))")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    import engine
    from tqdm import tqdm

    from sgetaichi.data.formats import NuScenesWriter, WaymoWriter
    from sgetaichi.data.synthetic import generate, get_preset

    engine.init(args.arch)
    overrides = {k: v for k, v in (("image_size", args.image_size), ("frames", args.frames),
                                   ("num_train", args.num_train), ("num_val", args.num_val),
                                   ("voxel_size", args.voxel_size)) if v is not None}
    preset = get_preset(args.preset, dataset=args.format, **overrides)
    if os.path.isdir(args.out) and os.listdir(args.out):
        raise SystemExit(f"make_synthetic: {args.out} is not empty; choose a new folder")
    writer = NuScenesWriter(args.out, args.version, args.jpeg_quality) if args.format == "nuscenes" \
        else WaymoWriter(args.out, args.jpeg_quality)
    total = (preset.num_train + preset.num_val) * preset.frames
    bar = tqdm(total=total, unit="frame", desc=f"{args.preset}/{args.format}", disable=args.quiet)

    def progress(*_a, **_k):
        bar.update(1)

    t0 = time.time()
    counts: dict = {}
    for split, scene in generate(preset, args.seed, progress=progress):
        writer.add_scene(scene, split)
        counts[split] = counts.get(split, 0) + 1
        bar.set_postfix_str(f"{split} {scene.name}")
    writer.close()
    bar.close()
    if args.write_info and args.format == "nuscenes":
        from prepare_nuscenes import prepare
        prepare(args.out, args.version, os.path.join(args.out, "sgetaichi_infos_{split}.json"), quiet=True)
    meta = {"preset": dataclasses.asdict(preset), "format": args.format, "seed": args.seed,
            "scenes": counts, "frames_per_scene": preset.frames, "seconds": round(time.time() - t0, 2),
            "bytes": disk_size(args.out)}
    with open(os.path.join(args.out, "synthetic_meta.json"), "w") as fh:
        json.dump(meta, fh, indent=1)
    print(f"wrote {sum(counts.values())} scenes {counts} to {args.out} in {meta['seconds']} s, "
          f"{meta['bytes'] / 1e6:.1f} MB")
    return meta


if __name__ == "__main__":
    main()
