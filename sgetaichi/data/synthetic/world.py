"""The world's data: object tracks, objects made of primitives, a scene, and its snapshot at one time.

Primitives are vertical-axis shapes (oriented box, vertical cylinder,
ellipsoid) in an object's local frame (x along the object's length, y left,
z up, origin on the ground under the object). The ground is the plane z = 0
whose kind comes from a 2D raster. Ego poses are planar (z = 0, yaw only), so
primitives stay vertical in the ego frame and the ground is z = 0 there too.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BOX, CYLINDER, ELLIPSOID = 0, 1, 2


@dataclass
class Track:
    """A planar trajectory: a polyline path and the distance along it as a function of time.

    path: (M, 2) metres, global; t_knots, s_knots: (K,) seconds / metres, s non-decreasing
    (linear in between, held constant outside). A track with a single path point is static
    with heading ``yaw``.
    """

    path: np.ndarray
    t_knots: np.ndarray
    s_knots: np.ndarray
    yaw: float = 0.0

    def __post_init__(self):
        self.path = np.asarray(self.path, dtype=np.float64).reshape(-1, 2)
        seg = np.diff(self.path, axis=0)
        self._s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        if len(seg):
            head = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
            self._head = np.concatenate([head, head[-1:]])
        self.t_knots = np.asarray(self.t_knots, dtype=np.float64)
        self.s_knots = np.asarray(self.s_knots, dtype=np.float64)

    @classmethod
    def static(cls, x: float, y: float, yaw: float) -> "Track":
        return cls(np.array([[x, y]]), np.array([0.0]), np.array([0.0]), float(yaw))

    @property
    def length(self) -> float:
        return float(self._s[-1])

    def distance(self, t) -> np.ndarray:
        return np.interp(t, self.t_knots, self.s_knots)

    def pose(self, t) -> np.ndarray:
        """(..., 3) x, y, yaw (metres, radians) at times ``t`` (seconds)."""
        t = np.asarray(t, dtype=np.float64)
        if len(self.path) == 1:
            out = np.empty(t.shape + (3,))
            out[..., 0], out[..., 1], out[..., 2] = self.path[0, 0], self.path[0, 1], self.yaw
            return out
        s = np.clip(self.distance(t), 0.0, self._s[-1])
        x = np.interp(s, self._s, self.path[:, 0])
        y = np.interp(s, self._s, self.path[:, 1])
        # heading of the segment the point lies on (piecewise constant, the path is dense)
        k = np.clip(np.searchsorted(self._s, s, side="right") - 1, 0, len(self._s) - 2)
        return np.stack([x, y, self._head[k]], axis=-1)

    def velocity(self, t, dt: float = 0.05) -> np.ndarray:
        """(..., 2) m/s, central difference (one-sided at the ends of the timed part)."""
        t = np.asarray(t, dtype=np.float64)
        ta = np.where(t >= self.t_knots[0], np.maximum(t - dt, self.t_knots[0]), t - dt)
        tb = np.where(t <= self.t_knots[-1], np.minimum(t + dt, self.t_knots[-1]), t + dt)
        tb = np.where(tb - ta < 1e-9, ta + dt, tb)
        a, b = self.pose(ta), self.pose(tb)
        return (b[..., :2] - a[..., :2]) / (tb - ta)[..., None]


@dataclass
class WorldObject:
    """One object of the world: its kind (for class and box), its parts and its track.

    parts_f: (P, 10) float: local centre xyz, half extents xyz, local yaw, albedo rgb (0..1)
    parts_i: (P, 2) int: shape (BOX/CYLINDER/ELLIPSOID), kind index
    """

    instance_id: int
    kind: int
    parts_f: np.ndarray
    parts_i: np.ndarray
    track: Track
    moving: bool = False

    def local_bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """(3,) centre, (3,) full size (length x, width y, height z) of the parts' local bounding box."""
        c, h, yaw = self.parts_f[:, :3], self.parts_f[:, 3:6], self.parts_f[:, 6]
        ca, sa = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
        ext = np.stack([ca * h[:, 0] + sa * h[:, 1], sa * h[:, 0] + ca * h[:, 1], h[:, 2]], axis=1)
        lo, hi = (c - ext).min(0), (c + ext).max(0)
        return (lo + hi) / 2, hi - lo


@dataclass
class SceneWorld:
    """A whole scene: ground raster, objects, the ego track, the keyframe times.

    ground: (Gx, Gy) uint8 kind indices; cell (i, j) covers
    [x0 + i res, x0 + (i+1) res) x [y0 + j res, ...).
    """

    ground: np.ndarray
    ground_origin: tuple
    ground_res: float
    objects: list
    ego: Track
    times: np.ndarray                     # (F,) seconds from the scene start
    sun: np.ndarray                       # (3,) unit vector towards the sun, global
    info: dict = field(default_factory=dict)


@dataclass
class FrameWorld:
    """The world at one time, in the ego frame: what the ray caster and the voxelizer read.

    prim_f: (N, 13) float32: centre xyz, half extents xyz, cos yaw, sin yaw, bounding radius,
            albedo rgb; prim_i: (N, 3) int32: shape, kind, object index (into SceneWorld.objects).
    ego_pose: (4,) float64 x, y, cos yaw, sin yaw (ego to global).
    """

    prim_f: np.ndarray
    prim_i: np.ndarray
    ground: np.ndarray
    ground_origin: tuple
    ground_res: float
    ego_pose: np.ndarray
    sun_ego: np.ndarray


def ego_matrix(pose_xyyaw) -> np.ndarray:
    """(4, 4) float64 ego_to_global for a planar pose (x, y, yaw)."""
    x, y, yaw = (float(v) for v in pose_xyyaw)
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[0, 3], m[1, 3] = x, y
    return m


def frame_world(scene: SceneWorld, t: float, keep_radius: float = 150.0) -> FrameWorld:
    """Snapshot of ``scene`` at time ``t`` in the ego frame, objects beyond ``keep_radius`` dropped."""
    ex, ey, eyaw = scene.ego.pose(t)
    ce, se = np.cos(eyaw), np.sin(eyaw)
    rows_f, rows_i = [], []
    for oi, obj in enumerate(scene.objects):
        ox, oy, oyaw = obj.track.pose(t)
        dx, dy = ox - ex, oy - ey
        if dx * dx + dy * dy > keep_radius ** 2:
            continue
        # object origin and heading in the ego frame
        lx, ly, lyaw = ce * dx + se * dy, -se * dx + ce * dy, oyaw - eyaw
        c, s = np.cos(lyaw), np.sin(lyaw)
        p = obj.parts_f
        f = np.empty((len(p), 13))
        f[:, 0] = lx + c * p[:, 0] - s * p[:, 1]
        f[:, 1] = ly + s * p[:, 0] + c * p[:, 1]
        f[:, 2] = p[:, 2]
        f[:, 3:6] = p[:, 3:6]
        f[:, 6] = np.cos(lyaw + p[:, 6])
        f[:, 7] = np.sin(lyaw + p[:, 6])
        f[:, 8] = np.linalg.norm(p[:, 3:6], axis=1)
        f[:, 9:12] = p[:, 7:10]
        f[:, 12] = 0.0
        i = np.empty((len(p), 3), dtype=np.int64)
        i[:, :2] = obj.parts_i
        i[:, 2] = oi
        rows_f.append(f)
        rows_i.append(i)
    prim_f = np.concatenate(rows_f) if rows_f else np.zeros((0, 13))
    prim_i = np.concatenate(rows_i) if rows_i else np.zeros((0, 3), dtype=np.int64)
    sun = scene.sun
    sun_ego = np.array([ce * sun[0] + se * sun[1], -se * sun[0] + ce * sun[1], sun[2]])
    return FrameWorld(np.ascontiguousarray(prim_f, dtype=np.float32), np.ascontiguousarray(prim_i, dtype=np.int32),
                      scene.ground, scene.ground_origin, scene.ground_res,
                      np.array([ex, ey, ce, se]), sun_ego)
