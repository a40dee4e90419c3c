"""Offline evaluation: a folder of saved predictions scored against an Occ3D ground-truth split.

Predictions: one npz per sample at ``<pred_dir>/<scene_name>/<sample_token>.npz``
(:mod:`.predictions`). Ground truth and frame order: :mod:`.gt_files`. The
samples scored are those of the split (Occ3D-nuScenes: ``annotations.json``'s
``<split>_split``; Occ3D-Waymo: the ``<root>/<split>`` folder) or of an explicit
``order``, never whatever the prediction folder happens to hold; a ground-truth
sample without a prediction file is an error (nothing is skipped silently).
"""
from __future__ import annotations

import json
from pathlib import Path

from sgetaichi.classes import get_table
from sgetaichi.errors import DatasetError
from .gt_files import grid_of, list_samples, nuscenes_splits, read_sample, sample_poses
from .panoptic_tracking import PanopticTrackingMetrics
from .predictions import load_prediction, prediction_path

DEFAULT_TABLES = {"occ3d_nuscenes": "occ3d_nuscenes", "occ3d_waymo": "occ3d_waymo"}


def available_splits(fmt: str, root) -> list[str]:
    """The split names there are under ``root`` (nuScenes: annotations.json's; Waymo: its folders)."""
    root = Path(root)
    if fmt == "occ3d_waymo":
        return sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    ann = root / "annotations.json"
    if not ann.is_file():
        return []
    try:
        return nuscenes_splits(json.loads(ann.read_text()))
    except (OSError, ValueError) as e:
        raise DatasetError(f"{ann} cannot be read as json: {e}") from e


def evaluate_predictions(fmt: str, root, pred_dir, split=None, protocol="lags", mask="camera", order=None,
                         class_table=None, per_scene=False, hidden=False) -> dict:
    """Stream every ground-truth sample of the split (or ``order``) and its prediction through the metrics.

    ``hidden``: also the hidden-voxel figures (``PanopticTrackingMetrics(hidden=True)``), with the
    ego poses and grid of ``annotations.json`` (occ3d_nuscenes only; meaningful on the synthetic
    world, whose labels are complete behind occluders).

    Returns ``PanopticTrackingMetrics.compute()`` plus ``config`` (the arguments and
    ``unscored_prediction_scenes``: prediction folders outside the selection).
    Raises DatasetError for a missing folder, a split that does not exist (listing
    those there are), for missing or corrupt files (naming them) and, with ``hidden``,
    for a missing or non-finite ego pose (naming annotations.json and the sample).
    """
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise DatasetError(f"prediction folder {pred_dir} does not exist")
    if fmt not in DEFAULT_TABLES:
        raise DatasetError(f"unknown ground-truth format {fmt!r}; known: {sorted(DEFAULT_TABLES)}")
    if split is None and order is None:
        raise DatasetError(f"name the split to score (--split); the splits of {root}: "
                           f"{available_splits(fmt, root)}, or pass an order of scenes")
    table = get_table(class_table or DEFAULT_TABLES[fmt])
    samples = list_samples(fmt, root, split, order)
    if not samples:
        raise DatasetError(f"no ground-truth samples selected (format {fmt}, root {root}, split {split})")
    why = "--hidden (hidden-voxel scoring)"
    poses = sample_poses(fmt, root, samples, why) if hidden else None   # every pose checked before scoring
    grid = grid_of(fmt, root, why) if hidden else None
    metrics = PanopticTrackingMetrics(table.num_classes, table.thing_classes, table.free_class,
                                      table.ignore_index, protocol=protocol, class_names=table.names,
                                      per_scene=per_scene, hidden=hidden, grid=grid)
    for s in samples:
        gt = read_sample(fmt, s, mask)
        path = prediction_path(pred_dir, s.scene, s.token)
        sem, inst = load_prediction(path)
        if sem.shape != gt.semantics.shape:
            raise DatasetError(f"prediction file {path} has shape {sem.shape}, ground truth {gt.semantics.shape}")
        extra = {}
        if hidden:
            if tuple(grid.get("shape", gt.semantics.shape)) != gt.semantics.shape:
                raise DatasetError(f"{why}: the grid {grid} of {root} does not match the ground truth's shape "
                                   f"{gt.semantics.shape} ({s.scene}/{s.token})")
            extra = {"camera_mask": gt.camera, "ego_to_global": poses[(s.scene, s.token)]}
        try:
            metrics.update(s.scene, sem, inst, gt.semantics, gt.instances, gt.valid, **extra)
        except (ValueError, TypeError) as e:
            raise DatasetError(f"sample {s.scene}/{s.token} ({path}): {e}") from e
    results = metrics.compute()
    pred_scenes = sorted(p.name for p in pred_dir.iterdir() if p.is_dir())
    unscored = sorted(set(pred_scenes) - {s.scene for s in samples})
    results["config"] = {"format": fmt, "root": str(root), "split": split, "pred_dir": str(pred_dir),
                         "protocol": protocol, "mask": mask, "class_table": table.name, "hidden": bool(hidden),
                         "unscored_prediction_scenes": unscored}
    return results
