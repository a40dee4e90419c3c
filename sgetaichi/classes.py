"""The class tables. Every other module reads class ids, names and flags from here.

Occ3D-nuScenes ids follow the released labels.npz files (17 = free). Occ3D-Waymo
ids follow the Occ3D-Waymo / TrackOcc definition (15 = free). "thing" classes are
those that carry instance ids in 4D panoptic tracking; "dynamic" classes are the
ones whose Gaussians the streaming state decays (they may have moved): every class
of a road user that moves on its own, parked or not (SGE's confidence rule). On
Occ3D-nuScenes: bicycle, bus, car, construction_vehicle, motorcycle, pedestrian,
trailer, truck (not barrier or traffic_cone). On Occ3D-Waymo: vehicle, pedestrian,
cyclist, and also bicycle and motorcycle (two-wheelers move between frames like the
others, although this table gives them no instance ids).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ClassInfo:
    id: int
    name: str
    thing: bool
    dynamic: bool
    color: tuple[int, int, int]  # RGB for pictures


@dataclass(frozen=True)
class ClassTable:
    name: str
    classes: tuple[ClassInfo, ...]
    free_class: int
    ignore_index: int = 255

    def __post_init__(self):
        ids = [c.id for c in self.classes]
        if ids != list(range(len(ids))):
            raise ValueError(f"class table {self.name}: ids must be 0..N-1 in order")

    @property
    def num_classes(self) -> int:
        """Number of classes, free included."""
        return len(self.classes)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.classes]

    @property
    def thing_classes(self) -> list[int]:
        return [c.id for c in self.classes if c.thing]

    @property
    def stuff_classes(self) -> list[int]:
        """Non-thing, non-free classes."""
        return [c.id for c in self.classes if not c.thing and c.id != self.free_class]

    @property
    def dynamic_classes(self) -> list[int]:
        return [c.id for c in self.classes if c.dynamic]

    @property
    def colors(self) -> list[tuple[int, int, int]]:
        return [c.color for c in self.classes]

    def id_of(self, name: str) -> int:
        for c in self.classes:
            if c.name == name:
                return c.id
        raise KeyError(f"class table {self.name} has no class {name!r}; known: {self.names}")


def _table(name, rows, free_class):
    return ClassTable(name, tuple(ClassInfo(i, *r) for i, r in enumerate(rows)), free_class)


# (name, thing, dynamic, colour)
OCC3D_NUSCENES = _table(
    "occ3d_nuscenes",
    [
        ("others", False, False, (0, 0, 0)),
        ("barrier", True, False, (255, 120, 50)),
        ("bicycle", True, True, (255, 192, 203)),
        ("bus", True, True, (255, 255, 0)),
        ("car", True, True, (0, 150, 245)),
        ("construction_vehicle", True, True, (0, 255, 255)),
        ("motorcycle", True, True, (200, 180, 0)),
        ("pedestrian", True, True, (255, 0, 0)),
        ("traffic_cone", True, False, (255, 240, 150)),
        ("trailer", True, True, (135, 60, 0)),
        ("truck", True, True, (160, 32, 240)),
        ("driveable_surface", False, False, (255, 0, 255)),
        ("other_flat", False, False, (139, 137, 137)),
        ("sidewalk", False, False, (75, 0, 75)),
        ("terrain", False, False, (150, 240, 80)),
        ("manmade", False, False, (230, 230, 250)),
        ("vegetation", False, False, (0, 175, 0)),
        ("free", False, False, (255, 255, 255)),
    ],
    free_class=17,
)

OCC3D_WAYMO = _table(
    "occ3d_waymo",
    [
        ("general_object", False, False, (0, 0, 0)),
        ("vehicle", True, True, (0, 150, 245)),
        ("pedestrian", True, True, (255, 0, 0)),
        ("sign", False, False, (255, 240, 150)),
        ("cyclist", True, True, (255, 192, 203)),
        ("traffic_light", False, False, (255, 120, 50)),
        ("pole", False, False, (135, 60, 0)),
        ("construction_cone", False, False, (255, 255, 0)),
        ("bicycle", False, True, (200, 180, 0)),
        ("motorcycle", False, True, (160, 32, 240)),
        ("building", False, False, (230, 230, 250)),
        ("vegetation", False, False, (0, 175, 0)),
        ("tree_trunk", False, False, (100, 60, 30)),
        ("road", False, False, (255, 0, 255)),
        ("walkable", False, False, (75, 0, 75)),
        ("free", False, False, (255, 255, 255)),
    ],
    free_class=15,
)

TABLES = {t.name: t for t in (OCC3D_NUSCENES, OCC3D_WAYMO)}


def get_table(name: str) -> ClassTable:
    """The class table called ``name`` ("occ3d_nuscenes" or "occ3d_waymo")."""
    try:
        return TABLES[name]
    except KeyError:
        raise KeyError(f"unknown class table {name!r}; known: {sorted(TABLES)}") from None
