"""Sparse per-camera depth maps from LiDAR points."""
from __future__ import annotations

import numpy as np


def depth_map(points_ego: np.ndarray, cam_to_ego: np.ndarray, intrinsics: np.ndarray, height: int, width: int,
              min_depth: float = 0.1, max_depth: float | None = None) -> np.ndarray:
    """Project ego-frame points into one camera -> (H, W) float32 depth map.

    Args:
        points_ego: (P, 3) metres, ego frame.
        cam_to_ego: (4, 4) camera -> ego.
        intrinsics: (3, 3) pixels at the (H, W) image.
    Returns:
        (H, W) float32: the camera-z depth (metres) of the nearest point that lands
        in each pixel; 0 where no point lands. A point at image coordinates (x, y)
        falls in pixel (floor(x), floor(y)).
    """
    ego_to_cam = np.linalg.inv(cam_to_ego)
    p = points_ego @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
    z = p[:, 2]
    keep = z > min_depth
    if max_depth is not None:
        keep &= z < max_depth
    p, z = p[keep], z[keep]
    uv = p @ np.asarray(intrinsics, np.float64).T
    u = np.floor(uv[:, 0] / uv[:, 2]).astype(np.int64)
    v = np.floor(uv[:, 1] / uv[:, 2]).astype(np.int64)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u, v, z = u[inside], v[inside], z[inside]
    out = np.zeros((height, width), np.float32)
    order = np.argsort(-z, kind="stable")   # far first, so the nearest point is written last and wins
    out[v[order], u[order]] = z[order]
    return out
