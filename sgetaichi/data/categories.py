"""The one table between nuScenes categories and the occupancy class tables.

``NUSCENES_TO_OCC3D`` maps every nuScenes (v1.0) category name to an
Occ3D-nuScenes class name, following the nuScenes-lidarseg 16-class
reduction that Occ3D uses (emergency vehicles, animals, debris, strollers and
the like fall into ``others``). ``OCC3D_TO_NUSCENES`` is the canonical
category the writer uses for each Occ3D thing class.

``OCC3D_NUSCENES_TO_WAYMO`` maps Occ3D-nuScenes classes onto the Occ3D-Waymo
table when a scene generated with nuScenes classes is written in the Waymo
layout (bicycles and motorcycles with riders become ``cyclist``; ground
classes other than road become ``walkable``; terrain has no Waymo class and
becomes ``walkable`` too).
"""
from __future__ import annotations

import numpy as np

from ..classes import OCC3D_NUSCENES, OCC3D_WAYMO, get_table

NUSCENES_TO_OCC3D = {
    "animal": "others",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.personal_mobility": "others",
    "human.pedestrian.police_officer": "pedestrian",
    "human.pedestrian.stroller": "others",
    "human.pedestrian.wheelchair": "others",
    "movable_object.barrier": "barrier",
    "movable_object.debris": "others",
    "movable_object.pushable_pullable": "others",
    "movable_object.trafficcone": "traffic_cone",
    "static_object.bicycle_rack": "others",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.emergency.ambulance": "others",
    "vehicle.emergency.police": "others",
    "vehicle.motorcycle": "motorcycle",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}

OCC3D_TO_NUSCENES = {
    "barrier": "movable_object.barrier",
    "bicycle": "vehicle.bicycle",
    "bus": "vehicle.bus.rigid",
    "car": "vehicle.car",
    "construction_vehicle": "vehicle.construction",
    "motorcycle": "vehicle.motorcycle",
    "pedestrian": "human.pedestrian.adult",
    "traffic_cone": "movable_object.trafficcone",
    "trailer": "vehicle.trailer",
    "truck": "vehicle.truck",
}

OCC3D_NUSCENES_TO_WAYMO = {
    "others": "general_object",
    "barrier": "general_object",
    "bicycle": "cyclist",
    "bus": "vehicle",
    "car": "vehicle",
    "construction_vehicle": "vehicle",
    "motorcycle": "cyclist",
    "pedestrian": "pedestrian",
    "traffic_cone": "construction_cone",
    "trailer": "vehicle",
    "truck": "vehicle",
    "driveable_surface": "road",
    "other_flat": "walkable",
    "sidewalk": "walkable",
    "terrain": "walkable",
    "manmade": "building",
    "vegetation": "vegetation",
    "free": "free",
}

# nuScenes attribute names the writer assigns (a subset of the real attribute table).
NUSCENES_ATTRIBUTES = (
    "vehicle.moving", "vehicle.stopped", "vehicle.parked",
    "cycle.with_rider", "cycle.without_rider",
    "pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down",
)

# nuScenes visibility levels (fraction of the object visible in the cameras).
NUSCENES_VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))


def occ3d_class_of_category(name: str) -> int:
    """Occ3D-nuScenes class id of a nuScenes category name (KeyError for unknown names)."""
    try:
        return OCC3D_NUSCENES.id_of(NUSCENES_TO_OCC3D[name])
    except KeyError:
        raise KeyError(f"unknown nuScenes category {name!r}; known: {sorted(NUSCENES_TO_OCC3D)}") from None


def category_of_occ3d_class(class_id: int) -> str:
    """The nuScenes category name the writer uses for an Occ3D-nuScenes thing class id."""
    name = OCC3D_NUSCENES.classes[int(class_id)].name
    if name not in OCC3D_TO_NUSCENES:
        raise KeyError(f"Occ3D-nuScenes class {class_id} ({name}) is not a thing class with a nuScenes category")
    return OCC3D_TO_NUSCENES[name]


def nuscenes_to_waymo_lut() -> np.ndarray:
    """(18,) uint8 lookup table: Occ3D-nuScenes class id -> Occ3D-Waymo class id."""
    return np.array([OCC3D_WAYMO.id_of(OCC3D_NUSCENES_TO_WAYMO[n]) for n in OCC3D_NUSCENES.names], dtype=np.uint8)


def attribute_of(class_id: int, speed: float, table: str = "occ3d_nuscenes") -> list[str]:
    """nuScenes attribute names for a box of ``class_id`` moving at ``speed`` m/s."""
    name = get_table(table).classes[int(class_id)].name
    if name in ("car", "bus", "truck", "trailer", "construction_vehicle"):
        return ["vehicle.moving" if speed > 0.3 else "vehicle.parked"]
    if name in ("bicycle", "motorcycle"):
        return ["cycle.with_rider"]
    if name == "pedestrian":
        return ["pedestrian.moving" if speed > 0.2 else "pedestrian.standing"]
    return []
