"""Motion: the ego's drive through the town and the traffic around it.

The ego keeps to the outer lane, goes straight or turns at junctions and stops
at some of them; its speed comes from a small simulation (accelerate to a
cruise speed, brake for turns and stop lines). Other vehicles use the inner
lanes, cyclists the curb strips of roads without parking, pedestrians the
sidewalks and the crossings. Pedestrians cross in front of the ego while it
waits at a stop line. A candidate whose track comes within a clearance of the
ego or of an accepted mover at any sampled time is dropped.
"""
from __future__ import annotations

import numpy as np

from . import objects as O
from .kinds import KIND
from .town import CURB, INNER_LANE, OUTER_LANE, ROAD_HALF, SIDEWALK, Layout
from .world import Track, WorldObject

DT = 0.05          # simulation step, seconds
EGO_FRONT = 3.9    # metres from the ego's rear axle (its pose) to its front bumper
EGO_CENTRE = 1.4   # metres from the rear axle to the body's centre


def _fillet_path(corners, radii, step=0.25) -> np.ndarray:
    """Dense polyline through ``corners`` (K, 2) with the inner corners rounded by circular arcs."""
    pts = [corners[0]]
    for k in range(1, len(corners) - 1):
        a, b, c = corners[k - 1], corners[k], corners[k + 1]
        u, v = (b - a) / np.linalg.norm(b - a), (c - b) / np.linalg.norm(c - b)
        cross = u[0] * v[1] - u[1] * v[0]
        if abs(cross) < 1e-6:
            pts.append(b)
            continue
        r = radii[k]
        ang = np.arccos(np.clip(u @ v, -1, 1))
        d = r * np.tan(ang / 2)
        p0 = b - u * d
        n = np.array([-u[1], u[0]]) * np.sign(cross)        # towards the arc centre
        centre = p0 + n * r
        a0 = np.arctan2(p0[1] - centre[1], p0[0] - centre[0])
        m = max(int(np.ceil(r * ang / step)), 2)
        th = a0 + np.sign(cross) * np.linspace(0, ang, m)
        pts += list(centre + r * np.stack([np.cos(th), np.sin(th)], 1))
    pts.append(corners[-1])
    pts = np.array(pts)
    # resample densely on straight parts too
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-6])
    s, pts = s[keep], pts[keep]
    ss = np.arange(0, s[-1], step)
    return np.stack([np.interp(ss, s, pts[:, 0]), np.interp(ss, s, pts[:, 1])], 1)


def plan_ego(layout: Layout, duration: float, rng) -> tuple[Track, list]:
    """The ego's track over ``duration`` seconds, and its stops [(t_start, t_end, junction, heading)]."""
    B, n = layout.block, layout.n
    dirs = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=float)
    # start mid-block on a road near the centre of the town, heading along it
    h = int(rng.integers(4))
    d = dirs[h]
    right = np.array([d[1], -d[0]])
    jx, jy = int(rng.integers(1, n)), int(rng.integers(1, n))   # the junction ahead
    junction = np.array([jx, jy], dtype=float) * B
    start = junction - d * B * rng.uniform(0.35, 0.6) + right * OUTER_LANE
    corners, radii, junctions, turns = [start], [0.0], [], []
    cur = np.array([jx, jy])
    for _ in range(8):
        options = []
        for turn, nh in (("straight", h), ("left", (h + 1) % 4), ("right", (h + 3) % 4)):
            nxt = cur + dirs[nh].astype(int)
            if 0 <= nxt[0] <= n and 0 <= nxt[1] <= n:
                options.append((turn, nh))
        weights = np.array([0.5 if t == "straight" else 0.25 for t, _ in options])
        turn, nh = options[rng.choice(len(options), p=weights / weights.sum())]
        jpos = cur * B
        d_in, d_out = dirs[h], dirs[nh]
        r_in, r_out = np.array([d_in[1], -d_in[0]]), np.array([d_out[1], -d_out[0]])
        junctions.append((jpos.copy(), h))
        turns.append(turn)
        if turn != "straight":
            # corner where the incoming and outgoing outer-lane lines meet
            a = jpos + r_in * OUTER_LANE
            b = jpos + r_out * OUTER_LANE
            # a + s d_in = b + q d_out  ->  solve for s
            M = np.stack([d_in, -d_out], 1)
            s, _ = np.linalg.solve(M, b - a)
            corners.append(a + s * d_in)
            radii.append(6.0 if turn == "right" else 9.0)
        h, cur = nh, cur + dirs[nh].astype(int)
    d = dirs[h]
    corners.append(cur * B + np.array([d[1], -d[0]]) * OUTER_LANE + d * B)
    radii.append(0.0)
    path = _fillet_path(np.array(corners), radii)
    seg = np.hypot(*np.diff(path, axis=0).T)
    s_path = np.concatenate([[0], np.cumsum(seg)])

    # arc length of each junction's stop line along the path (nearest path point before the junction)
    events = []
    for (jpos, hin), turn in zip(junctions, turns):
        din = dirs[hin]
        # the ego's pose is its rear axle: stop with the front bumper ~1.5 m before the crossing
        stop_pt = jpos - din * (ROAD_HALF + SIDEWALK + 1.5 + EGO_FRONT) + np.array([din[1], -din[0]]) * OUTER_LANE
        k = int(np.argmin(np.hypot(*(path - stop_pt).T)))
        events.append((s_path[k], turn, jpos, hin, rng.random() < 0.5))
    cruise = rng.uniform(7.0, 10.0)
    acc, dec = 2.0, 2.5
    t, s, v = 0.0, 0.0, cruise * rng.uniform(0.6, 1.0)
    ts, ss, stops = [0.0], [0.0], []
    waiting, wait_until, stopped = None, 0.0, set()
    while t < duration + 1.0:
        target = cruise
        if waiting is not None:
            if t >= wait_until:
                stops[-1] = (stops[-1][0], t, *stops[-1][2:])
                stopped.add(waiting)
                waiting = None
            else:
                v = 0.0
        if waiting is None:
            for ei, (s_stop, turn, jpos, hin, stop) in enumerate(events):
                ahead = s_stop - s
                if stop and ei not in stopped and ahead > -0.5:
                    target = min(target, np.sqrt(max(2 * dec * max(ahead, 0.0), 0.0)))
                    if ahead < 0.6 and v < 0.6:
                        waiting, wait_until = ei, t + rng.uniform(5.0, 9.0)
                        stops.append((t, wait_until, jpos, hin))
                        v = 0.0
                if turn != "straight" and -20 < ahead < 60:
                    # slow for the turn: the arc lies ~ROAD_HALF beyond the stop line
                    lim = 4.5 if turn == "right" else 5.5
                    reach = max(ahead + ROAD_HALF, 0.0)
                    target = min(target, np.sqrt(lim ** 2 + 2 * dec * reach) if ahead > -ROAD_HALF - 10 else cruise)
            v = min(v + acc * DT, target) if v < target else max(v - dec * DT, target)
        s = min(s + v * DT, s_path[-1])
        t += DT
        ts.append(t)
        ss.append(s)
    return Track(path, np.array(ts), np.array(ss)), stops


def _line_track(p0, direction, length, speed, t0, s_start=0.0, pause=None) -> Track:
    """Straight walk/drive from ``p0`` along unit ``direction``: s = s_start + speed (t - t0), optional pause."""
    d = np.asarray(direction, dtype=float)
    path = np.asarray(p0, dtype=float)[None] + np.linspace(0, length, max(int(length / 0.5), 2))[:, None] * d
    if pause is None:
        t_end = t0 + (length - s_start) / speed
        return Track(path, np.array([t0, t_end]), np.array([s_start, length]))
    s_p, dur = pause
    t1 = t0 + (s_p - s_start) / speed
    return Track(path, np.array([t0, t1, t1 + dur, t1 + dur + (length - s_p) / speed]),
                 np.array([s_start, s_p, s_p, length]))


def _disc_offsets(centre, half_len: float, half_wid: float):
    """A rectangle footprint as discs along its length: (C, 2) local centres and the radius."""
    r = max(half_wid, 0.15)
    n = max(int(np.ceil(half_len / r)), 1)
    span = max(half_len - r, 0.0)
    offs = np.stack([np.linspace(-span, span, n), np.zeros(n)], 1) + np.asarray(centre[:2])
    return offs, r


def _place_discs(pose, offs) -> np.ndarray:
    """(T, C, 2) disc centres for poses (T, 3) x, y, yaw."""
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    return np.stack([pose[:, :1] + c * offs[None, :, 0] - s * offs[None, :, 1],
                     pose[:, 1:2] + s * offs[None, :, 0] + c * offs[None, :, 1]], -1)


def footprints(objects: list) -> np.ndarray:
    """(N, 3) x, y, radius (metres, global): discs covering the parts below 2 m of the static objects,
    buildings left out (they stand off the roads and sidewalks): what a mover must not go through."""
    rows = []
    for obj in objects:
        if obj.kind == KIND["building"]:
            continue
        pose = obj.track.pose(np.array([0.0]))
        for f in obj.parts_f[(obj.parts_f[:, 2] - obj.parts_f[:, 5]) < 2.0]:
            long_x = f[3] >= f[4]
            offs, r = _disc_offsets((0, 0), max(f[3], f[4]), min(f[3], f[4]))
            yaw = f[6] + (0.0 if long_x else np.pi / 2)
            offs = offs @ np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]]) + f[:2]
            for xy in _place_discs(pose, offs)[0]:
                rows.append((xy[0], xy[1], r))
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


def spawn_traffic(layout: Layout, ego: Track, stops: list, times: np.ndarray, preset, rng, ids,
                  obstacles: np.ndarray | None = None) -> list:
    """Moving vehicles, cyclists and pedestrians near the ego's route, clear of the ego, of each other
    and of the static ``obstacles`` (N, 3) x, y, radius, with footprints as discs along each body."""
    obstacles = np.zeros((0, 3)) if obstacles is None else obstacles
    lo, hi = layout.extent
    span = hi - lo
    dense_t = np.arange(times[0], times[-1] + 1e-6, 0.25)
    ego_pose = ego.pose(dense_t)
    ego_offs, ego_r = _disc_offsets((EGO_CENTRE, 0.0), 2.45, 0.95)
    ego_discs = _place_discs(ego_pose, ego_offs)
    accepted, accepted_discs = [], []
    dirs = {0: np.array([1.0, 0.0]), 1: np.array([0.0, 1.0])}
    MARGIN = 0.4

    def clear(a, ra, b, rb, at):
        """True where discs a (T, Ca, 2) stay MARGIN clear of discs b (T, Cb, 2) at the times ``at``."""
        d = np.linalg.norm(a[at][:, :, None] - b[at][:, None], axis=-1)
        return not np.any(d < ra + rb + MARGIN)

    def try_add(name, parts, track, clearance=None):
        f, i = parts
        obj = WorldObject(ids.peek(), KIND[name], f, i, track, moving=True)
        c, size = obj.local_bbox()
        offs, r = _disc_offsets(c, size[0] / 2, size[1] / 2)
        pose = track.pose(dense_t)
        dist = np.hypot(*(pose[:, :2] - ego_pose[:, :2]).T)
        near = dist < 90.0                     # beyond, an overlap is never seen
        if not near.any() or dist.min() > 75:
            return
        discs = _place_discs(pose, offs)
        if not clear(discs, r, ego_discs, ego_r, near):
            return
        if len(obstacles):
            pts = discs[near].reshape(-1, 2)
            box = (obstacles[:, 0] > pts[:, 0].min() - 8) & (obstacles[:, 0] < pts[:, 0].max() + 8) & \
                (obstacles[:, 1] > pts[:, 1].min() - 8) & (obstacles[:, 1] < pts[:, 1].max() + 8)
            ob = obstacles[box]
            if len(ob) and np.any(np.linalg.norm(pts[:, None] - ob[None, :, :2], axis=-1) < ob[None, :, 2] + r + MARGIN):
                return
        for od, orad in accepted_discs:
            if not clear(discs, r, od, orad, near):
                return
        obj.instance_id = ids()
        accepted.append(obj)
        accepted_discs.append((discs, r))

    density = float(preset.traffic)
    for axis in (0, 1):
        for line in layout.lines:
            for direction in (1, -1):
                d = dirs[axis] * direction
                right = np.array([d[1], -d[0]])
                base = (np.array([lo, line]) if axis == 0 else np.array([line, lo])) if direction > 0 else \
                    (np.array([hi, line]) if axis == 0 else np.array([line, hi]))
                # vehicles in the inner lane
                for _ in range(rng.poisson(span / 35 * density)):
                    name = rng.choice(["car"] * 10 + ["truck", "bus", "bus", "trailer"])
                    p = O.VEHICLES[name](rng)
                    tr = _line_track(base + right * INNER_LANE, d, span, rng.uniform(6, 12), times[0],
                                     s_start=rng.uniform(0, span))
                    try_add(name, p, tr, 5.0 if name == "car" else 8.0)
                # cyclists in the curb strip where nobody parks
                side = 1 if direction > 0 else -1
                if not layout.parking.get((axis, int(round(line / layout.block)), -side), True):
                    for _ in range(rng.poisson(span / 120 * density)):
                        tr = _line_track(base + right * CURB, d, span, rng.uniform(3.5, 6.0), times[0],
                                         s_start=rng.uniform(0, span))
                        try_add("cyclist", O.cyclist(rng), tr, 1.5)
                # pedestrians on both sidewalks, walking either way
                for _ in range(rng.poisson(span / 18 * density)):
                    off = ROAD_HALF + rng.uniform(1.3, SIDEWALK - 0.4)
                    tr = _line_track(base + right * off, d, span, rng.uniform(0.9, 1.6), times[0],
                                     s_start=rng.uniform(0, span))
                    try_add("pedestrian", O.pedestrian(rng), tr, 0.7)
    # pedestrians crossing in front of the waiting ego, right to left
    for t_stop, t_go, jpos, hin in stops:
        din = [np.array(v, dtype=float) for v in ([1, 0], [0, 1], [-1, 0], [0, -1])][hin]
        rin = np.array([din[1], -din[0]])
        centre = jpos - din * (ROAD_HALF + SIDEWALK / 2)
        for k in range(rng.integers(1, 4)):
            start = centre + rin * (ROAD_HALF + 1.5) + din * rng.uniform(-1.2, 1.2)
            walk = 2 * ROAD_HALF + 3.0
            speed = rng.uniform(1.1, 1.6)
            t0 = t_stop + rng.uniform(0.0, max(t_go - t_stop - (ROAD_HALF + 1.5 - OUTER_LANE + 2) / speed, 0.1))
            tr = _line_track(start, -rin, walk, speed, t0)
            try_add("pedestrian", O.pedestrian(rng), tr, 0.5)
    # other crossings at random junctions, at random times
    for _ in range(int(rng.poisson(12 * density))):
        j = rng.integers(0, layout.n + 1, 2) * layout.block
        axis = int(rng.integers(2))
        sgn = rng.choice([-1, 1])
        d = dirs[axis]
        n_ = np.array([d[1], -d[0]])
        start = j + d * sgn * (ROAD_HALF + SIDEWALK / 2) - n_ * (ROAD_HALF + 1.5)
        tr = _line_track(start, n_, 2 * ROAD_HALF + 3.0, rng.uniform(1.0, 1.6),
                         times[0] + rng.uniform(-10, times[-1]))
        try_add("pedestrian", O.pedestrian(rng), tr, 0.5)
    return accepted
