"""Write voxel volumes and Gaussian fields to .ply for inspection (through open3d).

The engine knows nothing of classes: labels are plain integers, and a palette
((L, 3) colours, uint8 or floats in [0, 1]) can be passed by the caller.
Without labels, colours come from a 3-component PCA of the features.

open3d is an optional dependency (the ``export`` extra) and is imported only
when a file is written.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .geometry import quaternion_to_rotation
from .grid import VoxelGrid

GREY = (0.6, 0.6, 0.6)


def _open3d():
    try:
        import open3d as o3d
    except (ImportError, OSError) as err:  # OSError: libusb-1.0 missing
        raise ImportError(
            "engine.export needs open3d: install the project's `export` extra "
            "(pip install -e '.[export]', which brings open3d) and the system library "
            "libusb-1.0 (Debian/Ubuntu: apt-get install libusb-1.0-0). "
            f"Import failed with: {err}"
        ) from err
    return o3d


def _np(x, name: str, dtype=None) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x)
    except Exception as err:
        raise TypeError(f"{name} must be a tensor or array, got {type(x).__name__}") from err
    return arr.astype(dtype) if dtype is not None else arr


def pca_colors(features) -> np.ndarray:
    """(N, 3) RGB in [0, 1] from the 3 leading principal components of (N, C) features.

    Each component is min-max scaled; fewer than 3 components leave the rest at 0.5.
    """
    f = _np(features, "features", np.float64)
    if f.ndim != 2:
        raise ValueError(f"features must have shape (N, C), got {f.shape}")
    rgb = np.full((len(f), 3), 0.5)
    if len(f) < 2:
        return rgb
    centred = f - f.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    proj = centred @ vt[:3].T
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    span = np.where(hi - lo > 1e-12, hi - lo, 1.0)
    rgb[:, :proj.shape[1]] = (proj - lo) / span
    return rgb


def palette_colors(labels, palette) -> np.ndarray:
    """(N, 3) RGB in [0, 1] of integer labels (N,) through a palette (L, 3), uint8 or [0, 1] floats."""
    lab = _np(labels, "labels").astype(np.int64).reshape(-1)
    pal = _np(palette, "palette")
    if pal.ndim != 2 or pal.shape[1] != 3:
        raise ValueError(f"palette must have shape (L, 3), got {pal.shape}")
    pal = pal / 255.0 if pal.dtype == np.uint8 or pal.max(initial=0) > 1.0 else pal.astype(np.float64)
    if lab.size and (lab.min() < 0 or lab.max() >= len(pal)):
        raise ValueError(f"labels must lie in [0, {len(pal) - 1}] for a palette of {len(pal)} colours, "
                         f"got [{lab.min()}, {lab.max()}]")
    return pal[lab]


def default_palette(n: int) -> np.ndarray:
    """(n, 3) distinct uint8 colours (golden-angle hues), for labels without a palette."""
    h = (np.arange(n) * 0.618033988749895) % 1.0
    k = (np.array([5.0, 3.0, 1.0])[None] + h[:, None] * 6.0) % 6.0
    rgb = 1.0 - 0.8 * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return (rgb * 255).astype(np.uint8)


def _colors(n, labels, palette, features, name):
    if labels is not None:
        lab = _np(labels, "labels").reshape(-1)
        if len(lab) != n:
            raise ValueError(f"labels must have {n} entries for the {name}, got {len(lab)}")
        pal = default_palette(int(lab.max(initial=0)) + 1) if palette is None else palette
        return palette_colors(lab, pal)
    if features is not None:
        f = _np(features, "features")
        if len(f) != n:
            raise ValueError(f"features must have {n} rows for the {name}, got {len(f)}")
        return pca_colors(f)
    return np.tile(np.asarray(GREY), (n, 1))


def _cube_mesh(centres: np.ndarray, size: float, colors: np.ndarray):
    """Vertices (8N, 3), triangles (12N, 3) and vertex colours of axis-aligned cubes."""
    corners = (np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)]) - 0.5) * size
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    verts = (centres[:, None, :] + corners[None]).reshape(-1, 3)
    tris = (faces[None] + 8 * np.arange(len(centres))[:, None, None]).reshape(-1, 3)
    return verts, tris, np.repeat(colors, 8, axis=0)


def _write_points(path, points, colors):
    o3d = _open3d()
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(points.astype(np.float64))
    pc.colors = o3d.utility.Vector3dVector(colors.astype(np.float64))
    if not o3d.io.write_point_cloud(str(path), pc):
        raise OSError(f"open3d could not write {path}")


def _write_mesh(path, verts, tris, colors):
    o3d = _open3d()
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(verts.astype(np.float64))
    mesh.triangles = o3d.utility.Vector3iVector(tris.astype(np.int32))
    mesh.vertex_colors = o3d.utility.Vector3dVector(colors.astype(np.float64))
    if not o3d.io.write_triangle_mesh(str(path), mesh):
        raise OSError(f"open3d could not write {path}")


def export_voxels(path, grid: VoxelGrid, *, occupancy=None, labels=None, features=None, threshold: float = 0.5,
                  free_label: int | None = None, palette=None, cubes: bool = False) -> int:
    """Write the selected voxels of a volume to ``path`` (.ply) and return how many.

    Args:
        grid: the volume's :class:`VoxelGrid`.
        occupancy: (X, Y, Z) values; voxels above ``threshold`` are kept.
        labels: (X, Y, Z) integer labels; voxels equal to ``free_label`` are dropped,
            and the rest are coloured through ``palette`` ((L, 3); default: distinct hues).
        features: (X, Y, Z, C) features; without labels, colour by a 3-component PCA
            (computed over the kept voxels).
        cubes: write a mesh of voxel cubes instead of a point cloud of voxel centres.

    At least one of ``occupancy`` and ``labels`` selects voxels; with both, a voxel
    must pass both tests.
    """
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"grid must be an engine.VoxelGrid, got {type(grid).__name__}")
    if occupancy is None and labels is None:
        raise ValueError("export_voxels needs occupancy or labels to choose voxels")
    keep = np.ones(grid.shape, dtype=bool)
    if occupancy is not None:
        occ = _np(occupancy, "occupancy")
        if occ.shape != grid.shape:
            raise ValueError(f"occupancy must have shape {grid.shape}, got {occ.shape}")
        keep &= occ > threshold
    if labels is not None:
        lab = _np(labels, "labels")
        if lab.shape != grid.shape:
            raise ValueError(f"labels must have shape {grid.shape}, got {lab.shape}")
        if free_label is not None:
            keep &= lab != free_label
    if features is not None:
        feats = _np(features, "features")
        if feats.shape[:3] != grid.shape or feats.ndim != 4:
            raise ValueError(f"features must have shape {grid.shape + ('C',)}, got {feats.shape}")
    idx = np.argwhere(keep)
    centres = np.asarray(grid.origin) + (idx + 0.5) * grid.voxel_size
    colors = _colors(len(idx), None if labels is None else lab[keep], palette,
                     None if features is None else feats[keep], "selected voxels")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if cubes:
        _write_mesh(path, *_cube_mesh(centres, grid.voxel_size, colors))
    else:
        _write_points(path, centres, colors)
    return len(idx)


def ellipsoid_mesh(means, scales, rotations, sigma: float = 2.0, resolution: int = 8):
    """Vertices (K * Vs, 3) and triangles of each Gaussian's ``sigma`` ellipsoid.

    A UV sphere of ``resolution`` rings is mapped by mu + sigma R S u. Returns
    (vertices, triangles, vertices per ellipsoid).
    """
    mu = _np(means, "means", np.float64)
    s = _np(scales, "scales", np.float64)
    r = quaternion_to_rotation(torch.as_tensor(_np(rotations, "rotations", np.float64))).numpy()
    n_ring = max(3, int(resolution))
    theta = np.linspace(0, np.pi, n_ring + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, 2 * n_ring, endpoint=False)
    ring = np.stack([np.sin(theta)[:, None] * np.cos(phi), np.sin(theta)[:, None] * np.sin(phi),
                     np.cos(theta)[:, None] * np.ones_like(phi)], axis=-1).reshape(-1, 3)
    unit = np.concatenate([[[0, 0, 1.0]], ring, [[0, 0, -1.0]]])
    nv, nphi = len(unit), len(phi)
    tris = []
    for j in range(nphi):  # caps
        tris.append([0, 1 + j, 1 + (j + 1) % nphi])
        last = 1 + (len(theta) - 1) * nphi
        tris.append([nv - 1, last + (j + 1) % nphi, last + j])
    for i in range(len(theta) - 1):
        for j in range(nphi):
            a, b = 1 + i * nphi + j, 1 + i * nphi + (j + 1) % nphi
            tris += [[a, a + nphi, b], [b, a + nphi, b + nphi]]
    tris = np.asarray(tris)
    verts = mu[:, None, :] + sigma * np.einsum("kij,kj,vj->kvi", r, s, unit)
    all_tris = (tris[None] + nv * np.arange(len(mu))[:, None, None]).reshape(-1, 3)
    return verts.reshape(-1, 3), all_tris, nv


def export_gaussians(path, means, scales=None, rotations=None, *, labels=None, features=None, palette=None,
                     ellipsoids: bool = False, sigma: float = 2.0, resolution: int = 8) -> int:
    """Write K Gaussians to ``path`` (.ply): centres as points, or ellipsoid meshes; returns K.

    Args:
        means: (K, 3) metres.  scales: (K, 3), rotations: (K, 4) wxyz (needed for ellipsoids).
        labels: (K,) integer labels coloured through ``palette``; else ``features``
            (K, C) coloured by PCA; else grey.
        ellipsoids: write each Gaussian's ``sigma``-sigma ellipsoid as a UV-sphere mesh.
    """
    mu = _np(means, "means", np.float64)
    if mu.ndim != 2 or mu.shape[1] != 3:
        raise ValueError(f"means must have shape (K, 3), got {mu.shape}")
    colors = _colors(len(mu), labels, palette, features, "Gaussians")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if ellipsoids:
        if scales is None or rotations is None:
            raise ValueError("export_gaussians(ellipsoids=True) needs scales and rotations")
        verts, tris, nv = ellipsoid_mesh(mu, scales, rotations, sigma, resolution)
        _write_mesh(path, verts, tris, np.repeat(colors, nv, axis=0))
    else:
        _write_points(path, mu, colors)
    return len(mu)


def export_field(path, field, **kwargs) -> int:
    """:func:`export_gaussians` of an :class:`engine.GaussianField` (features give the colours)."""
    kwargs.setdefault("features", field.features)
    return export_gaussians(path, field.means, field.scales, field.rotations, **kwargs)
