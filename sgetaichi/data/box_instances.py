"""Per-voxel instance ids from 3D boxes (for datasets such as Occ3D-nuScenes that ship none).

Rule, for every voxel of a thing class (voxel centres, ego frame -> global):

1. inside one or more boxes: the box whose centre is nearest, preferring boxes
   of the voxel's own class when any of the containing boxes has it;
2. inside none: the nearest box of the voxel's class (distance from the voxel
   centre to the box, 0 inside);
3. no box of its class in the frame: 0 (no instance), counted in ``stats``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .poses import quat_to_matrix


@dataclass
class Box:
    """A 3D box in the global frame (as a nuScenes sample_annotation)."""

    instance_id: int            # >= 1
    class_id: int
    center: np.ndarray          # (3,) metres
    size: np.ndarray            # (3,) width, length, height (nuScenes order)
    rotation: np.ndarray        # (4,) wxyz quaternion, box -> global; box x = length axis


def voxel_centers(grid: dict) -> np.ndarray:
    """(X, Y, Z, 3) float64 voxel centres in the ego frame."""
    lo, vs = np.asarray(grid["range"][:3], np.float64), float(grid["voxel_size"])
    axes = [lo[d] + (np.arange(int(grid["shape"][d])) + 0.5) * vs for d in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def instances_from_boxes(semantics: np.ndarray, ego_to_global: np.ndarray, boxes: list, grid: dict,
                         thing_classes, chunk: int = 65536) -> tuple[np.ndarray, dict]:
    """(X, Y, Z) class ids + boxes -> ((X, Y, Z) uint16 instance ids, stats dict).

    stats: thing voxels, voxels assigned inside a box, by nearest box, and left at 0.
    """
    sem = np.asarray(semantics)
    out = np.zeros(sem.shape, np.uint16)
    thing = np.isin(sem, np.asarray(list(thing_classes)))
    idx = np.flatnonzero(thing)
    stats = {"thing_voxels": int(idx.size), "inside": 0, "nearest": 0, "unassigned": 0}
    if idx.size == 0:
        return out, stats
    if not boxes:
        stats["unassigned"] = int(idx.size)
        return out, stats
    centres = voxel_centers(grid).reshape(-1, 3)[idx]
    glob = centres @ np.asarray(ego_to_global)[:3, :3].T + np.asarray(ego_to_global)[:3, 3]
    cls = sem.reshape(-1)[idx]
    rots = np.stack([quat_to_matrix(b.rotation) for b in boxes])                          # (B, 3, 3)
    ctr = np.stack([np.asarray(b.center, np.float64) for b in boxes])                      # (B, 3)
    half = np.stack([np.asarray(b.size, np.float64)[[1, 0, 2]] / 2 for b in boxes])        # (B, 3) l, w, h
    bcls = np.array([b.class_id for b in boxes])
    bid = np.array([b.instance_id for b in boxes], np.int64)
    result = np.zeros(idx.size, np.int64)
    for s in range(0, idx.size, chunk):
        p = glob[s:s + chunk]
        c = cls[s:s + chunk]
        d = p[:, None, :] - ctr[None]                                   # (M, B, 3)
        local = np.einsum("mbi,bij->mbj", d, rots)                      # R^T (p - c)
        outside = np.maximum(np.abs(local) - half[None], 0.0)
        box_dist = np.linalg.norm(outside, axis=-1)                     # (M, B), 0 inside
        inside = box_dist == 0
        centre_dist = np.linalg.norm(d, axis=-1)
        same = bcls[None] == c[:, None]
        inside_same = inside & same
        pick_from = np.where(inside_same.any(1, keepdims=True), inside_same, inside)
        any_inside = pick_from.any(1)
        best_in = np.argmin(np.where(pick_from, centre_dist, np.inf), axis=1)
        best_near = np.argmin(np.where(same, box_dist, np.inf), axis=1)
        has_same = same.any(1)
        r = np.where(any_inside, bid[best_in], np.where(has_same, bid[best_near], 0))
        result[s:s + chunk] = r
        stats["inside"] += int(any_inside.sum())
        stats["nearest"] += int((~any_inside & has_same).sum())
        stats["unassigned"] += int((~any_inside & ~has_same).sum())
    out.reshape(-1)[idx] = result.astype(np.uint16)
    return out, stats
