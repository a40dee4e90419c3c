"""Helpers the format writers share: validation of records, image and point-cloud files."""
from __future__ import annotations

import hashlib
import os

import cv2
import numpy as np

from ..errors import DatasetError
from ..poses import check_rigid


def token(*parts) -> str:
    """Deterministic 32-hex-digit nuScenes-style token from ``parts``."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def write_jpeg(path: str, rgb: np.ndarray, quality: int = 92) -> None:
    """(H, W, 3) uint8 RGB -> JPEG file."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{path}: image must be (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if not cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]):
        raise OSError(f"{path}: could not write JPEG")


def ring_index(points: np.ndarray) -> np.ndarray:
    """(P,) beam (ring) index of LiDAR points from their elevation angle.

    The synthetic LiDAR fires a fixed set of beam elevations, so the distinct
    elevations (rounded to 0.05 degrees) are the rings, numbered from the top.
    """
    if len(points) == 0:
        return np.zeros(0, np.float32)
    xy = np.hypot(points[:, 0], points[:, 1])
    elev = np.round(np.degrees(np.arctan2(points[:, 2], xy)) / 0.05).astype(np.int64)
    levels, inv = np.unique(-elev, return_inverse=True)
    return inv.astype(np.float32)


def validate_scene(scene) -> None:
    """Raise DatasetError if a SceneRecord is inconsistent (before any file is written)."""
    where = f"scene {scene.name}"
    if not scene.frames:
        raise DatasetError(f"{where}: has no frames")
    check_rigid(scene.lidar_to_ego, f"{where}: lidar_to_ego")
    for cam in scene.cameras:
        check_rigid(cam.cam_to_ego, f"{where}: {cam.name} cam_to_ego")
    shape = scene.frames[0].semantics.shape
    for f in scene.frames:
        w = f"{where}, frame {f.index}"
        check_rigid(f.ego_to_global, f"{w}: ego_to_global")
        if len(f.images) != len(scene.cameras):
            raise DatasetError(f"{w}: {len(f.images)} images for {len(scene.cameras)} cameras")
        for cam, img in zip(scene.cameras, f.images):
            if img.shape != (cam.height, cam.width, 3):
                raise DatasetError(f"{w}: {cam.name} image has shape {img.shape}, expected {(cam.height, cam.width, 3)}")
        for k in ("semantics", "instances", "mask_lidar", "mask_camera"):
            if getattr(f, k).shape != shape:
                raise DatasetError(f"{w}: {k} has shape {getattr(f, k).shape}, expected {shape}")
        if f.lidar_points.ndim != 2 or f.lidar_points.shape[1] != 4:
            raise DatasetError(f"{w}: lidar_points must be (P, 4), got {f.lidar_points.shape}")
    ts = [f.timestamp_us for f in scene.frames]
    if any(b <= a for a, b in zip(ts, ts[1:])):
        raise DatasetError(f"{where}: frame timestamps must increase")


def grid_dict(scene) -> dict:
    return {"range": [float(v) for v in scene.grid_range], "voxel_size": float(scene.voxel_size),
            "shape": [int(s) for s in scene.frames[0].semantics.shape]}
