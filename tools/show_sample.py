#!/usr/bin/env python
"""Write a PNG of one sample: camera images with LiDAR depth, BEVs of GT semantics and instances.

    python tools/show_sample.py --format nuscenes --root data/synth_nusc --split val --index 5 --out sample.png
    python tools/show_sample.py --format waymo --root data/synth_waymo --split train --index 0 --out w.png

Works for any dataset ``sgetaichi.data.build_dataset`` serves (pass --info-file / --version as for it);
the picture is :func:`sgetaichi.data.visualize.dataset_sample_picture`.
"""
from __future__ import annotations

import argparse

from sgetaichi import cli


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--format", choices=["nuscenes", "waymo"], required=True)
    ap.add_argument("--root", required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--index", type=int, default=0, help="frame index in the split (scene order)")
    ap.add_argument("--out", required=True, help="PNG path")
    ap.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=None)
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--info-file", default=None)
    ap.add_argument("--no-legend", action="store_true")
    cli.add_debug_flag(ap)
    args = ap.parse_args(argv)

    from sgetaichi.data import build_dataset
    from sgetaichi.data.visualize import dataset_sample_picture, write_png

    ds = build_dataset(args.format, args.root, args.split, image_size=args.image_size, version=args.version,
                       info_file=args.info_file)
    pic = dataset_sample_picture(ds, args.index, f"{args.format} {args.split}", legend=not args.no_legend)
    write_png(args.out, pic)
    print(f"wrote {args.out} ({pic.shape[1]}x{pic.shape[0]})")
    return 0


if __name__ == "__main__":
    cli.run_main(main)
