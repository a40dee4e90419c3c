"""Ray casting against the world's primitives and ground plane (Taichi), and the sensors built on it.

``cast_rays`` is the one kernel: for each ray (ego frame) it returns the
distance to the first surface, what was hit (a primitive index, GROUND or
NOTHING), the surface normal and, for the ground, its kind from the raster.
``_cast_rays_reference`` is the same function in numpy, for the tests.
Cameras and the LiDAR are thin layers over it.
"""

import numpy as np

import engine
from engine._runtime import ti  # Taichi, or the fork in use

from .kinds import KIND, KIND_ALBEDO
from .world import BOX, CYLINDER, FrameWorld

GROUND, NOTHING = -1, -2
_INF = 1e30
_EPS = 1e-4


@ti.func
def _hit_prim(o, d, shape: ti.i32, c, h, cs: ti.f32, sn: ti.f32):
    """First hit (t, local normal rotated back to ego) of the ray o + t d with one primitive; t = _INF if none."""
    # into the primitive's frame (rotation about z by -yaw)
    po = o - c
    lo = ti.Vector([cs * po[0] + sn * po[1], -sn * po[0] + cs * po[1], po[2]])
    ld = ti.Vector([cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], d[2]])
    t = _INF
    n = ti.Vector([0.0, 0.0, 0.0])
    if shape == BOX:
        tmin, tmax = -_INF, _INF
        axis, sgn = 0, 1.0
        ok = True
        for a in ti.static(range(3)):
            if ti.abs(ld[a]) < 1e-9:
                if ti.abs(lo[a]) > h[a]:
                    ok = False
            else:
                t1 = (-h[a] - lo[a]) / ld[a]
                t2 = (h[a] - lo[a]) / ld[a]
                near = ti.min(t1, t2)
                if near > tmin:
                    tmin = near
                    axis = a
                    sgn = -1.0 if ld[a] > 0 else 1.0
                tmax = ti.min(tmax, ti.max(t1, t2))
        if ok and tmin <= tmax and tmin > _EPS:
            t = tmin
            for a in ti.static(range(3)):
                if axis == a:
                    n[a] = sgn
    elif shape == CYLINDER:
        r = h[0]
        a2 = ld[0] * ld[0] + ld[1] * ld[1]
        b = lo[0] * ld[0] + lo[1] * ld[1]
        cc = lo[0] * lo[0] + lo[1] * lo[1] - r * r
        if a2 > 1e-12:
            disc = b * b - a2 * cc
            if disc >= 0:
                ts = (-b - ti.sqrt(disc)) / a2
                if ts > _EPS and ti.abs(lo[2] + ts * ld[2]) <= h[2]:
                    t = ts
                    n = ti.Vector([lo[0] + ts * ld[0], lo[1] + ts * ld[1], 0.0]) / r
        if ti.abs(ld[2]) > 1e-9:
            zc = h[2] if lo[2] > 0 else -h[2]
            tc = (zc - lo[2]) / ld[2]
            px, py = lo[0] + tc * ld[0], lo[1] + tc * ld[1]
            if tc > _EPS and tc < t and px * px + py * py <= r * r:
                t = tc
                n = ti.Vector([0.0, 0.0, 1.0 if zc > 0 else -1.0])
    else:  # ELLIPSOID
        so = lo / h
        sd = ld / h
        a2 = sd.dot(sd)
        b = so.dot(sd)
        cc = so.dot(so) - 1.0
        disc = b * b - a2 * cc
        if disc >= 0:
            te = (-b - ti.sqrt(disc)) / a2
            if te > _EPS:
                t = te
                p = lo + te * ld
                n = (p / (h * h)).normalized()
    # the normal back to the ego frame
    ne = ti.Vector([cs * n[0] - sn * n[1], sn * n[0] + cs * n[1], n[2]])
    return t, ne


@ti.kernel
def _cast_kernel(orig: ti.types.ndarray(dtype=ti.f32, ndim=2), dirs: ti.types.ndarray(dtype=ti.f32, ndim=2),
                 prim_f: ti.types.ndarray(dtype=ti.f32, ndim=2), prim_i: ti.types.ndarray(dtype=ti.i32, ndim=2),
                 cell_start: ti.types.ndarray(dtype=ti.i32, ndim=1), cell_list: ti.types.ndarray(dtype=ti.i32, ndim=1),
                 ground: ti.types.ndarray(dtype=ti.u8, ndim=2), gp: ti.types.ndarray(dtype=ti.f32, ndim=1),
                 out_t: ti.types.ndarray(dtype=ti.f32, ndim=1), out_id: ti.types.ndarray(dtype=ti.i32, ndim=1),
                 out_n: ti.types.ndarray(dtype=ti.f32, ndim=2), out_g: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    # gp: 0-3 ego x, y (relative to the raster origin), cos, sin; 4 raster res; 5 t_far; 6 terrain kind;
    # 7-8 cell grid origin x, y (ego frame); 9 cell size; 10-11 cells in x, y; 12 top of the highest primitive
    for r in range(orig.shape[0]):
        o = ti.Vector([orig[r, 0], orig[r, 1], orig[r, 2]])
        d = ti.Vector([dirs[r, 0], dirs[r, 1], dirs[r, 2]])
        best = gp[5]
        bid = NOTHING
        bn = ti.Vector([0.0, 0.0, 0.0])
        g = -1
        # the ground first: it bounds how far the walk through the cells must go
        if d[2] < -1e-9:
            tg = -o[2] / d[2]
            if tg > _EPS and tg < best:
                best = tg
                bid = GROUND
                bn = ti.Vector([0.0, 0.0, 1.0])
        t_end = best
        if d[2] > 1e-9:
            t_end = ti.min(t_end, (gp[12] - o[2]) / d[2])
        # 2D DDA over the cells the ray's footprint crosses (Amanatides & Woo)
        cs = gp[9]
        nx = ti.cast(gp[10], ti.i32)
        ny = ti.cast(gp[11], ti.i32)
        t0 = 0.0
        t1 = t_end
        for a in ti.static(range(2)):
            lo = gp[7 + a]
            hi = lo + cs * gp[10 + a]
            if ti.abs(d[a]) < 1e-9:
                if o[a] < lo or o[a] > hi:
                    t1 = -1.0
            else:
                ta = (lo - o[a]) / d[a]
                tb = (hi - o[a]) / d[a]
                t0 = ti.max(t0, ti.min(ta, tb))
                t1 = ti.min(t1, ti.max(ta, tb))
        if t0 <= t1:
            px = o[0] + t0 * d[0]
            py = o[1] + t0 * d[1]
            ix = ti.min(ti.max(ti.cast(ti.floor((px - gp[7]) / cs), ti.i32), 0), nx - 1)
            iy = ti.min(ti.max(ti.cast(ti.floor((py - gp[8]) / cs), ti.i32), 0), ny - 1)
            sx, sy = 0, 0
            tnx, tny, tdx, tdy = 1e30, 1e30, 1e30, 1e30
            if d[0] > 1e-9:
                sx, tnx, tdx = 1, (gp[7] + (ix + 1) * cs - o[0]) / d[0], cs / d[0]
            elif d[0] < -1e-9:
                sx, tnx, tdx = -1, (gp[7] + ix * cs - o[0]) / d[0], -cs / d[0]
            if d[1] > 1e-9:
                sy, tny, tdy = 1, (gp[8] + (iy + 1) * cs - o[1]) / d[1], cs / d[1]
            elif d[1] < -1e-9:
                sy, tny, tdy = -1, (gp[8] + iy * cs - o[1]) / d[1], -cs / d[1]
            t_cell = t0
            while t_cell <= ti.min(best, t1):
                c_id = ix * ny + iy
                for q in range(cell_start[c_id], cell_start[c_id + 1]):
                    k = cell_list[q]
                    c = ti.Vector([prim_f[k, 0], prim_f[k, 1], prim_f[k, 2]])
                    # bounding-sphere rejection before the exact test
                    oc = c - o
                    along = oc.dot(d)
                    rad = prim_f[k, 8]
                    if along + rad > 0 and oc.dot(oc) - along * along <= rad * rad and along - rad < best:
                        h = ti.Vector([prim_f[k, 3], prim_f[k, 4], prim_f[k, 5]])
                        t, n = _hit_prim(o, d, prim_i[k, 0], c, h, prim_f[k, 6], prim_f[k, 7])
                        if t < best:
                            best = t
                            bid = k
                            bn = n
                if tnx < tny:
                    t_cell = tnx
                    tnx += tdx
                    ix += sx
                else:
                    t_cell = tny
                    tny += tdy
                    iy += sy
                if ix < 0 or ix >= nx or iy < 0 or iy >= ny:
                    break
        if bid == GROUND:
            px, py = o[0] + best * d[0], o[1] + best * d[1]
            gx = gp[0] + gp[2] * px - gp[3] * py
            gy = gp[1] + gp[3] * px + gp[2] * py
            i = ti.cast(ti.floor(gx / gp[4]), ti.i32)
            j = ti.cast(ti.floor(gy / gp[4]), ti.i32)
            g = ti.cast(gp[6], ti.i32)
            if i >= 0 and i < ground.shape[0] and j >= 0 and j < ground.shape[1]:
                g = ti.cast(ground[i, j], ti.i32)
        out_t[r] = best if bid != NOTHING else _INF
        out_id[r] = bid
        out_g[r] = g
        for a in ti.static(range(3)):
            out_n[r, a] = bn[a]


CELL = 4.0    # metres: side of the 2D cells that bin primitives for the ray walk


def _cell_grid(prim_f: np.ndarray, cell: float = CELL):
    """Bin primitives by the cells their bounding circles overlap.

    Returns: (x0, y0, nx, ny) of the cell grid (ego frame), cell_start (nx ny + 1,) int32 and
    cell_list (pairs,) int32 primitive indices, cell-major (cell id = ix ny + iy).
    """
    c, r = prim_f[:, :2].astype(np.float64), prim_f[:, 8].astype(np.float64)
    lo = np.floor(((c - r[:, None]).min(0)) / cell) * cell
    hi = (c + r[:, None]).max(0)
    nx, ny = (int(v) for v in np.maximum(np.ceil((hi - lo) / cell), 1))
    i0 = np.clip(np.floor((c - r[:, None] - lo) / cell).astype(np.int64), 0, [nx - 1, ny - 1])
    i1 = np.clip(np.floor((c + r[:, None] - lo) / cell).astype(np.int64), 0, [nx - 1, ny - 1])
    wx, wy = i1[:, 0] - i0[:, 0] + 1, i1[:, 1] - i0[:, 1] + 1
    cnt = wx * wy
    prim = np.repeat(np.arange(len(c)), cnt)
    local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ix = i0[prim, 0] + local // wy[prim]
    iy = i0[prim, 1] + local % wy[prim]
    cid = ix * ny + iy
    order = np.argsort(cid, kind="stable")
    start = np.zeros(nx * ny + 1, np.int64)
    np.cumsum(np.bincount(cid, minlength=nx * ny), out=start[1:])
    return (float(lo[0]), float(lo[1]), nx, ny), start.astype(np.int32), prim[order].astype(np.int32)


def _params(fw: FrameWorld, t_far: float, grid, top: float) -> np.ndarray:
    x, y, c, s = fw.ego_pose
    return np.array([x - fw.ground_origin[0], y - fw.ground_origin[1], c, s, fw.ground_res, t_far,
                     KIND["terrain"], grid[0], grid[1], CELL, grid[2], grid[3], top], dtype=np.float32)


def cast_rays(fw: FrameWorld, origins, dirs, t_far: float = 200.0, prims: np.ndarray | None = None):
    """Cast rays into the frame's world.

    Args:
        fw: the world at one time, ego frame.
        origins, dirs: (R, 3) ray origins (metres) and unit directions, ego frame.
        t_far: rays hit nothing beyond this distance (metres).
        prims: optional (N',) indices of the primitives worth testing (a cull); all by default.

    Returns dict: t (R,) float32 metres (inf where nothing), id (R,) int32 primitive index,
        GROUND or NOTHING, normal (R, 3) float32, ground_kind (R,) int32 (-1 off the ground).
    """
    engine.ensure_init()
    dirs = np.ascontiguousarray(dirs, dtype=np.float32)
    if dirs.ndim != 2 or dirs.shape[1] != 3:
        raise ValueError(f"cast_rays: dirs must be (R, 3), got {dirs.shape}")
    if np.shape(origins) not in ((3,), dirs.shape):
        raise ValueError(f"cast_rays: origins must be (3,) or {dirs.shape}, got {np.shape(origins)}")
    if not (np.isfinite(dirs).all() and np.isfinite(origins).all()):
        raise ValueError("cast_rays: origins and dirs must be finite")
    origins = np.ascontiguousarray(np.broadcast_to(origins, dirs.shape), dtype=np.float32)
    sel = np.arange(len(fw.prim_f)) if prims is None else np.asarray(prims, dtype=np.int64)
    pf = np.ascontiguousarray(fw.prim_f[sel]) if len(sel) else np.zeros((1, 13), np.float32)
    pi = np.ascontiguousarray(fw.prim_i[sel]) if len(sel) else np.zeros((1, 3), np.int32)
    if not len(sel):   # a dummy primitive far below the ground keeps the kernel's shapes non-empty
        pf[0, 2], pf[0, 3:6], pf[0, 6], pf[0, 8] = -1e6, 1.0, 1.0, 1.0
    R = len(dirs)
    out_t = np.empty(R, np.float32)
    out_id = np.empty(R, np.int32)
    out_n = np.empty((R, 3), np.float32)
    out_g = np.empty(R, np.int32)
    if R:
        grid, start, plist = _cell_grid(pf)
        top = float((pf[:, 2] + pf[:, 5]).max()) + 0.1
        _cast_kernel(origins, dirs, pf, pi, start, plist, np.ascontiguousarray(fw.ground),
                     _params(fw, t_far, grid, top), out_t, out_id, out_n, out_g)
    out_t[out_id == NOTHING] = np.inf
    hit = out_id >= 0
    out_id[hit] = sel[out_id[hit]] if len(sel) else NOTHING
    return {"t": out_t, "id": out_id, "normal": out_n, "ground_kind": out_g}


def _cast_rays_reference(fw: FrameWorld, origins, dirs, t_far: float = 200.0):
    """numpy float64 twin of :func:`cast_rays` (all primitives, no cull); slow, for tests."""
    o = np.broadcast_to(np.asarray(origins, np.float64), np.shape(dirs))
    d = np.asarray(dirs, np.float64)
    R = len(d)
    best = np.full(R, t_far)
    bid = np.full(R, NOTHING)
    for k, (f, i) in enumerate(zip(fw.prim_f.astype(np.float64), fw.prim_i)):
        c, h, cs, sn = f[:3], f[3:6], f[6], f[7]
        po = o - c
        lo = np.stack([cs * po[:, 0] + sn * po[:, 1], -sn * po[:, 0] + cs * po[:, 1], po[:, 2]], 1)
        ld = np.stack([cs * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + cs * d[:, 1], d[:, 2]], 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            if i[0] == BOX:
                t1, t2 = (-h - lo) / ld, (h - lo) / ld
                near = np.nanmax(np.where(np.isfinite(t1), np.minimum(t1, t2), -np.inf), 1)
                far = np.nanmin(np.where(np.isfinite(t1), np.maximum(t1, t2), np.inf), 1)
                inside_par = np.all(np.isfinite(t1) | (np.abs(lo) <= h), 1)
                t = np.where(inside_par & (near <= far) & (near > _EPS), near, np.inf)
            elif i[0] == CYLINDER:
                r = h[0]
                a2 = ld[:, 0] ** 2 + ld[:, 1] ** 2
                b = lo[:, 0] * ld[:, 0] + lo[:, 1] * ld[:, 1]
                cc = lo[:, 0] ** 2 + lo[:, 1] ** 2 - r * r
                disc = b * b - a2 * cc
                ts = (-b - np.sqrt(np.maximum(disc, 0))) / a2
                side = (disc >= 0) & (a2 > 1e-12) & (ts > _EPS) & (np.abs(lo[:, 2] + ts * ld[:, 2]) <= h[2])
                t = np.where(side, ts, np.inf)
                zc = np.where(lo[:, 2] > 0, h[2], -h[2])
                tc = (zc - lo[:, 2]) / ld[:, 2]
                px, py = lo[:, 0] + tc * ld[:, 0], lo[:, 1] + tc * ld[:, 1]
                cap = (np.abs(ld[:, 2]) > 1e-9) & (tc > _EPS) & (px ** 2 + py ** 2 <= r * r)
                t = np.where(cap & (tc < t), tc, t)
            else:
                so, sd = lo / h, ld / h
                a2, b, cc = (sd * sd).sum(1), (so * sd).sum(1), (so * so).sum(1) - 1
                disc = b * b - a2 * cc
                te = (-b - np.sqrt(np.maximum(disc, 0))) / a2
                t = np.where((disc >= 0) & (te > _EPS), te, np.inf)
        better = t < best
        best[better], bid[better] = t[better], k
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -o[:, 2] / d[:, 2]
    g = (d[:, 2] < -1e-9) & (tg > _EPS) & (tg < best)
    best[g], bid[g] = tg[g], GROUND
    best[bid == NOTHING] = np.inf
    return {"t": best, "id": bid}


# ---------------------------------------------------------------- sensors


def pixel_rays(calib, stride: int = 1):
    """Unit ray directions (H', W', 3) in the ego frame of a camera's pixel centres (every ``stride``-th),
    the camera centre (3,) in the ego frame, and each ray's depth per metre along it (H', W')."""
    K = np.asarray(calib.intrinsics, np.float64)
    u = np.arange(stride / 2, calib.width, stride)
    v = np.arange(stride / 2, calib.height, stride)
    uu, vv = np.meshgrid(u, v)
    cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    cam /= np.linalg.norm(cam, axis=-1, keepdims=True)
    R = np.asarray(calib.cam_to_ego)[:3, :3]
    return cam @ R.T, np.asarray(calib.cam_to_ego)[:3, 3].copy(), cam[..., 2]


def cull_by_range(fw: FrameWorld, origin, max_range: float) -> np.ndarray:
    """Indices of primitives whose bounding sphere comes within ``max_range`` of ``origin`` (3,)."""
    c = fw.prim_f[:, :3].astype(np.float64) - np.asarray(origin, np.float64)
    return np.nonzero(np.linalg.norm(c, axis=1) - fw.prim_f[:, 8] < max_range)[0]


def _cull_for_camera(fw: FrameWorld, calib, t_far: float) -> np.ndarray:
    """Indices of primitives whose bounding sphere can meet the camera's horizontal field of view."""
    if not len(fw.prim_f):
        return np.zeros(0, np.int64)
    c = fw.prim_f[:, :3].astype(np.float64) - np.asarray(calib.cam_to_ego)[:3, 3]
    r = fw.prim_f[:, 8].astype(np.float64)
    fwd = np.asarray(calib.cam_to_ego)[:3, 2]
    dist = np.hypot(c[:, 0], c[:, 1])
    ang = np.arctan2(c[:, 1], c[:, 0]) - np.arctan2(fwd[1], fwd[0])
    ang = np.abs((ang + np.pi) % (2 * np.pi) - np.pi)
    half = np.arctan2(calib.width / 2, calib.intrinsics[0, 0])
    slack = np.arcsin(np.clip(r / np.maximum(dist, 1e-6), 0, 1))
    keep = ((ang <= half + slack + 0.02) | (dist <= r + 0.5)) & (dist - r < t_far)
    return np.nonzero(keep)[0]


def _hash_noise(p: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1) at points (..., 3) with lattice spacing ``scale`` metres."""
    q = p / scale
    i0 = np.floor(q).astype(np.int64)
    f = q - i0
    f = f * f * (3 - 2 * f)
    out = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                h = (i0[..., 0] + dx) * 73856093 ^ (i0[..., 1] + dy) * 19349663 ^ (i0[..., 2] + dz) * 83492791 ^ seed
                h = (h * 2654435761) & 0xFFFFFFFF
                val = ((h >> 8) & 0xFFFF) / 65536.0
                w = (f[..., 0] if dx else 1 - f[..., 0]) * (f[..., 1] if dy else 1 - f[..., 1]) * \
                    (f[..., 2] if dz else 1 - f[..., 2])
                out = out + w * val
    return out


def shade(fw: FrameWorld, origin, dirs, hit) -> np.ndarray:
    """(R, 3) float RGB in 0..1: albedo with texture noise, Lambert shading from the sun, a sky."""
    R = len(dirs)
    ids, t, n = hit["id"], hit["t"], hit["normal"].astype(np.float64)
    rgb = np.zeros((R, 3))
    p = origin + np.where(np.isfinite(t), t, 0.0)[:, None] * dirs
    ground = ids == GROUND
    obj = ids >= 0
    # ground: albedo of its kind, textured in global coordinates so it stays put as the ego moves
    x, y, c, s = fw.ego_pose
    gpos = np.stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1], np.zeros(R)], 1)
    gk = np.clip(hit["ground_kind"], 0, None)
    rgb[ground] = KIND_ALBEDO[gk[ground]]
    tex = np.ones(R)
    tex[ground] = 0.75 + 0.35 * _hash_noise(gpos[ground], 0.6, 1) + 0.15 * _hash_noise(gpos[ground], 0.12, 2)
    if obj.any():
        k = ids[obj]
        pf = fw.prim_f[k].astype(np.float64)
        rgb[obj] = pf[:, 9:12]
        rel = p[obj] - pf[:, :3]
        loc = np.stack([pf[:, 6] * rel[:, 0] + pf[:, 7] * rel[:, 1], -pf[:, 7] * rel[:, 0] + pf[:, 6] * rel[:, 1],
                        rel[:, 2] + pf[:, 2]], 1)
        seed = fw.prim_i[k, 2].astype(np.int64) * 7919
        tex[obj] = 0.8 + 0.3 * _hash_noise(loc + seed[:, None] % 1000, 0.4, 3)
        # building facades: rows of dark windows
        kinds = fw.prim_i[k, 1]
        bld = kinds == KIND["building"]
        if bld.any():
            lb = loc[bld]
            u = lb[:, 0] + lb[:, 1]
            win = (np.mod(u, 3.0) > 1.0) & (np.mod(lb[:, 2], 3.2) > 1.2) & (np.mod(lb[:, 2], 3.2) < 2.6) & \
                (np.abs(n[obj][bld, 2]) < 0.5) & (lb[:, 2] > 1.0)
            sub = rgb[obj]
            sb = sub[bld]
            sb[win] = np.array([0.20, 0.25, 0.32])
            sub[bld] = sb
            rgb[obj] = sub
    sun = fw.sun_ego
    lam = np.clip(n @ sun, 0, None)
    light = 0.38 + 0.7 * lam
    rgb = rgb * (tex * light)[:, None]
    # haze with distance, a sky with a horizon gradient
    haze = 1 - np.exp(-np.where(np.isfinite(t), t, 0) / 350.0)
    sky_col = np.array([0.62, 0.74, 0.90])
    rgb = rgb * (1 - haze[:, None]) + sky_col * haze[:, None]
    sky = ids == NOTHING
    up = np.clip(dirs[sky, 2], 0, 1)[:, None]
    rgb[sky] = sky_col * (1 - up) + np.array([0.30, 0.48, 0.82]) * up
    return np.clip(rgb, 0, 1)


def render_camera(fw: FrameWorld, calib, t_far: float = 250.0, seed: int = 0) -> dict:
    """Ray-cast one camera of the rig.

    Returns dict: rgb (H, W, 3) uint8; depth (H, W) float32 metres along the optical axis
    (inf for sky); id (H, W) int32 primitive index / GROUND / NOTHING; ground_kind (H, W) int32.
    """
    dirs, origin, zfac = pixel_rays(calib)
    H, W = dirs.shape[:2]
    flat = dirs.reshape(-1, 3)
    hit = cast_rays(fw, origin, flat, t_far, prims=_cull_for_camera(fw, calib, t_far))
    rgb = shade(fw, origin, flat, hit)
    # sensor noise, seeded per camera and frame
    rng = np.random.default_rng(seed)
    img = np.clip(rgb * 255 + rng.normal(0, 2.0, rgb.shape), 0, 255).astype(np.uint8).reshape(H, W, 3)
    depth = (hit["t"] * zfac.reshape(-1)).reshape(H, W).astype(np.float32)
    return {"rgb": img, "depth": depth, "id": hit["id"].reshape(H, W), "ground_kind": hit["ground_kind"].reshape(H, W)}


def camera_depth_at(fw: FrameWorld, calib, uv, t_far: float = 250.0) -> np.ndarray:
    """(P,) float32 ray-cast depth (metres along the optical axis, inf for sky) at sub-pixel image
    points ``uv`` (P, 2) of one camera (pixel (u, v) covers [u, u+1) x [v, v+1))."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    K = np.asarray(calib.intrinsics, np.float64)
    cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], -1)
    cam /= np.linalg.norm(cam, axis=-1, keepdims=True)
    M = np.asarray(calib.cam_to_ego, np.float64)
    hit = cast_rays(fw, M[:3, 3], cam @ M[:3, :3].T, t_far)
    return (hit["t"] * cam[:, 2]).astype(np.float32)


def lidar_rays(beams: int, azimuths: int, elev_range=(-30.0, 10.0)) -> np.ndarray:
    """(beams * azimuths, 3) unit directions in the LiDAR frame, beam-major, elevations in degrees."""
    el = np.deg2rad(np.linspace(elev_range[0], elev_range[1], beams))
    az = np.linspace(0, 2 * np.pi, azimuths, endpoint=False)
    E, A = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)


def mask_rays(grid_range, voxel_size: float, height: float, density: float = 2.0, top_deg: float = 10.0):
    """(R, 3) unit directions (LiDAR-centred, level) of the dense virtual sweep that stands in for
    Occ3D's accumulated LiDAR: elevations that meet the ground every ``voxel_size / density``
    metres out to the grid's farthest column, then evenly spaced elevations up to ``top_deg``,
    and azimuths ``voxel_size / density`` apart at that distance. ``height``: the sensor above ground.
    """
    step = voxel_size / density
    r_max = float(np.hypot(max(abs(grid_range[0]), abs(grid_range[3])), max(abs(grid_range[1]), abs(grid_range[4]))))
    # a ray meets the top of the ground voxel layer before the ground itself: aim far enough that
    # the entry points reach the grid's edge
    z_top = grid_range[2] + (np.floor(-grid_range[2] / voxel_size) + 1) * voxel_size
    r_far = r_max * height / (height - z_top) if height > z_top + 0.05 else r_max
    r = np.arange(step, r_far + step, step)
    ground_el = -np.arctan2(height, r)
    up_step = step / max(r_max / 2, 1.0)
    upper = np.arange(ground_el[-1] + up_step, np.deg2rad(top_deg) + 1e-9, up_step)
    el = np.concatenate([ground_el, upper])
    az = np.linspace(0, 2 * np.pi, int(np.ceil(2 * np.pi * r_max / step)), endpoint=False)
    E, A = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)


def camera_mask_rays(calib, grid_range, voxel_size: float, density: float = 2.0) -> np.ndarray:
    """(R, 3) unit ego-frame directions from a camera's centre for its visibility mask: the dense
    level sweep of :func:`mask_rays` at the camera's height, kept where it falls inside the image.
    Independent of the image size, so small rendered images still give dense masks."""
    M = np.asarray(calib.cam_to_ego, np.float64)
    K = np.asarray(calib.intrinsics, np.float64)
    top = np.rad2deg(np.arctan2(K[1, 2], K[1, 1])) + 1.0
    d = mask_rays(grid_range, voxel_size, M[2, 3], density, top)
    c = d @ M[:3, :3]                 # ego -> camera axes
    z = c[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * c[:, 0] / z + K[0, 2]
        v = K[1, 1] * c[:, 1] / z + K[1, 2]
    keep = (z > 1e-6) & (u >= 0) & (u < calib.width) & (v >= 0) & (v < calib.height)
    return np.ascontiguousarray(d[keep])


def lidar_sweep(fw: FrameWorld, lidar_to_ego, beams: int, azimuths: int, elev_range=(-30.0, 10.0),
                max_range: float = 80.0):
    """One LiDAR sweep.

    Returns: points (P, 4) float32 in the LiDAR frame (x, y, z, intensity 0..255), the hit
    primitive ids (P,) int32 (or GROUND), and the raw cast for every ray (dict of cast_rays,
    plus "dirs_ego" (R, 3) and "origin_ego" (3,)).
    """
    L = np.asarray(lidar_to_ego, np.float64)
    d_l = lidar_rays(beams, azimuths, elev_range)
    d_e = d_l @ L[:3, :3].T
    origin = L[:3, 3]
    hit = cast_rays(fw, origin, d_e, max_range, prims=cull_by_range(fw, origin, max_range))
    ok = np.isfinite(hit["t"]) & (hit["t"] > 0.5)
    t = hit["t"][ok].astype(np.float64)
    # intensity from the surface's brightness and the angle of incidence
    alb = np.full(ok.sum(), 0.3)
    ids = hit["id"][ok]
    o = ids >= 0
    alb[o] = fw.prim_f[ids[o], 9:12].mean(1)
    g = ids == GROUND
    alb[g] = KIND_ALBEDO[np.clip(hit["ground_kind"][ok][g], 0, None)].mean(1)
    cos = np.abs((hit["normal"][ok] * d_e[ok]).sum(1))
    inten = np.clip(255 * alb * (0.3 + 0.7 * cos), 0, 255)
    pts = np.concatenate([d_l[ok] * t[:, None], inten[:, None]], 1).astype(np.float32)
    hit["dirs_ego"], hit["origin_ego"] = d_e, origin
    return pts, ids.astype(np.int32), hit
