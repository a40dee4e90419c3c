#!/usr/bin/env python
"""Build the prepared info file(s) of an Occ3D-nuScenes dataset with the devkit, and the per-voxel
instance ids from the nuScenes boxes where a sample has no instances.npz.

    python tools/prepare_nuscenes.py data/nuscenes --version v1.0-trainval \
        --out data/nuscenes/sgetaichi_infos_{split}.json

Expects ``ROOT/<version>/`` (nuScenes tables), ``ROOT/gts/`` and ``ROOT/annotations.json`` (Occ3D).
Instance files go to ``<instances-root>/gts/<scene>/<token>/instances.npz`` (default ROOT);
ids are 1-based per scene in order of first appearance of the nuScenes instance.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def boxes_of_sample(nusc, sample_token: str, inst_ids: dict) -> list:
    """nuScenes annotations of a sample -> list[Box] of Occ3D thing classes (others are dropped)."""
    from sgetaichi.classes import OCC3D_NUSCENES
    from sgetaichi.data.box_instances import Box
    from sgetaichi.data.categories import occ3d_class_of_category

    out = []
    for ann_tok in nusc.get("sample", sample_token)["anns"]:
        ann = nusc.get("sample_annotation", ann_tok)
        cid = occ3d_class_of_category(ann["category_name"])
        if not OCC3D_NUSCENES.classes[cid].thing:
            continue
        iid = inst_ids.setdefault(ann["instance_token"], len(inst_ids) + 1)
        out.append(Box(iid, cid, ann["translation"], ann["size"], ann["rotation"]))
    return out


def prepare(root: str, version: str, out: str, splits=None, instances_root: str | None = None,
            overwrite: bool = False, quiet: bool = False) -> dict:
    """Write the info files and the missing instance files; returns per-split statistics."""
    from tqdm import tqdm

    from sgetaichi.classes import OCC3D_NUSCENES
    from sgetaichi.data.box_instances import instances_from_boxes
    from sgetaichi.data.frame_info import write_info
    from sgetaichi.data.labels_io import read_occ3d_labels, write_instances
    from sgetaichi.data.occ3d_nuscenes import OCC3D_GRID, frames_from_devkit, load_devkit, read_annotations

    ann = read_annotations(root)
    grid = ann.get("grid") or OCC3D_GRID
    splits = splits or [k[: -len("_split")] for k in ann if k.endswith("_split") and ann[k]]
    if len(splits) > 1 and "{split}" not in out:
        raise SystemExit(f"prepare_nuscenes: --out must contain '{{split}}' to write {len(splits)} splits")
    nusc = load_devkit(root, version)
    inst_root = instances_root or root
    report = {}
    for split in splits:
        frames = frames_from_devkit(nusc, ann[f"{split}_split"], root, inst_root)
        st = {"samples": len(frames), "built": 0, "thing_voxels": 0, "inside": 0, "nearest": 0, "unassigned": 0}
        inst_ids: dict = {}
        scene = None
        for f in tqdm(frames, desc=f"prepare {split}", disable=quiet):
            if f.scene != scene:
                scene, inst_ids = f.scene, {}
            boxes = boxes_of_sample(nusc, f.token, inst_ids)
            path = os.path.join(inst_root, "gts", f.scene, f.token, "instances.npz")
            if f.instances_path is None or overwrite:
                sem = read_occ3d_labels(f.labels_path, tuple(grid["shape"]))["semantics"]
                inst, s = instances_from_boxes(sem, f.ego_to_global, boxes, grid, OCC3D_NUSCENES.thing_classes)
                write_instances(path, inst)
                for k in ("thing_voxels", "inside", "nearest", "unassigned"):
                    st[k] += s[k]
                st["built"] += 1
            f.instances_path = path
        write_info(out.format(split=split), root, frames, dataset="occ3d_nuscenes", split=split,
                   class_table="occ3d_nuscenes", grid=grid)
        report[split] = st
    return report


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root")
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--out", default=None, help="info file path; '{split}' is replaced by the split name "
                    "(default ROOT/sgetaichi_infos_{split}.json)")
    ap.add_argument("--splits", nargs="+", default=None, help="splits of annotations.json (default: all)")
    ap.add_argument("--instances-root", default=None, help="where to write gts/<scene>/<token>/instances.npz")
    ap.add_argument("--overwrite-instances", action="store_true", help="rebuild instances.npz even where it exists")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    out = args.out or os.path.join(args.root, "sgetaichi_infos_{split}.json")
    report = prepare(args.root, args.version, out, args.splits, args.instances_root, args.overwrite_instances,
                     args.quiet)
    print(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
