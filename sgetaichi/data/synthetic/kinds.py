"""What the synthetic world is made of, and the one mapping from its kinds to each class table.

A *kind* is what a piece of the world is (a car, a tree crown, sidewalk
ground); a *class* is what a benchmark calls it. Every surface and primitive
carries a kind index; ``class_lut(table)`` turns kind indices into class ids
of the Occ3D-nuScenes or Occ3D-Waymo table.
"""
from __future__ import annotations

from functools import cache

import numpy as np

from ...classes import get_table

# (kind, Occ3D-nuScenes class, Occ3D-Waymo class, albedo RGB in 0..1)
_KINDS = (
    ("road", "driveable_surface", "road", (0.30, 0.30, 0.32)),
    ("lane_marking", "driveable_surface", "road", (0.85, 0.85, 0.80)),
    ("sidewalk", "sidewalk", "walkable", (0.62, 0.58, 0.55)),
    ("other_flat", "other_flat", "walkable", (0.50, 0.45, 0.38)),
    ("terrain", "terrain", "walkable", (0.42, 0.55, 0.25)),
    ("building", "manmade", "building", (0.70, 0.62, 0.55)),
    ("pole", "manmade", "pole", (0.45, 0.45, 0.48)),
    ("sign", "manmade", "sign", (0.15, 0.35, 0.80)),
    ("tree_trunk", "vegetation", "tree_trunk", (0.35, 0.24, 0.15)),
    ("vegetation", "vegetation", "vegetation", (0.18, 0.45, 0.15)),
    ("barrier", "barrier", "general_object", (0.85, 0.85, 0.82)),
    ("cone", "traffic_cone", "construction_cone", (0.95, 0.45, 0.10)),
    ("car", "car", "vehicle", (0.55, 0.10, 0.10)),
    ("truck", "truck", "vehicle", (0.80, 0.80, 0.78)),
    ("bus", "bus", "vehicle", (0.90, 0.75, 0.15)),
    ("trailer", "trailer", "vehicle", (0.60, 0.62, 0.65)),
    ("construction_vehicle", "construction_vehicle", "vehicle", (0.95, 0.70, 0.05)),
    ("pedestrian", "pedestrian", "pedestrian", (0.25, 0.22, 0.35)),
    # nuScenes annotates a rider as part of the bicycle box; Waymo has a cyclist class
    ("cyclist", "bicycle", "cyclist", (0.10, 0.50, 0.60)),
    ("bicycle", "bicycle", "bicycle", (0.20, 0.20, 0.20)),
    ("motorcycle", "motorcycle", "motorcycle", (0.15, 0.15, 0.18)),
)

KIND_NAMES = tuple(k[0] for k in _KINDS)
KIND = {name: i for i, name in enumerate(KIND_NAMES)}
KIND_ALBEDO = np.array([k[3] for k in _KINDS], dtype=np.float32)   # (num_kinds, 3)
GROUND_KINDS = ("road", "lane_marking", "sidewalk", "other_flat", "terrain")

_COLUMN = {"occ3d_nuscenes": 1, "occ3d_waymo": 2}


@cache
def class_lut(table: str) -> np.ndarray:
    """(num_kinds,) uint8: the class id of every kind in class table ``table``."""
    if table not in _COLUMN:
        raise KeyError(f"class_lut: no kind mapping for class table {table!r}; known: {sorted(_COLUMN)}")
    t = get_table(table)
    lut = np.array([t.id_of(k[_COLUMN[table]]) for k in _KINDS], dtype=np.uint8)
    lut.setflags(write=False)
    return lut


@cache
def thing_kinds(table: str) -> np.ndarray:
    """(num_kinds,) bool: kinds whose class is a thing class of ``table`` (they get instance ids and boxes)."""
    things = set(get_table(table).thing_classes)
    out = np.array([int(c) in things for c in class_lut(table)])
    out.setflags(write=False)
    return out
