#!/usr/bin/env python
"""Generate the synthetic driving world and write it in the nuScenes or Waymo layout.

    python tools/make_synthetic.py --preset tiny --format nuscenes --out data/synth_nusc --seed 0
    python tools/make_synthetic.py --preset test --format waymo --out /tmp/w --seed 1 --image-size 128 64

Writes ``<out>/synthetic_meta.json`` (preset, seed, timing, disk size) beside the dataset
(:func:`sgetaichi.data.synthetic.dataset_writer.write_synthetic_dataset`).
"""
from __future__ import annotations

import argparse

from sgetaichi import cli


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
    ap.add_argument("--traffic", type=float, help="override the moving-object density (1 = the preset's town traffic)")
    ap.add_argument("--block-size", type=float, help="override the metres between parallel roads (smaller: more "
                                                      "streets, so more objects, in view)")
    ap.add_argument("--version", default="v1.0-trainval", help="nuScenes version folder name")
    ap.add_argument("--jpeg-quality", type=int, default=92)
    ap.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "auto"], help="Taichi arch for ray casting")
    ap.add_argument("--write-info", action="store_true",
                    help="nuScenes: also write <out>/sgetaichi_infos_{split}.json with the devkit, so that readers "
                         "need no devkit (build_dataset(..., info_file=...))")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    cli.add_debug_flag(ap)
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    import engine

    from sgetaichi.data.synthetic.dataset_writer import write_synthetic_dataset

    engine.init(args.arch)
    overrides = {k: v for k, v in (("image_size", args.image_size), ("frames", args.frames),
                                   ("num_train", args.num_train), ("num_val", args.num_val),
                                   ("voxel_size", args.voxel_size), ("traffic", args.traffic),
                                   ("block_size", args.block_size)) if v is not None}
    meta = write_synthetic_dataset(args.preset, args.format, args.out, args.seed, overrides, args.version,
                                   args.jpeg_quality, args.write_info, args.quiet)
    print(f"wrote {sum(meta['scenes'].values())} scenes {meta['scenes']} to {args.out} in {meta['seconds']} s, "
          f"{meta['bytes'] / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    cli.run_main(main)
