#!/usr/bin/env python
"""Build the prepared info file(s) of an Occ3D-nuScenes dataset with the devkit, and the per-voxel
instance ids from the nuScenes boxes where a sample has no instances.npz.

    python tools/prepare_nuscenes.py data/nuscenes --version v1.0-trainval \
        --out data/nuscenes/sgetaichi_infos_{split}.json

Expects ``ROOT/<version>/`` (nuScenes tables), ``ROOT/gts/`` and ``ROOT/annotations.json`` (Occ3D).
Instance files go to ``<instances-root>/gts/<scene>/<token>/instances.npz`` (default ROOT);
ids are 1-based per scene in order of first appearance of the nuScenes instance. Thing voxels
that lie in no box are warned about, and above ``--max-outside-fraction`` of a split (default
0.5) they are an error: the boxes do not match the labels. See :mod:`sgetaichi.data.nuscenes_infos`.
"""
from __future__ import annotations

import argparse
import json
import os

from sgetaichi import cli


def main(argv=None) -> int:
    from sgetaichi.data.nuscenes_infos import DEFAULT_MAX_OUTSIDE_FRACTION

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root")
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--out", default=None, help="info file path; '{split}' is replaced by the split name "
                    "(default ROOT/sgetaichi_infos_{split}.json)")
    ap.add_argument("--splits", nargs="+", default=None, help="splits of annotations.json (default: all)")
    ap.add_argument("--instances-root", default=None, help="where to write gts/<scene>/<token>/instances.npz")
    ap.add_argument("--overwrite-instances", action="store_true", help="rebuild instances.npz even where it exists")
    ap.add_argument("--max-outside-fraction", type=float, default=DEFAULT_MAX_OUTSIDE_FRACTION,
                    help="fail when more than this fraction of a split's thing voxels lie in no box "
                         f"(default {DEFAULT_MAX_OUTSIDE_FRACTION}; 1 accepts any)")
    ap.add_argument("--quiet", action="store_true")
    cli.add_debug_flag(ap)
    args = ap.parse_args(argv)
    from sgetaichi.data.nuscenes_infos import prepare_nuscenes

    out = args.out or os.path.join(args.root, "sgetaichi_infos_{split}.json")
    report = prepare_nuscenes(args.root, args.version, out, args.splits, args.instances_root,
                              args.overwrite_instances, args.quiet, args.max_outside_fraction)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    cli.run_main(main)
