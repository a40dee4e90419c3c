"""Ground truth on the voxel grid, ego frame: what occupies each voxel, and which voxels rays observe.

``voxelize``: a voxel belongs to a primitive if any of its sub x sub x sub
sample points lies inside it (things win over stuff, then the lower primitive
index); the voxel layer holding z = 0 takes the ground's kind where no
primitive is. ``observe``: 3D DDA (Amanatides & Woo) along each ray, marking
every voxel it passes through up to and including the first occupied one, and
nothing beyond a per-ray distance (a ray without a return marks nothing).
Both are Taichi kernels with numpy twins (``_voxelize_reference``,
``_observe_reference``) for the tests.
"""

import numpy as np

import engine
from engine._runtime import ti  # Taichi, or the fork in use

from .kinds import KIND
from .world import BOX, CYLINDER, FrameWorld

_NONE = -1


def grid_shape(grid_range, voxel_size) -> tuple:
    return tuple(int(round((grid_range[i + 3] - grid_range[i]) / voxel_size)) for i in range(3))


@ti.func
def _inside(p, shape: ti.i32, c, h, cs: ti.f32, sn: ti.f32) -> ti.i32:
    q = p - c
    x = cs * q[0] + sn * q[1]
    y = -sn * q[0] + cs * q[1]
    z = q[2]
    res = 0
    if shape == BOX:
        if ti.abs(x) <= h[0] and ti.abs(y) <= h[1] and ti.abs(z) <= h[2]:
            res = 1
    elif shape == CYLINDER:
        if x * x + y * y <= h[0] * h[0] and ti.abs(z) <= h[2]:
            res = 1
    else:
        if (x / h[0]) ** 2 + (y / h[1]) ** 2 + (z / h[2]) ** 2 <= 1.0:
            res = 1
    return res


@ti.kernel
def _scatter_kernel(prim_f: ti.types.ndarray(dtype=ti.f32, ndim=2), prim_i: ti.types.ndarray(dtype=ti.i32, ndim=2),
                    prio: ti.types.ndarray(dtype=ti.i32, ndim=1), key: ti.types.ndarray(dtype=ti.i32, ndim=3),
                    gp: ti.types.ndarray(dtype=ti.f32, ndim=1), sub: ti.i32):
    # gp: lo x, lo y, lo z, voxel size
    n = prim_f.shape[0]
    for k in range(n):
        c = ti.Vector([prim_f[k, 0], prim_f[k, 1], prim_f[k, 2]])
        h = ti.Vector([prim_f[k, 3], prim_f[k, 4], prim_f[k, 5]])
        cs, sn = prim_f[k, 6], prim_f[k, 7]
        ex = ti.abs(cs) * h[0] + ti.abs(sn) * h[1]
        ey = ti.abs(sn) * h[0] + ti.abs(cs) * h[1]
        e = ti.Vector([ex, ey, h[2]])
        lo = ti.Vector([0, 0, 0])
        hi = ti.Vector([0, 0, 0])
        for a in ti.static(range(3)):
            lo[a] = ti.max(ti.cast(ti.floor((c[a] - e[a] - gp[a]) / gp[3]), ti.i32), 0)
            hi[a] = ti.min(ti.cast(ti.floor((c[a] + e[a] - gp[a]) / gp[3]), ti.i32), key.shape[a] - 1)
        val = prio[k] * (1 << 24) + ((1 << 24) - 1 - k)
        for i in range(lo[0], hi[0] + 1):
            for j in range(lo[1], hi[1] + 1):
                for l in range(lo[2], hi[2] + 1):
                    got = 0
                    for s in range(sub * sub * sub):
                        sa, sb, sc = s % sub, (s // sub) % sub, s // (sub * sub)
                        p = ti.Vector([gp[0] + (i + (sa + 0.5) / sub) * gp[3],
                                       gp[1] + (j + (sb + 0.5) / sub) * gp[3],
                                       gp[2] + (l + (sc + 0.5) / sub) * gp[3]])
                        got = got | _inside(p, prim_i[k, 0], c, h, cs, sn)
                    if got:
                        ti.atomic_max(key[i, j, l], val)


def _priorities(fw: FrameWorld, thing_kinds) -> np.ndarray:
    return np.where(np.asarray(thing_kinds)[fw.prim_i[:, 1]], 2, 1).astype(np.int32)


def _decode(key: np.ndarray) -> np.ndarray:
    out = np.full(key.shape, _NONE, np.int32)
    hit = key >= 0
    out[hit] = (1 << 24) - 1 - (key[hit] & ((1 << 24) - 1))
    return out


def _ground_layer(fw: FrameWorld, grid_range, voxel_size, shape):
    """Index of the z layer holding the ground plane (or None) and the ground kind of each (X, Y) column."""
    zl = int(np.floor((0.0 - grid_range[2]) / voxel_size))
    xs = grid_range[0] + (np.arange(shape[0]) + 0.5) * voxel_size
    ys = grid_range[1] + (np.arange(shape[1]) + 0.5) * voxel_size
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    ex, ey, c, s = fw.ego_pose
    gx = ex + c * X - s * Y - fw.ground_origin[0]
    gy = ey + s * X + c * Y - fw.ground_origin[1]
    i = np.floor(gx / fw.ground_res).astype(np.int64)
    j = np.floor(gy / fw.ground_res).astype(np.int64)
    kinds = np.full(X.shape, KIND["terrain"], np.int16)
    ok = (i >= 0) & (i < fw.ground.shape[0]) & (j >= 0) & (j < fw.ground.shape[1])
    kinds[ok] = fw.ground[i[ok], j[ok]]
    return (zl if 0 <= zl < shape[2] else None), kinds


def voxelize(fw: FrameWorld, grid_range, voxel_size: float, thing_kinds, sub: int = 2):
    """What occupies each voxel of the ego-frame grid.

    Args:
        fw: the world at one time (ego frame).
        grid_range: (6,) metres xmin ymin zmin xmax ymax zmax; voxel_size metres.
        thing_kinds: (num_kinds,) bool, kinds that win over the others where they overlap.
        sub: sample points per axis and voxel.

    Returns: prim (X, Y, Z) int32 primitive index or -1; kind (X, Y, Z) int16 kind index or -1
    (empty), the ground layer included.
    """
    engine.ensure_init()
    shape = grid_shape(grid_range, voxel_size)
    key = np.full(shape, -1, np.int32)
    if len(fw.prim_f):
        gp = np.array([grid_range[0], grid_range[1], grid_range[2], voxel_size], np.float32)
        _scatter_kernel(np.ascontiguousarray(fw.prim_f), np.ascontiguousarray(fw.prim_i),
                        _priorities(fw, thing_kinds), key, gp, int(sub))
    prim = _decode(key)
    return prim, _kinds(fw, prim, grid_range, voxel_size)


def _kinds(fw, prim, grid_range, voxel_size):
    kind = np.full(prim.shape, -1, np.int16)
    occ = prim >= 0
    kind[occ] = fw.prim_i[prim[occ], 1]
    zl, gk = _ground_layer(fw, grid_range, voxel_size, prim.shape)
    if zl is not None:
        layer = kind[:, :, zl]
        empty = layer < 0
        layer[empty] = gk[empty]
    return kind


def _voxelize_reference(fw: FrameWorld, grid_range, voxel_size: float, thing_kinds, sub: int = 2):
    """numpy twin of :func:`voxelize` (every sample point against every primitive)."""
    shape = grid_shape(grid_range, voxel_size)
    lo = np.asarray(grid_range[:3], np.float64)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    offs = (np.stack(np.meshgrid(*[np.arange(sub)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) / sub
    pts = lo + (idx[:, None, :] + offs[None]) * voxel_size          # (V, S, 3)
    prio = _priorities(fw, thing_kinds)
    best = np.full(len(idx), -1, np.int64)
    for k, (f, i) in enumerate(zip(fw.prim_f.astype(np.float64), fw.prim_i)):
        q = pts - f[:3]
        x = f[6] * q[..., 0] + f[7] * q[..., 1]
        y = -f[7] * q[..., 0] + f[6] * q[..., 1]
        z = q[..., 2]
        h = f[3:6]
        if i[0] == BOX:
            ins = (np.abs(x) <= h[0]) & (np.abs(y) <= h[1]) & (np.abs(z) <= h[2])
        elif i[0] == CYLINDER:
            ins = (x * x + y * y <= h[0] ** 2) & (np.abs(z) <= h[2])
        else:
            ins = (x / h[0]) ** 2 + (y / h[1]) ** 2 + (z / h[2]) ** 2 <= 1
        val = prio[k] * (1 << 24) + ((1 << 24) - 1 - k)
        best = np.where(ins.any(1), np.maximum(best, val), best)
    prim = _decode(best.reshape(shape).astype(np.int64))
    return prim, _kinds(fw, prim, grid_range, voxel_size)


@ti.kernel
def _observe_kernel(orig: ti.types.ndarray(dtype=ti.f32, ndim=2), dirs: ti.types.ndarray(dtype=ti.f32, ndim=2),
                    tmax: ti.types.ndarray(dtype=ti.f32, ndim=1), occ: ti.types.ndarray(dtype=ti.u8, ndim=3),
                    mask: ti.types.ndarray(dtype=ti.u8, ndim=3), gp: ti.types.ndarray(dtype=ti.f32, ndim=1)):
    # gp: lo xyz, hi xyz, voxel size
    for r in range(dirs.shape[0]):
        o = ti.Vector([orig[r, 0], orig[r, 1], orig[r, 2]])
        d = ti.Vector([dirs[r, 0], dirs[r, 1], dirs[r, 2]])
        # clip the ray to the grid box
        t0, t1 = 0.0, tmax[r]
        for a in ti.static(range(3)):
            if ti.abs(d[a]) < 1e-12:
                if o[a] < gp[a] or o[a] > gp[a + 3]:
                    t1 = -1.0
            else:
                ta = (gp[a] - o[a]) / d[a]
                tb = (gp[a + 3] - o[a]) / d[a]
                t0 = ti.max(t0, ti.min(ta, tb))
                t1 = ti.min(t1, ti.max(ta, tb))
        if t0 <= t1:
            vs = gp[6]
            p = o + t0 * d
            idx = ti.Vector([0, 0, 0])
            step = ti.Vector([0, 0, 0])
            tnext = ti.Vector([0.0, 0.0, 0.0])
            tdel = ti.Vector([0.0, 0.0, 0.0])
            for a in ti.static(range(3)):
                idx[a] = ti.min(ti.max(ti.cast(ti.floor((p[a] - gp[a]) / vs), ti.i32), 0), occ.shape[a] - 1)
                if d[a] > 1e-12:
                    step[a] = 1
                    tnext[a] = (gp[a] + (idx[a] + 1) * vs - o[a]) / d[a]
                    tdel[a] = vs / d[a]
                elif d[a] < -1e-12:
                    step[a] = -1
                    tnext[a] = (gp[a] + idx[a] * vs - o[a]) / d[a]
                    tdel[a] = -vs / d[a]
                else:
                    tnext[a] = 1e30
                    tdel[a] = 1e30
            while True:
                mask[idx[0], idx[1], idx[2]] = ti.u8(1)
                if occ[idx[0], idx[1], idx[2]] != 0:
                    break
                a = 0
                if tnext[1] < tnext[a]:
                    a = 1
                if tnext[2] < tnext[a]:
                    a = 2
                tn = 0.0
                for b in ti.static(range(3)):
                    if a == b:
                        tn = tnext[b]
                if tn > t1:
                    break
                ok = True
                for b in ti.static(range(3)):
                    if a == b:
                        idx[b] += step[b]
                        tnext[b] += tdel[b]
                        if idx[b] < 0 or idx[b] >= occ.shape[b]:
                            ok = False
                if not ok:
                    break


def observe(occupied: np.ndarray, origins, dirs, tmax, grid_range, voxel_size: float,
            mask: np.ndarray | None = None) -> np.ndarray:
    """Voxels observed by rays: each ray marks the voxels it passes up to and including the first occupied
    one, and none beyond ``tmax``.

    Args:
        occupied: (X, Y, Z) bool/uint8.
        origins: (R, 3) or (3,) metres, ego frame; dirs: (R, 3) unit directions.
        tmax: (R,) metres along each ray (negative: the ray marks nothing), or a scalar.
        mask: optional (X, Y, Z) uint8 to add the marks into.

    Returns: (X, Y, Z) uint8 0/1.
    """
    engine.ensure_init()
    occ = np.ascontiguousarray(occupied, dtype=np.uint8)
    dirs = np.ascontiguousarray(dirs, np.float32)
    if dirs.ndim != 2 or dirs.shape[1] != 3:
        raise ValueError(f"observe: dirs must be (R, 3), got {dirs.shape}")
    if occ.ndim != 3:
        raise ValueError(f"observe: occupied must be (X, Y, Z), got {occ.shape}")
    orig = np.ascontiguousarray(np.broadcast_to(origins, dirs.shape), np.float32)
    tm = np.ascontiguousarray(np.broadcast_to(np.asarray(tmax, np.float32), (len(dirs),)))
    out = np.zeros(occ.shape, np.uint8) if mask is None else mask
    if out.shape != occ.shape or out.dtype != np.uint8:
        raise ValueError(f"observe: mask must be uint8 {occ.shape}, got {out.dtype} {out.shape}")
    gp = np.array([*grid_range, voxel_size], np.float32)
    if len(dirs):
        _observe_kernel(orig, dirs, tm, occ, out, gp)
    return out


def _observe_reference(occupied, origins, dirs, tmax, grid_range, voxel_size: float) -> np.ndarray:
    """Plain-python twin of :func:`observe` (float64 DDA, one ray at a time)."""
    occ = np.asarray(occupied).astype(bool)
    dirs = np.asarray(dirs, np.float64)
    orig = np.broadcast_to(np.asarray(origins, np.float64), dirs.shape)
    tm = np.broadcast_to(np.asarray(tmax, np.float64), (len(dirs),))
    lo, hi = np.asarray(grid_range[:3], float), np.asarray(grid_range[3:], float)
    out = np.zeros(occ.shape, np.uint8)
    for o, d, tmx in zip(orig, dirs, tm):
        t0, t1 = 0.0, tmx
        for a in range(3):
            if abs(d[a]) < 1e-12:
                if o[a] < lo[a] or o[a] > hi[a]:
                    t1 = -1.0
            else:
                ta, tb = (lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]
                t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        if t0 > t1:
            continue
        p = o + t0 * d
        idx = np.clip(np.floor((p - lo) / voxel_size).astype(int), 0, np.array(occ.shape) - 1)
        step = np.sign(d).astype(int) * (np.abs(d) > 1e-12)
        with np.errstate(divide="ignore"):
            tnext = np.where(step > 0, (lo + (idx + 1) * voxel_size - o) / d,
                             np.where(step < 0, (lo + idx * voxel_size - o) / d, np.inf))
            tdel = np.where(step != 0, voxel_size / np.abs(d), np.inf)
        while True:
            out[tuple(idx)] = 1
            if occ[tuple(idx)]:
                break
            a = int(np.argmin(tnext))
            if tnext[a] > t1:
                break
            idx[a] += step[a]
            tnext[a] += tdel[a]
            if idx[a] < 0 or idx[a] >= occ.shape[a]:
                break
    return out
