"""Depth supervision from LiDAR: sparse depth maps and the masked L1 depth loss (pure torch).

The depth loss compares the rendered expected depth (``render_depth(...,
expected=True)``, usually at 1/4 of the image resolution) with a sparse LiDAR
depth map of the same size, in which 0 means "no LiDAR return in this cell".
"""
from __future__ import annotations

import torch

from .cameras import Cameras
from ._checks import validate_tensor


def depth_l1(expected_depth: torch.Tensor, alpha: torch.Tensor, lidar_depth: torch.Tensor,
             min_alpha: float = 1e-5, depth_range=(1.0, 60.0)) -> torch.Tensor:
    """Mean absolute depth error over the pixels that have a usable LiDAR return.

    Args:
        expected_depth: (..., H, W) rendered expected depth in metres.
        alpha: (..., H, W) rendered accumulated alpha (same shape).
        lidar_depth: (..., H, W) LiDAR depth in metres, 0 where there is no return.
        min_alpha: pixels with ``alpha <= min_alpha`` (nothing rendered) are left out.
        depth_range: (lo, hi) metres; only pixels with ``lo <= lidar_depth <= hi`` count
            (and always ``lidar_depth > 0``).

    Returns:
        A scalar tensor: ``sum(|ED - D| over the mask) / count``, or 0 (still attached to
        the graph of ``expected_depth``) when no pixel qualifies.
    """
    if not isinstance(expected_depth, torch.Tensor) or expected_depth.dim() < 2:
        got = tuple(expected_depth.shape) if isinstance(expected_depth, torch.Tensor) else type(expected_depth).__name__
        raise ValueError(f"expected_depth must be a tensor of shape (..., H, W), got {got}")
    shape = tuple(expected_depth.shape)
    validate_tensor(expected_depth, "expected_depth", shape)
    validate_tensor(alpha, "alpha", shape, expected_depth.dtype, expected_depth.device)
    validate_tensor(lidar_depth, "lidar_depth", shape, device=expected_depth.device)
    lo, hi = (float(v) for v in depth_range)
    if not lo < hi:
        raise ValueError(f"depth_range must be (lo, hi) with lo < hi, got {depth_range!r}")
    if not min_alpha >= 0:
        raise ValueError(f"min_alpha must be >= 0, got {min_alpha!r}")
    lidar = lidar_depth.to(expected_depth.dtype)
    mask = (lidar > 0) & (lidar >= lo) & (lidar <= hi) & (alpha.detach() > min_alpha)
    err = torch.where(mask, (expected_depth - lidar).abs(), torch.zeros_like(expected_depth))
    return err.sum() / mask.sum().clamp_min(1)


def lidar_depth_map(points_cam, intrinsics: torch.Tensor, width: int, height: int,
                    downsample: int = 4) -> torch.Tensor:
    """Sparse LiDAR depth maps, one per camera, at ``1 / downsample`` of the image resolution.

    Args:
        points_cam: LiDAR points in each camera's frame (OpenCV axes), metres: a tensor
            (N, P, 3), or a list of N tensors (P_i, 3).
        intrinsics: (N, 3, 3) full-resolution pinhole intrinsics.
        width, height: full-resolution image size in pixels.
        downsample: positive integer factor; the maps are ``(round(H / d), round(W / d))``,
            the size of ``Cameras.scaled(1 / d)``.

    Returns:
        (N, H', W') depth maps: the smallest camera depth z of the points whose projection
        ``(fx X / Z + cx, fy Y / Z + cy) / d`` falls in the cell, 0 where no point falls.
        Points with z <= 0 or outside the image are ignored.
    """
    if not isinstance(downsample, int) or isinstance(downsample, bool) or downsample < 1:
        raise ValueError(f"downsample must be a positive integer, got {downsample!r}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"width and height must be positive, got {width} x {height}")
    validate_tensor(intrinsics, "intrinsics", (None, 3, 3))
    n = intrinsics.shape[0]
    if isinstance(points_cam, torch.Tensor):
        validate_tensor(points_cam, "points_cam", (n, None, 3), device=intrinsics.device)
        clouds = list(points_cam.unbind(0))
    else:
        if len(points_cam) != n:
            raise ValueError(f"points_cam holds {len(points_cam)} clouds but intrinsics has {n} cameras")
        clouds = [validate_tensor(p, f"points_cam[{i}]", (None, 3), device=intrinsics.device)
                  for i, p in enumerate(points_cam)]
    w_out, h_out = round(width / downsample), round(height / downsample)
    dtype = intrinsics.dtype
    out = torch.full((n, h_out * w_out), float("inf"), dtype=dtype, device=intrinsics.device)
    for c, pts in enumerate(clouds):
        pts = pts.to(dtype)
        z = pts[:, 2]
        front = z > 0
        zs = torch.where(front, z, torch.ones_like(z))
        k = intrinsics[c]
        u = torch.floor((k[0, 0] * pts[:, 0] / zs + k[0, 2]) / downsample)
        v = torch.floor((k[1, 1] * pts[:, 1] / zs + k[1, 2]) / downsample)
        keep = front & (u >= 0) & (u < w_out) & (v >= 0) & (v < h_out)
        cell = (v[keep] * w_out + u[keep]).long()
        out[c].scatter_reduce_(0, cell, z[keep], reduce="amin", include_self=True)
    out = torch.where(torch.isinf(out), torch.zeros_like(out), out)
    return out.reshape(n, h_out, w_out)


def lidar_depth_map_from_world(points: torch.Tensor, cameras: Cameras, downsample: int = 4) -> torch.Tensor:
    """:func:`lidar_depth_map` for one world-frame cloud (P, 3) seen by every camera: (N, H', W')."""
    validate_tensor(points, "points", (None, 3), device=cameras.device)
    return lidar_depth_map(cameras.to_camera(points.to(cameras.dtype)), cameras.intrinsics, cameras.width,
                           cameras.height, downsample)
