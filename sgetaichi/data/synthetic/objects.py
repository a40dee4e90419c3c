"""Object templates: each kind of thing or structure built from a few primitives, sized at random.

Every builder takes a numpy Generator and returns (parts_f, parts_i) in the
object's local frame (x = length axis, y left, z up, origin on the ground
under the object's centre); see ``world.WorldObject``.
"""
from __future__ import annotations

import numpy as np

from .kinds import KIND, KIND_ALBEDO
from .world import BOX, CYLINDER, ELLIPSOID

_CAR_PAINTS = np.array([
    [0.85, 0.85, 0.85], [0.08, 0.08, 0.09], [0.55, 0.56, 0.58], [0.60, 0.08, 0.07],
    [0.10, 0.20, 0.55], [0.30, 0.32, 0.30], [0.70, 0.65, 0.55], [0.12, 0.35, 0.18],
])
_GLASS = (0.12, 0.15, 0.20)


def _parts(rows):
    """rows of (shape, kind, cx, cy, cz, hx, hy, hz, yaw, (r, g, b))."""
    f = np.array([[r[2], r[3], r[4], r[5], r[6], r[7], r[8], *r[9]] for r in rows], dtype=np.float64)
    i = np.array([[r[0], KIND[r[1]]] for r in rows], dtype=np.int64)
    return f, i


def _tint(rng, kind, amount=0.12):
    return tuple(np.clip(KIND_ALBEDO[KIND[kind]] * (1 + rng.uniform(-amount, amount, 3)), 0, 1))


def car(rng):
    L, W = rng.uniform(4.0, 4.9), rng.uniform(1.75, 1.95)
    H = rng.uniform(1.4, 1.7)
    paint = tuple(_CAR_PAINTS[rng.integers(len(_CAR_PAINTS))] * rng.uniform(0.9, 1.05))
    body = 0.55 * H
    return _parts([
        (BOX, "car", 0, 0, 0.15 + body / 2 - 0.075, L / 2, W / 2, body / 2 - 0.075, 0, paint),
        (BOX, "car", -0.1 * L, 0, body + (H - body) / 2, 0.3 * L, 0.44 * W, (H - body) / 2, 0, _GLASS),
    ])


def truck(rng):
    L, W, H = rng.uniform(6.0, 9.0), rng.uniform(2.3, 2.6), rng.uniform(2.8, 3.6)
    cab = 2.0
    return _parts([
        (BOX, "truck", L / 2 - cab / 2, 0, 0.3 + (H - 0.6) / 2, cab / 2, W / 2, (H - 0.6) / 2, 0, _tint(rng, "truck")),
        (BOX, "truck", -cab / 2, 0, 0.4 + (H - 0.4) / 2, (L - cab) / 2 - 0.1, W / 2, (H - 0.4) / 2, 0,
         _tint(rng, "truck", 0.3)),
    ])


def bus(rng):
    L, W, H = rng.uniform(10.5, 12.5), 2.55, rng.uniform(3.0, 3.3)
    return _parts([
        (BOX, "bus", 0, 0, 0.3 + (H - 0.3) / 2, L / 2, W / 2, (H - 0.3) / 2, 0, _tint(rng, "bus")),
        (BOX, "bus", 0, 0, H - 0.8, L / 2 - 0.3, W / 2 + 0.02, 0.45, 0, _GLASS),
    ])


def trailer(rng):
    L, W, H = rng.uniform(8.0, 12.0), 2.5, rng.uniform(3.2, 3.8)
    return _parts([(BOX, "trailer", 0, 0, 1.0 + (H - 1.0) / 2, L / 2, W / 2, (H - 1.0) / 2, 0, _tint(rng, "trailer")),
                   (BOX, "trailer", -L / 2 + 1.2, 0, 0.5, 1.0, W / 2 - 0.2, 0.5, 0, (0.1, 0.1, 0.1))])


def construction_vehicle(rng):
    L, W, H = rng.uniform(5.5, 7.0), 2.5, rng.uniform(2.8, 3.4)
    return _parts([
        (BOX, "construction_vehicle", 0, 0, 0.9, L / 2, W / 2, 0.6, 0, _tint(rng, "construction_vehicle")),
        (BOX, "construction_vehicle", -0.6, 0, 1.5 + (H - 1.5) / 2, 1.0, 0.9, (H - 1.5) / 2, 0, _GLASS),
        (BOX, "construction_vehicle", L / 2 + 0.4, 0, 0.8, 0.4, W / 2, 0.5, 0, (0.3, 0.3, 0.3)),
    ])


def pedestrian(rng):
    h = rng.uniform(1.55, 1.9)
    shirt = tuple(rng.uniform(0.1, 0.8, 3))
    legs = tuple(np.clip(KIND_ALBEDO[KIND["pedestrian"]] * rng.uniform(0.6, 1.4), 0, 1))
    skin = tuple(np.array([0.85, 0.65, 0.5]) * rng.uniform(0.5, 1.1))
    return _parts([
        (CYLINDER, "pedestrian", 0, 0, 0.45 * h / 2, 0.16, 0.16, 0.45 * h / 2, 0, legs),
        (CYLINDER, "pedestrian", 0, 0, 0.45 * h + 0.2 * h, 0.24, 0.24, 0.2 * h, 0, shirt),
        (ELLIPSOID, "pedestrian", 0, 0, h - 0.12, 0.11, 0.11, 0.12, 0, skin),
    ])


def cyclist(rng):
    shirt = tuple(rng.uniform(0.1, 0.8, 3))
    frame = _tint(rng, "cyclist", 0.3)
    return _parts([
        (BOX, "cyclist", 0, 0, 0.5, 0.85, 0.08, 0.45, 0, frame),
        (CYLINDER, "cyclist", -0.1, 0, 1.3, 0.22, 0.22, 0.35, 0, shirt),
        (ELLIPSOID, "cyclist", 0.0, 0, 1.75, 0.11, 0.11, 0.12, 0, (0.7, 0.55, 0.45)),
    ])


def bicycle(rng):
    return _parts([(BOX, "bicycle", 0, 0, 0.5, 0.85, 0.08, 0.45, 0, _tint(rng, "bicycle", 0.4))])


def motorcycle(rng):
    return _parts([(BOX, "motorcycle", 0, 0, 0.6, 1.05, 0.35, 0.55, 0, _tint(rng, "motorcycle", 0.4))])


def barrier(rng):
    L = rng.uniform(1.8, 2.5)
    return _parts([(BOX, "barrier", 0, 0, 0.5, L / 2, 0.25, 0.5, 0, _tint(rng, "barrier"))])


def cone(rng):
    h = rng.uniform(0.55, 0.8)
    return _parts([(CYLINDER, "cone", 0, 0, h / 2, 0.17, 0.17, h / 2, 0, _tint(rng, "cone"))])


def tree(rng):
    trunk_h = rng.uniform(1.8, 3.2)
    r = rng.uniform(1.4, 2.8)
    return _parts([
        (CYLINDER, "tree_trunk", 0, 0, trunk_h / 2, 0.18, 0.18, trunk_h / 2, 0, _tint(rng, "tree_trunk")),
        (ELLIPSOID, "vegetation", 0, 0, trunk_h + 0.8 * r, r, r, r * rng.uniform(0.9, 1.3), 0,
         _tint(rng, "vegetation", 0.25)),
    ])


def hedge(rng, length):
    h = rng.uniform(0.9, 1.6)
    return _parts([(BOX, "vegetation", 0, 0, h / 2, length / 2, rng.uniform(0.4, 0.7), h / 2, 0,
                    _tint(rng, "vegetation", 0.25))])


def street_light(rng):
    h = rng.uniform(5.5, 8.0)
    return _parts([(CYLINDER, "pole", 0, 0, h / 2, 0.12, 0.12, h / 2, 0, _tint(rng, "pole"))])


def sign_post(rng):
    return _parts([
        (CYLINDER, "pole", 0, 0, 1.4, 0.06, 0.06, 1.4, 0, _tint(rng, "pole")),
        (BOX, "sign", 0, 0, 2.6, 0.05, 0.4, 0.35, 0, _tint(rng, "sign", 0.3)),
    ])


def building(rng, length, depth, height):
    tint = tuple(np.clip(np.array([0.70, 0.62, 0.55]) * rng.uniform(0.6, 1.25, 3), 0, 1))
    rows = [(BOX, "building", 0, 0, height / 2, length / 2, depth / 2, height / 2, 0, tint)]
    if rng.random() < 0.4:   # a lower annex gives the skyline some steps
        h2 = height * rng.uniform(0.3, 0.6)
        rows.append((BOX, "building", 0, -depth / 4, h2 / 2, length / 2 + 0.5, depth / 4 + 0.5, h2 / 2, 0,
                     tuple(np.clip(np.array(tint) * 0.85, 0, 1))))
    return _parts(rows)


VEHICLES = {"car": car, "truck": truck, "bus": bus, "trailer": trailer,
            "construction_vehicle": construction_vehicle}
