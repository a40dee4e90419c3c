"""Procedural town: a grid of roads with sidewalks and crossings, blocks of buildings, parks and lots.

Road centre lines run along x = i B and y = j B (B the block size) for
i, j = 0..n. Across a road, from its centre line: an inner lane (moving
traffic), an outer lane (the ego's), a curb strip (parked cars, or cyclists),
then the sidewalk. Right-hand traffic.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import objects as O
from .kinds import KIND
from .world import Track, WorldObject

LANE = 3.2
INNER_LANE, OUTER_LANE = 0.5 * LANE, 1.5 * LANE          # lane centre offsets from the centre line
CURB = 2.0 * LANE + 1.1                                   # centre of the curb strip
ROAD_HALF = 2.0 * LANE + 2.2                              # half road width
SIDEWALK = 3.5


@dataclass
class Layout:
    n: int                 # road lines per axis minus one (blocks per side)
    block: float           # metres between road lines
    margin: float          # ground beyond the outer road lines
    # per road line (axis, index) and side (+1 / -1): True where the curb strip holds parked cars
    parking: dict

    @property
    def lines(self) -> np.ndarray:
        return np.arange(self.n + 1) * self.block

    @property
    def extent(self) -> tuple:
        lo, hi = -self.margin, self.n * self.block + self.margin
        return lo, hi


class IdCounter:
    def __init__(self):
        self.next = 1

    def peek(self) -> int:
        return self.next

    def __call__(self) -> int:
        self.next += 1
        return self.next - 1


def _ground(layout: Layout, res: float, rng) -> tuple[np.ndarray, tuple]:
    lo, hi = layout.extent
    g = int(np.ceil((hi - lo) / res))
    c = lo + (np.arange(g) + 0.5) * res
    lines = layout.lines
    # signed offset to the nearest line, per axis
    def nearest(v):
        k = np.clip(np.round(v / layout.block), 0, layout.n)
        return v - k * layout.block
    ox, oy = nearest(c)[:, None], nearest(c)[None, :]
    dx, dy = np.abs(ox), np.abs(oy)
    X, Y = np.broadcast_to(c[:, None], (g, g)), np.broadcast_to(c[None, :], (g, g))
    inside = lambda v: (v > lines[0] - ROAD_HALF - SIDEWALK) & (v < lines[-1] + ROAD_HALF + SIDEWALK)  # noqa: E731

    kinds = np.full((g, g), KIND["terrain"], dtype=np.uint8)
    # block interiors: lawns, lots, plazas
    bi = np.clip(np.floor(X / layout.block), -1, layout.n).astype(int)
    bj = np.clip(np.floor(Y / layout.block), -1, layout.n).astype(int)
    block_ground = rng.choice([KIND["terrain"], KIND["other_flat"], KIND["sidewalk"]], p=[0.5, 0.35, 0.15],
                              size=(layout.n + 2, layout.n + 2))
    kinds[:] = block_ground[bi + 1, bj + 1]
    road_x, road_y = dx <= ROAD_HALF, dy <= ROAD_HALF           # road along y (|x - line| small), along x
    walk = (dx <= ROAD_HALF + SIDEWALK) | (dy <= ROAD_HALF + SIDEWALK)
    kinds[walk & inside(X) & inside(Y)] = KIND["sidewalk"]
    road = road_x | road_y
    kinds[road] = KIND["road"]
    # markings: dashed lane dividers, a solid double centre line, crossings at the junctions
    inter = road_x & road_y
    mark_x = (np.abs(np.abs(np.broadcast_to(ox, (g, g))) - 0.15) < 0.08) | \
        ((np.abs(np.abs(np.broadcast_to(ox, (g, g))) - LANE) < 0.08) & (np.mod(Y, 6.0) < 3.0))
    mark_y = (np.abs(np.abs(np.broadcast_to(oy, (g, g))) - 0.15) < 0.08) | \
        ((np.abs(np.abs(np.broadcast_to(oy, (g, g))) - LANE) < 0.08) & (np.mod(X, 6.0) < 3.0))
    mark = (road_x & mark_x) | (road_y & mark_y)
    cross = (road_x & (dy > ROAD_HALF) & (dy < ROAD_HALF + SIDEWALK) & (np.mod(X, 1.0) < 0.5)) | \
        (road_y & (dx > ROAD_HALF) & (dx < ROAD_HALF + SIDEWALK) & (np.mod(Y, 1.0) < 0.5))
    mark = (mark & ~inter) | cross
    kinds[mark & inside(X) & inside(Y)] = KIND["lane_marking"]
    return kinds, (lo, lo)


def _static(kind_name, parts, x, y, yaw, ids) -> WorldObject:
    f, i = parts
    return WorldObject(ids(), KIND[kind_name], f, i, Track.static(x, y, yaw))


def _block_objects(layout: Layout, bi: int, bj: int, rng, ids) -> list:
    """Buildings, trees, hedges and lots of one block [bi B, (bi+1) B] x [bj B, (bj+1) B]."""
    B = layout.block
    x0, y0 = bi * B + ROAD_HALF + SIDEWALK, bj * B + ROAD_HALF + SIDEWALK
    x1, y1 = (bi + 1) * B - ROAD_HALF - SIDEWALK, (bj + 1) * B - ROAD_HALF - SIDEWALK
    out = []
    kind = rng.choice(["buildings", "buildings", "buildings", "park", "lot"])
    if bi < 0 or bj < 0 or bi >= layout.n or bj >= layout.n:
        kind = "park"   # outskirts
    if kind == "buildings":
        # a row of buildings along each of the four sides, fronts set back from the sidewalk
        for side in range(4):
            # side 0: along y = y0 facing -y, 1: x = x1 facing +x, 2: y = y1, 3: x = x0
            length = (x1 - x0) if side % 2 == 0 else (y1 - y0)
            pos = rng.uniform(0, 4)
            while pos < length - 6:
                w = min(rng.uniform(8, 22), length - pos)
                d = rng.uniform(9, 16)
                h = rng.uniform(5, 24)
                setback = rng.uniform(0.5, 4)
                u = pos + w / 2
                if side == 0:
                    cx, cy, yaw = x0 + u, y0 + setback + d / 2, 0.0
                elif side == 1:
                    cx, cy, yaw = x1 - setback - d / 2, y0 + u, np.pi / 2
                elif side == 2:
                    cx, cy, yaw = x1 - u, y1 - setback - d / 2, np.pi
                else:
                    cx, cy, yaw = x0 + setback + d / 2, y1 - u, -np.pi / 2
                out.append(_static("building", O.building(rng, w, d, h), cx, cy, yaw, ids))
                pos += w + rng.uniform(0, 6)
    elif kind == "park":
        for _ in range(rng.integers(4, 12)):
            out.append(_static("vegetation", O.tree(rng), rng.uniform(x0 + 2, x1 - 2), rng.uniform(y0 + 2, y1 - 2),
                               0.0, ids))
        if rng.random() < 0.7:   # hedges along the park's edge
            L = x1 - x0 - 4
            out.append(_static("vegetation", O.hedge(rng, L), (x0 + x1) / 2, y0 + 1.0, 0.0, ids))
            out.append(_static("vegetation", O.hedge(rng, L), (x0 + x1) / 2, y1 - 1.0, 0.0, ids))
    else:   # a parking lot with rows of parked cars
        for row in range(2):
            yy = y0 + 8 + row * 12
            for xx in np.arange(x0 + 3, x1 - 3, 2.8):
                if rng.random() < 0.6:
                    f, i = O.car(rng)
                    out.append(WorldObject(ids(), KIND["car"], f, i, Track.static(xx, yy, np.pi / 2 + rng.normal(0, 0.05))))
    return out


def _street_objects(layout: Layout, rng, ids) -> list:
    """Along every road side: trees and lights on the sidewalk, parked vehicles, construction zones."""
    out = []
    lo, hi = layout.extent
    for axis in (0, 1):                 # 0: road along x (at y = line), 1: road along y
        for li, line in enumerate(layout.lines):
            for side in (-1, 1):
                def place(u, off):
                    return (u, line + side * off) if axis == 0 else (line + side * off, u)
                road_yaw = 0.0 if axis == 0 else np.pi / 2
                # sidewalk furniture, avoiding the junctions
                for u in np.arange(lo + 5, hi - 5, rng.uniform(9, 16)):
                    if abs(((u + layout.block / 2) % layout.block) - layout.block / 2) < ROAD_HALF + SIDEWALK + 1:
                        continue
                    r = rng.random()
                    x, y = place(u + rng.uniform(-1, 1), ROAD_HALF + 0.6)
                    if r < 0.35:
                        out.append(_static("vegetation", O.tree(rng), x, y, 0.0, ids))
                    elif r < 0.55:
                        out.append(_static("pole", O.street_light(rng), x, y, 0.0, ids))
                    elif r < 0.6:
                        out.append(_static("sign", O.sign_post(rng), x, y, road_yaw, ids))
                # parked vehicles in the curb strip
                heading = road_yaw if side < 0 else road_yaw + np.pi
                if layout.parking[(axis, li, side)]:
                    u = lo + rng.uniform(0, 8)
                    while u < hi - 8:
                        near_junction = abs(((u + layout.block / 2) % layout.block) - layout.block / 2) < ROAD_HALF + SIDEWALK + 4
                        if not near_junction and rng.random() < 0.55:
                            name = rng.choice(["car"] * 8 + ["truck", "trailer"])
                            f, i = O.VEHICLES[name](rng)
                            L = f[:, 0].max() + f[:, 3].max()
                            x, y = place(u + L, CURB)
                            out.append(WorldObject(ids(), KIND[name], f, i, Track.static(x, y, heading)))
                            u += 2 * L + rng.uniform(1, 3)
                        else:
                            u += rng.uniform(5, 12)
                elif rng.random() < 0.25:
                    # a construction zone: a line of cones, barriers behind it, maybe a machine
                    u0 = rng.uniform(lo + 20, hi - 40)
                    if abs(((u0 + layout.block / 2) % layout.block) - layout.block / 2) > ROAD_HALF + SIDEWALK + 20:
                        for k in range(rng.integers(4, 9)):
                            x, y = place(u0 + 2.5 * k, CURB - 1.0)
                            out.append(_static("cone", O.cone(rng), x, y, 0.0, ids))
                            if k % 2 == 0:
                                x, y = place(u0 + 2.5 * k, CURB + 0.2)
                                out.append(_static("barrier", O.barrier(rng), x, y, road_yaw, ids))
                        if rng.random() < 0.5:
                            f, i = O.construction_vehicle(rng)
                            x, y = place(u0 + 8, ROAD_HALF + SIDEWALK / 2)
                            out.append(WorldObject(ids(), KIND["construction_vehicle"], f, i,
                                                   Track.static(x, y, heading)))
                # a parked bicycle or motorcycle now and then
                if rng.random() < 0.4:
                    name = rng.choice(["bicycle", "motorcycle"])
                    f, i = getattr(O, name)(rng)
                    x, y = place(rng.uniform(lo + 10, hi - 10), ROAD_HALF + 1.3)
                    out.append(WorldObject(ids(), KIND[name], f, i, Track.static(x, y, road_yaw + np.pi / 2)))
    return out


def build_town(preset, rng, res: float = 0.25):
    """Ground raster and static objects of one town.

    Returns: layout, ground (G, G) uint8 kinds, ground origin (x0, y0), res, list of static
    WorldObjects, the id counter (for the moving objects that follow).
    """
    n = int(preset.town_blocks)
    layout = Layout(n=n, block=float(preset.block_size), margin=70.0,
                    parking={(a, li, s): bool(rng.random() < 0.5)
                             for a in (0, 1) for li in range(n + 1) for s in (-1, 1)})
    ground, origin = _ground(layout, res, rng)
    ids = IdCounter()
    objs = []
    for bi in range(-1, n + 1):
        for bj in range(-1, n + 1):
            objs += _block_objects(layout, bi, bj, rng, ids)
    objs += _street_objects(layout, rng, ids)
    return layout, ground, origin, res, objs, ids
