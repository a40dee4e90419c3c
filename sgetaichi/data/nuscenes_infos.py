"""Prepared info files of an Occ3D-nuScenes dataset, and per-voxel instance ids built from its boxes.

What ``tools/prepare_nuscenes.py`` does. Reads ``ROOT/<version>/`` (nuScenes
tables, through the devkit), ``ROOT/gts/`` and ``ROOT/annotations.json``
(Occ3D); writes one info file per split (then no devkit is needed:
``build_dataset(..., info_file=...)``) and, where a sample has no
``instances.npz``, builds ``<instances_root>/gts/<scene>/<token>/instances.npz``
from the boxes (:mod:`.box_instances`; ids 1-based per scene in order of first
appearance of the nuScenes instance).

Boxes that miss their voxels: a thing voxel inside no box of its sample is
assigned to the nearest box of its class. A few such voxels are normal (voxels
straddle box faces); many mean boxes and labels disagree (wrong frame, shifted
boxes), and the ids would be guesses. Each split's fraction outside every box is
reported, warned about when non-zero, and is an error above
``max_outside_fraction`` (checked as soon as a split has ``MIN_VOXELS_TO_JUDGE``
thing voxels, so that a bad dataset stops early).
"""
from __future__ import annotations

import os
import sys

from .errors import DatasetError

DEFAULT_MAX_OUTSIDE_FRACTION = 0.5
MIN_VOXELS_TO_JUDGE = 2000


def boxes_of_sample(nusc, sample_token: str, inst_ids: dict) -> list:
    """nuScenes annotations of a sample -> list[Box] of Occ3D thing classes (others are dropped).

    ``inst_ids`` maps nuScenes instance tokens to per-scene ids and grows as new ones appear.
    """
    from sgetaichi.classes import OCC3D_NUSCENES
    from .box_instances import Box
    from .categories import occ3d_class_of_category

    out = []
    for ann_tok in nusc.get("sample", sample_token)["anns"]:
        ann = nusc.get("sample_annotation", ann_tok)
        cid = occ3d_class_of_category(ann["category_name"])
        if not OCC3D_NUSCENES.classes[cid].thing:
            continue
        iid = inst_ids.setdefault(ann["instance_token"], len(inst_ids) + 1)
        out.append(Box(iid, cid, ann["translation"], ann["size"], ann["rotation"]))
    return out


def outside_fraction(stats: dict) -> float:
    """Fraction of the thing voxels that lie in no box (assigned by nearest box, or not at all)."""
    n = stats["thing_voxels"]
    return (stats["nearest"] + stats["unassigned"]) / n if n else 0.0


def _check_outside(split: str, st: dict, limit: float, final: bool) -> None:
    frac = outside_fraction(st)
    if frac > limit and (final or st["thing_voxels"] >= MIN_VOXELS_TO_JUDGE):
        raise DatasetError(
            f"split {split}: {st['nearest'] + st['unassigned']} of {st['thing_voxels']} thing voxels "
            f"({100 * frac:.1f}%) of the {st['built']} samples built so far lie in no box of their sample, "
            f"above the limit of {100 * limit:.0f}%: the boxes do not match the labels (wrong frame or shifted "
            f"boxes?). The instances.npz written for them are guesses; after fixing, rebuild them with "
            f"--overwrite-instances, or accept them with --max-outside-fraction 1")


def prepare_nuscenes(root: str, version: str, out: str, splits=None, instances_root: str | None = None,
                     overwrite: bool = False, quiet: bool = False,
                     max_outside_fraction: float = DEFAULT_MAX_OUTSIDE_FRACTION) -> dict:
    """Write the info files (``out`` with ``{split}`` replaced) and the missing instance files.

    Returns per-split statistics: samples, built (instance files written), thing_voxels,
    inside / nearest / unassigned (how their ids were found) and outside_fraction.
    Raises DatasetError when a split's thing voxels outside every box exceed
    ``max_outside_fraction`` (see the module docstring).
    """
    from tqdm import tqdm

    from sgetaichi.classes import OCC3D_NUSCENES
    from .box_instances import instances_from_boxes
    from .frame_info import write_info
    from .labels_io import read_occ3d_labels, write_instances
    from .occ3d_nuscenes import OCC3D_GRID, frames_from_devkit, load_devkit, read_annotations

    if not 0.0 <= float(max_outside_fraction) <= 1.0:
        raise DatasetError(f"max_outside_fraction must be in [0, 1], got {max_outside_fraction}")
    ann = read_annotations(root)
    grid = ann.get("grid") or OCC3D_GRID
    have = [k[: -len("_split")] for k in ann if k.endswith("_split")]
    splits = splits or [s for s in have if ann[f"{s}_split"]]
    unknown = [s for s in splits if s not in have]
    if unknown:
        raise DatasetError(f"{os.path.join(root, 'annotations.json')} has no split(s) {unknown}; its splits: "
                           f"{sorted(have)}")
    if len(splits) > 1 and "{split}" not in out:
        raise DatasetError(f"the info file path {out} must contain '{{split}}' to write {len(splits)} splits")
    nusc = load_devkit(root, version)
    inst_root = instances_root or root
    report = {}
    for split in splits:
        frames = frames_from_devkit(nusc, ann[f"{split}_split"], root, inst_root)
        st = {"samples": len(frames), "built": 0, "thing_voxels": 0, "inside": 0, "nearest": 0, "unassigned": 0}
        inst_ids: dict = {}
        scene = None
        judged = False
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
                if not judged and st["thing_voxels"] >= MIN_VOXELS_TO_JUDGE:
                    _check_outside(split, st, max_outside_fraction, final=False)
                    judged = True
            f.instances_path = path
        _check_outside(split, st, max_outside_fraction, final=True)
        st["outside_fraction"] = outside_fraction(st)
        if st["outside_fraction"] > 0:
            print(f"warning: split {split}: {st['nearest'] + st['unassigned']} of {st['thing_voxels']} thing "
                  f"voxels ({100 * st['outside_fraction']:.1f}%) lie in no box of their sample "
                  f"({st['nearest']} given the nearest box of their class, {st['unassigned']} no instance)",
                  file=sys.stderr)
        write_info(out.format(split=split), root, frames, dataset="occ3d_nuscenes", split=split,
                   class_table="occ3d_nuscenes", grid=grid)
        report[split] = st
    return report
