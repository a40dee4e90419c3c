"""In-memory records that the synthetic world produces and the format writers consume.

A generated scene is a :class:`SceneRecord`: the static rig calibration and a
list of :class:`FrameRecord` keyframes. Writers turn it into the nuScenes /
Occ3D-nuScenes layout or the Occ3D-Waymo layout; readers never see these
classes (they read the files), so the files are the single source of truth.

Frames: ego frame as nuScenes (x forward, y left, z up), cameras OpenCV
(x right, y down, z forward); transforms are float64 4x4 named ``a_to_b``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class CameraCalib:
    """One camera of the rig."""

    name: str                 # e.g. "CAM_FRONT"
    intrinsics: np.ndarray    # (3, 3) float64, pixels
    cam_to_ego: np.ndarray    # (4, 4) float64
    width: int
    height: int


@dataclass
class ObjectBox:
    """One annotated object at one keyframe (a nuScenes sample_annotation)."""

    instance_id: int          # unique in its scene, persistent over time, >= 1
    class_id: int             # id in the scene's class table (a thing class)
    center: np.ndarray        # (3,) float64, global frame, metres (box centre)
    size: np.ndarray          # (3,) float64, (width, length, height) as nuScenes
    yaw: float                # radians about global z; heading of the length axis
    velocity: np.ndarray      # (3,) float64, global frame, m/s
    num_lidar_pts: int = 0


@dataclass
class FrameRecord:
    """One keyframe."""

    index: int                        # position in the scene, 0..T-1
    timestamp_us: int                 # microseconds
    ego_to_global: np.ndarray         # (4, 4) float64
    images: list                      # per camera (H, W, 3) uint8 RGB, rig order
    lidar_points: np.ndarray          # (P, 4) float32 in the LiDAR frame: x, y, z, intensity
    semantics: np.ndarray             # (X, Y, Z) uint8, class ids, free where empty
    instances: np.ndarray             # (X, Y, Z) uint16, 0 = no instance (stuff / free)
    mask_lidar: np.ndarray            # (X, Y, Z) uint8 0/1
    mask_camera: np.ndarray           # (X, Y, Z) uint8 0/1
    boxes: list = field(default_factory=list)   # list[ObjectBox]


@dataclass
class SceneRecord:
    """A generated scene: calibration plus keyframes in time order."""

    name: str                         # e.g. "scene-0001"
    cameras: list                     # list[CameraCalib], rig order
    lidar_to_ego: np.ndarray          # (4, 4) float64
    frames: list                      # list[FrameRecord]
    class_table: str = "occ3d_nuscenes"
    grid_range: tuple = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)   # metres, ego frame
    voxel_size: float = 0.4
    description: str = ""
