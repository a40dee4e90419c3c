"""Reading camera images and LiDAR point files, with clear errors."""
from __future__ import annotations

import os

import cv2
import numpy as np

from .errors import DatasetError


def read_image(path: str, size=None) -> np.ndarray:
    """JPEG/PNG -> (H, W, 3) uint8 RGB. ``size`` = expected (width, height) or None."""
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: image file not found")
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: image file is corrupt or not an image")
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise DatasetError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, the calibration says {size[0]}x{size[1]}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_points(path: str, columns: int) -> np.ndarray:
    """float32 binary point file with ``columns`` values per point -> (P, columns) float32."""
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: LiDAR file not found")
    raw = np.fromfile(path, dtype=np.float32)
    if columns <= 0 or raw.size % columns:
        raise DatasetError(f"{path}: LiDAR file holds {raw.size} floats, not a multiple of {columns} columns (truncated?)")
    pts = raw.reshape(-1, columns)
    if not np.isfinite(pts[:, :3]).all():
        raise DatasetError(f"{path}: LiDAR file holds non-finite coordinates")
    return pts


def points_to_ego(points: np.ndarray, lidar_to_ego: np.ndarray) -> np.ndarray:
    """(P, >=3) LiDAR-frame points -> (P, 3) float64 ego-frame points, metres."""
    p = np.asarray(points[:, :3], np.float64)
    return p @ lidar_to_ego[:3, :3].T + lidar_to_ego[:3, 3]
