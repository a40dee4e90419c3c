"""LiDAR depth maps and the masked L1 depth loss."""
import math

import pytest
import torch

from engine import Cameras
from engine.losses import depth_l1, lidar_depth_map, lidar_depth_map_from_world

F64 = torch.float64


def test_depth_l1_hand_made():
    ed = torch.tensor([[[5.0, 10.0, 20.0], [30.0, 2.0, 7.0]]], dtype=F64, requires_grad=True)
    alpha = torch.tensor([[[0.9, 0.5, 1e-6], [0.8, 0.7, 0.6]]], dtype=F64)
    lidar = torch.tensor([[[6.0, 0.0, 25.0], [70.0, 0.5, 4.0]]], dtype=F64)
    # kept: (0,0) |5-6| = 1 and (1,2) |7-4| = 3; dropped: no return, alpha too low, beyond 60 m, nearer than 1 m
    loss = depth_l1(ed, alpha, lidar)
    assert float(loss.detach()) == pytest.approx(2.0)
    (g,) = torch.autograd.grad(loss, ed)
    want = torch.zeros_like(ed)
    want[0, 0, 0], want[0, 1, 2] = -0.5, 0.5
    torch.testing.assert_close(g, want)
    assert float(depth_l1(ed.detach(), alpha, lidar, depth_range=(0.1, 100.0))) == pytest.approx((1 + 40 + 1.5 + 3) / 4)


def test_depth_l1_without_valid_pixels_is_zero_and_differentiable():
    ed = torch.full((2, 3, 4), 5.0, requires_grad=True)
    loss = depth_l1(ed, torch.ones(2, 3, 4), torch.zeros(2, 3, 4))
    assert float(loss.detach()) == 0.0
    loss.backward()
    assert float(ed.grad.abs().max()) == 0.0


@pytest.mark.parametrize("kwargs, name", [
    (dict(alpha=torch.ones(2, 3)), "alpha"), (dict(lidar_depth=torch.ones(3, 4)), "lidar_depth"),
    (dict(depth_range=(5, 1)), "depth_range"), (dict(min_alpha=-1.0), "min_alpha"),
    (dict(expected_depth=torch.ones(4)), "expected_depth"),
])
def test_depth_l1_bad_inputs(kwargs, name):
    args = dict(expected_depth=torch.ones(3, 3), alpha=torch.ones(3, 3), lidar_depth=torch.ones(3, 3))
    args.update(kwargs)
    with pytest.raises((ValueError, TypeError), match=name):
        depth_l1(**args)


def _brute_force_map(points, k, width, height, d):
    w, h = round(width / d), round(height / d)
    out = [[0.0] * w for _ in range(h)]
    for x, y, z in points.tolist():
        if z <= 0:
            continue
        u, v = math.floor((k[0][0] * x / z + k[0][2]) / d), math.floor((k[1][1] * y / z + k[1][2]) / d)
        if 0 <= u < w and 0 <= v < h and (out[v][u] == 0.0 or z < out[v][u]):
            out[v][u] = z
    return torch.tensor(out, dtype=F64)


def test_lidar_depth_map_takes_the_minimum_per_cell():
    k = torch.tensor([[[10.0, 0, 8.0], [0, 10.0, 6.0], [0, 0, 1]]], dtype=F64)
    pts = torch.tensor([[0.0, 0.0, 5.0],    # image (8, 6) -> cell (4, 3) at d = 2
                        [0.05, 0.05, 4.0],  # image (8.125, 6.125) -> same cell, nearer
                        [0.0, 0.0, -3.0],   # behind the camera
                        [10.0, 0.0, 2.0],   # image x = 58: outside
                        [-1.4, -1.1, 2.0]], dtype=F64)  # image (1, 0.5) -> cell (0, 0)
    m = lidar_depth_map(pts[None], k, 16, 12, downsample=2)
    assert m.shape == (1, 6, 8)
    assert float(m[0, 3, 4]) == 4.0 and float(m[0, 0, 0]) == 2.0
    assert int((m > 0).sum()) == 2


def test_lidar_depth_map_equals_brute_force_on_random_clouds():
    gen = torch.Generator().manual_seed(0)
    k = torch.tensor([[[40.0, 0, 30.0], [0, 38.0, 21.0], [0, 0, 1]], [[30.0, 0, 33.0], [0, 31.0, 20.0], [0, 0, 1]]],
                     dtype=F64)
    clouds = [torch.randn(n, 3, generator=gen, dtype=F64) * torch.tensor([4.0, 2.0, 6.0], dtype=F64)
              + torch.tensor([0, 0, 5.0], dtype=F64) for n in (300, 170)]
    maps = lidar_depth_map(clouds, k, 61, 43, downsample=4)
    assert maps.shape == (2, 11, 15)
    for c in range(2):
        torch.testing.assert_close(maps[c], _brute_force_map(clouds[c], k[c].tolist(), 61, 43, 4))
    assert int((maps > 0).sum()) > 50


def test_lidar_depth_map_from_world_lines_up_with_scaled_cameras():
    a = math.radians(30.0)
    w2c = torch.eye(4, dtype=F64)[None].repeat(2, 1, 1)
    w2c[1, :3, :3] = torch.tensor([[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]], dtype=F64)
    w2c[1, :3, 3] = torch.tensor([0.5, 0.1, -0.2], dtype=F64)
    k = torch.tensor([[[50.0, 0, 40.0], [0, 50.0, 16.0], [0, 0, 1]]], dtype=F64).repeat(2, 1, 1)
    cams = Cameras(k, w2c, 80, 32)
    gen = torch.Generator().manual_seed(1)
    pts = torch.rand(500, 3, generator=gen, dtype=F64) * torch.tensor([8.0, 3.0, 20.0], dtype=F64) \
        - torch.tensor([4.0, 1.5, -2.0], dtype=F64)
    maps = lidar_depth_map_from_world(pts, cams, downsample=4)
    small = cams.scaled(0.25)
    assert maps.shape == (2, small.height, small.width)
    uv, z = small.project(pts)
    for c in range(2):
        inside = (z[c] > 0) & (uv[c, :, 0] >= 0) & (uv[c, :, 0] < small.width) & (uv[c, :, 1] >= 0) \
            & (uv[c, :, 1] < small.height)
        cells = uv[c, inside].floor().long()
        # every point lands in a filled cell whose depth is no larger than its own
        got = maps[c, cells[:, 1], cells[:, 0]]
        assert bool((got > 0).all()) and bool((got <= z[c, inside] + 1e-12).all())
        assert bool(torch.isin(maps[c][maps[c] > 0], z[c, inside]).all())


@pytest.mark.parametrize("kwargs, name", [
    (dict(downsample=0), "downsample"), (dict(downsample=1.5), "downsample"),
    (dict(points_cam=torch.zeros(2, 5, 3)), "points_cam"), (dict(points_cam=[torch.zeros(5, 2)]), "points_cam"),
    (dict(intrinsics=torch.zeros(1, 3)), "intrinsics"), (dict(width=0), "width"),
])
def test_lidar_depth_map_bad_inputs(kwargs, name):
    args = dict(points_cam=torch.zeros(1, 5, 3), intrinsics=torch.eye(3)[None], width=8, height=8, downsample=2)
    args.update(kwargs)
    with pytest.raises((ValueError, TypeError), match=name):
        lidar_depth_map(**args)
