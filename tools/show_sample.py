#!/usr/bin/env python
"""Write a PNG of one sample: camera images with LiDAR depth, BEVs of GT semantics and instances.

    python tools/show_sample.py --format nuscenes --root data/synth_nusc --split val --index 5 --out sample.png
    python tools/show_sample.py --format waymo --root data/synth_waymo --split train --index 0 --out w.png

Works for any dataset ``sgetaichi.data.build_dataset`` serves (pass --info-file / --version as for it).
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main(argv=None) -> str:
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
    args = ap.parse_args(argv)

    import cv2
    import numpy as np

    from sgetaichi.data import build_dataset
    from sgetaichi.data.visualize import class_legend, sample_picture

    ds = build_dataset(args.format, args.root, args.split, image_size=args.image_size, version=args.version,
                       info_file=args.info_file)
    item = ds[args.index]
    item["cam_names"] = ds.frames[args.index].cam_names
    title = f"{args.format} {args.split}[{args.index}]  {item['scene']} frame {item['frame_index']}  " \
            f"token {item['sample_token'][:8]}"
    pic = sample_picture(item, ds.table, title)
    if not args.no_legend:
        pic = np.concatenate([pic, class_legend(ds.table, pic.shape[1])], 0)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    if not cv2.imwrite(args.out, cv2.cvtColor(pic, cv2.COLOR_RGB2BGR)):
        raise SystemExit(f"show_sample: could not write {args.out}")
    print(f"wrote {args.out} ({pic.shape[1]}x{pic.shape[0]})")
    return args.out


if __name__ == "__main__":
    main()
