"""Reading camera images and LiDAR point files, with clear errors."""
from __future__ import annotations

import os

import cv2
import numpy as np

from .errors import DatasetError


_JPEG_START, _JPEG_END = b"\xff\xd8", b"\xff\xd9"
_PNG_START, _PNG_END = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"
_TAIL = 1024     # bytes after the end marker still accepted (padding some writers add)


def check_image_bytes(data: bytes, path: str) -> None:
    """DatasetError naming ``path`` when a JPEG / PNG file's bytes end before the image does.

    libjpeg decodes a truncated JPEG with a warning on stderr ("Premature end of
    JPEG file") and grey rows where the data stops; OpenCV returns that image as
    if it were whole. A complete JPEG ends with the EOI marker (FF D9) and a
    complete PNG with its IEND chunk, so their absence from the tail is truncation.
    """
    if data[:2] == _JPEG_START:
        if data.rfind(_JPEG_END, max(0, len(data) - _TAIL)) < 0:
            raise DatasetError(f"{path}: JPEG file is truncated (no end-of-image marker; {len(data)} bytes)")
    elif data[:8] == _PNG_START:
        if data.rfind(_PNG_END, max(0, len(data) - _TAIL)) < 0:
            raise DatasetError(f"{path}: PNG file is truncated (no IEND chunk; {len(data)} bytes)")


def read_image(path: str, size=None) -> np.ndarray:
    """JPEG/PNG -> (H, W, 3) uint8 RGB. ``size`` = expected (width, height) or None.

    A missing, truncated (see :func:`check_image_bytes`) or undecodable file is a
    DatasetError naming it.
    """
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: image file not found")
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise DatasetError(f"{path}: image file cannot be read ({e.strerror or e})") from None
    check_image_bytes(data.tobytes(), path)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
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
