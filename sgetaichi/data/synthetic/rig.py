"""Sensor rigs like the real benchmarks': nuScenes (6 cameras, 32-beam LiDAR) and Waymo (5 cameras).

Intrinsics are defined at the real sensor's image size from its horizontal
field of view, then scaled to the configured size (as resizing the real
images would). ``cam_to_ego`` maps OpenCV camera axes (x right, y down,
z forward) into the ego frame (x forward, y left, z up).
"""
from __future__ import annotations

import numpy as np

from ..records import CameraCalib

# name, yaw deg, x, y, z (metres, ego frame), horizontal fov deg
NUSCENES_CAMERAS = (
    ("CAM_FRONT", 0.0, 1.70, 0.00, 1.51, 70.0),
    ("CAM_FRONT_RIGHT", -55.0, 1.55, -0.49, 1.50, 70.0),
    ("CAM_FRONT_LEFT", 55.0, 1.52, 0.49, 1.51, 70.0),
    ("CAM_BACK", 180.0, 0.03, 0.00, 1.57, 110.0),
    ("CAM_BACK_LEFT", 110.0, 1.04, 0.48, 1.49, 70.0),
    ("CAM_BACK_RIGHT", -110.0, 1.06, -0.47, 1.50, 70.0),
)
NUSCENES_REF_SIZE = (1600, 900)
WAYMO_CAMERAS = (
    ("FRONT", 0.0, 1.54, 0.00, 2.12, 50.4),
    ("FRONT_LEFT", 45.0, 1.50, 0.10, 2.12, 50.4),
    ("FRONT_RIGHT", -45.0, 1.50, -0.10, 2.12, 50.4),
    ("SIDE_LEFT", 90.0, 1.43, 0.11, 2.11, 50.4),
    ("SIDE_RIGHT", -90.0, 1.43, -0.11, 2.11, 50.4),
)
WAYMO_REF_SIZE = (1920, 1280)

# LiDAR: position on the roof, yaw of its x axis in the ego frame (nuScenes' LIDAR_TOP x points right),
# beams, elevation range in degrees
LIDARS = {
    "nuscenes": dict(xyz=(0.94, 0.0, 1.84), yaw_deg=-90.0, beams=32, elev=(-30.0, 10.0), max_range=70.0),
    "waymo": dict(xyz=(1.43, 0.0, 2.18), yaw_deg=0.0, beams=64, elev=(-17.6, 2.4), max_range=75.0),
}


def cam_to_ego(yaw_deg: float, xyz) -> np.ndarray:
    """(4, 4) float64: a level camera at ``xyz`` looking along ego heading ``yaw_deg``."""
    a = np.deg2rad(yaw_deg)
    fwd = np.array([np.cos(a), np.sin(a), 0.0])
    right = np.array([np.sin(a), -np.cos(a), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = right, down, fwd
    m[:3, 3] = xyz
    return m


def camera_rig(dataset: str, image_size) -> list:
    """list[CameraCalib] in the dataset's rig order, intrinsics scaled to ``image_size`` (W, H)."""
    specs, (rw, rh) = (WAYMO_CAMERAS, WAYMO_REF_SIZE) if dataset == "waymo" else (NUSCENES_CAMERAS, NUSCENES_REF_SIZE)
    W, H = (int(v) for v in image_size)
    out = []
    for name, yaw, x, y, z, fov in specs:
        f = rw / 2 / np.tan(np.deg2rad(fov) / 2)
        K = np.array([[f * W / rw, 0, W / 2], [0, f * H / rh, H / 2], [0, 0, 1.0]])
        out.append(CameraCalib(name, K, cam_to_ego(yaw, (x, y, z)), W, H))
    return out


def lidar_to_ego(dataset: str) -> np.ndarray:
    spec = LIDARS["waymo" if dataset == "waymo" else "nuscenes"]
    a = np.deg2rad(spec["yaw_deg"])
    m = np.eye(4)
    m[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    m[:3, 3] = spec["xyz"]
    return m
