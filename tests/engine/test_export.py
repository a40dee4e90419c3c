"""engine.export: .ply files read back with open3d (counts, positions, colours)."""
import builtins
import os
import sys

import numpy as np
import pytest
import torch

from engine import VoxelGrid
from engine.export import ellipsoid_mesh, export_gaussians, export_voxels, pca_colors
from engine.geometry import quaternion_to_rotation, random_rotations

try:
    import open3d as o3d
except (ImportError, OSError) as err:  # not installed, or libusb-1.0 missing
    # CI sets SGETAICHI_REQUIRE_EXPORT=1: there the export tests must run, not skip.
    if os.environ.get("SGETAICHI_REQUIRE_EXPORT") == "1":
        raise
    pytest.skip(f"open3d (the export extra) cannot be imported: {err}", allow_module_level=True)

GRID = VoxelGrid((-1.0, 0.0, 2.0), 0.5, (4, 3, 2))


def test_voxels_by_label_with_palette(tmp_path):
    labels = torch.zeros(GRID.shape, dtype=torch.long)  # 0 = free
    labels[1, 2, 0] = 3
    labels[3, 0, 1] = 1
    palette = np.array([[0, 0, 0], [255, 0, 0], [0, 255, 0], [0, 0, 255]], dtype=np.uint8)
    n = export_voxels(tmp_path / "v.ply", GRID, labels=labels, free_label=0, palette=palette)
    assert n == 2
    pc = o3d.io.read_point_cloud(str(tmp_path / "v.ply"))
    pts, cols = np.asarray(pc.points), np.asarray(pc.colors)
    order = np.lexsort(pts.T[::-1])
    want = np.array([[-1 + 1.5 * 0.5, 0 + 2.5 * 0.5, 2 + 0.5 * 0.5], [-1 + 3.5 * 0.5, 0.25, 2 + 1.5 * 0.5]])
    np.testing.assert_allclose(pts[order], want, atol=1e-6)
    np.testing.assert_allclose(cols[order], [[0, 0, 1], [1, 0, 0]], atol=1e-3)


def test_voxels_by_occupancy_pca_and_cubes(tmp_path, gen, device):
    occ = torch.rand(GRID.shape, generator=gen)
    feats = torch.randn(*GRID.shape, 5, generator=gen)
    keep = occ > 0.3
    n = export_voxels(tmp_path / "o.ply", GRID, occupancy=occ.to(device), features=feats.to(device), threshold=0.3)
    assert n == int(keep.sum())
    pc = o3d.io.read_point_cloud(str(tmp_path / "o.ply"))
    pts = np.asarray(pc.points)
    want = GRID.centers(torch.float64)[keep].numpy()
    np.testing.assert_allclose(np.sort(pts, axis=0), np.sort(want, axis=0), atol=1e-6)
    cols = np.asarray(pc.colors)
    assert cols.min() >= 0 and cols.max() <= 1 and np.ptp(cols, axis=0).min() > 0.5
    n = export_voxels(tmp_path / "c.ply", GRID, occupancy=occ, threshold=0.3, cubes=True)
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "c.ply"))
    assert len(mesh.vertices) == 8 * n and len(mesh.triangles) == 12 * n
    np.testing.assert_allclose(np.asarray(mesh.vertices).min(axis=0), want.min(axis=0) - 0.25, atol=1e-6)


def test_gaussians_points_and_ellipsoids(tmp_path, gen, device):
    k = 5
    means = torch.randn(k, 3, generator=gen, dtype=torch.float64) * 3
    scales = 0.1 + torch.rand(k, 3, generator=gen, dtype=torch.float64)
    rot = random_rotations(k, gen, torch.float64)
    labels = torch.tensor([0, 1, 2, 1, 0])
    assert export_gaussians(tmp_path / "g.ply", means.to(device), labels=labels.to(device)) == k
    pc = o3d.io.read_point_cloud(str(tmp_path / "g.ply"))
    np.testing.assert_allclose(np.asarray(pc.points), means.numpy(), atol=1e-6)
    cols = np.asarray(pc.colors)
    np.testing.assert_allclose(cols[0], cols[4], atol=1e-6)
    assert np.abs(cols[0] - cols[1]).max() > 0.1

    export_gaussians(tmp_path / "e.ply", means.to(device), scales.to(device), rot.to(device),
                     features=torch.randn(k, 4, generator=gen).to(device),
                     ellipsoids=True, sigma=2.0, resolution=6)
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "e.ply"))
    verts = np.asarray(mesh.vertices).reshape(k, -1, 3)
    _, tris, nv = ellipsoid_mesh(means, scales, rot, 2.0, 6)
    assert verts.shape[1] == nv and len(mesh.triangles) == len(tris)
    # every vertex lies on its Gaussian's 2-sigma ellipsoid: |S^-1 R^T (v - mu)| = 2
    r = quaternion_to_rotation(rot).numpy()
    local = np.einsum("kji,kvj->kvi", r, verts - means.numpy()[:, None]) / scales.numpy()[:, None]
    np.testing.assert_allclose(np.linalg.norm(local, axis=-1), 2.0, atol=1e-5)


def test_pca_colors_follow_the_main_direction():
    t = np.linspace(-1, 1, 50)
    feats = np.stack([t, 0.01 * np.sin(9 * t), np.zeros_like(t)], axis=1) @ np.array(
        [[0.6, 0.8, 0.0], [-0.8, 0.6, 0.0], [0, 0, 1.0]])
    rgb = pca_colors(feats)
    assert rgb.shape == (50, 3)
    # the first component is monotone in t (up to the sign of the PCA axis)
    d = np.diff(rgb[:, 0])
    assert (d > 0).all() or (d < 0).all()


def test_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="occupancy"):
        export_voxels(tmp_path / "x.ply", GRID, occupancy=np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="occupancy or labels"):
        export_voxels(tmp_path / "x.ply", GRID)
    with pytest.raises(TypeError, match="grid"):
        export_voxels(tmp_path / "x.ply", (0, 0, 0), occupancy=np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="labels must lie"):
        export_voxels(tmp_path / "x.ply", GRID, labels=np.full(GRID.shape, 7), palette=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="scales and rotations"):
        export_gaussians(tmp_path / "x.ply", np.zeros((2, 3)), ellipsoids=True)


def test_missing_open3d_names_the_extra(tmp_path, monkeypatch):
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "open3d":
            raise ImportError("libusb-1.0.so.0: cannot open shared object file")
        return real_import(name, *args, **kwargs)

    monkeypatch.delitem(sys.modules, "open3d", raising=False)
    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(ImportError, match=r"export.*libusb"):
        export_gaussians(tmp_path / "x.ply", np.zeros((2, 3)))
