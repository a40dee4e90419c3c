#!/usr/bin/env python
"""Convert an mmdet3d (v1.1 format) Waymo info pickle, as TrackOcc uses, into the sgetaichi info file
that ``sgetaichi.data.Occ3DWaymo`` reads.

    python tools/prepare_waymo.py data/waymo/waymo_infos_train.pkl --data-root data/waymo/kitti_format \
        --occ-root data/waymo/occ3d --split train --out data/waymo/occ3d/waymo_infos_train.json

The layouts expected and written: :mod:`sgetaichi.data.waymo_infos`.
"""
from __future__ import annotations

import argparse

from sgetaichi import cli


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pkl")
    ap.add_argument("--data-root", required=True, help="folder with <split dir>/image_k and <split dir>/velodyne")
    ap.add_argument("--occ-root", required=True, help="folder with <split dir>/<seq>/<frame>_04.npz")
    ap.add_argument("--split", choices=["train", "val", "test"], required=True)
    ap.add_argument("--out", required=True)
    cli.add_debug_flag(ap)
    args = ap.parse_args(argv)
    from sgetaichi.data.waymo_infos import convert_waymo_infos

    n = convert_waymo_infos(args.pkl, args.data_root, args.occ_root, args.split, args.out)
    print(f"wrote {n} frames to {args.out}")
    return 0


if __name__ == "__main__":
    cli.run_main(main)
