"""A small hand-made SceneRecord with known answers, for tests of writers, readers and metrics.

Not the synthetic world (``sgetaichi.data.synthetic``): a flat road, one wall
across the road ahead, and ``num_cars`` box-shaped cars driving along x while
the ego drives and turns slowly. Voxel labels are exact: a voxel is a car's
if its centre lies inside the car's box (so boxes and instance ids agree by
construction), ground voxels (z index 0) are driveable surface, the wall is
manmade. Images are per-pixel noise in class-like colours (content is not
meaningful), the LiDAR returns are the centres of the occupied voxels in
mask_lidar, in the LiDAR frame.
"""
from __future__ import annotations

import numpy as np

from ..classes import get_table
from .poses import make_transform, yaw_quat
from .records import CameraCalib, FrameRecord, ObjectBox, SceneRecord


def _rig(width: int, height: int, n: int = 6, names=None) -> list:
    names = names or ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"][:n]
    yaws = [0.0, -np.pi / 3, np.pi / 3, np.pi, 2 * np.pi / 3, -2 * np.pi / 3][:n]
    f = width / (2 * np.tan(np.radians(35)))
    k = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    # OpenCV camera axes looking along ego +x: x_cam = -y_ego, y_cam = -z_ego, z_cam = x_ego
    base = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    cams = []
    for name, yaw in zip(names, yaws):
        rz = make_transform(yaw_quat(yaw), [0, 0, 0])[:3, :3]
        t = make_transform(rz @ base, rz @ np.array([1.0, 0.0, 1.6]))
        cams.append(CameraCalib(name, k.copy(), t, width, height))
    return cams


def make_toy_scene(name: str = "scene-toy", num_frames: int = 4, grid_shape=(20, 20, 8), voxel_size: float = 0.8,
                   image_size=(48, 32), num_cars: int = 2, seed: int = 0, num_cameras: int = 6,
                   class_table: str = "occ3d_nuscenes") -> SceneRecord:
    """A SceneRecord of ``num_frames`` keyframes on a ``grid_shape`` grid centred on the ego.

    Args:
        image_size: (width, height) of every camera.
    """
    rng = np.random.default_rng(seed)
    table = get_table(class_table)
    car = table.id_of("car") if class_table == "occ3d_nuscenes" else table.id_of("vehicle")
    road = table.id_of("driveable_surface") if class_table == "occ3d_nuscenes" else table.id_of("road")
    wall = table.id_of("manmade") if class_table == "occ3d_nuscenes" else table.id_of("building")
    X, Y, Z = grid_shape
    half = np.array([X, Y]) * voxel_size / 2
    grid_range = (-half[0], -half[1], -1.0, half[0], half[1], -1.0 + Z * voxel_size)
    axes = [grid_range[d] + (np.arange(grid_shape[d]) + 0.5) * voxel_size for d in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    cams = _rig(*image_size, n=num_cameras)
    lidar_to_ego = make_transform(yaw_quat(np.pi / 2), [0.9, 0.0, 1.8])
    frames = []
    for t in range(num_frames):
        ego = make_transform(yaw_quat(0.05 * t), [100.0 + 1.5 * t, 50.0 + 0.2 * t, 0.3])
        sem = np.full(grid_shape, table.free_class, np.uint8)
        inst = np.zeros(grid_shape, np.uint16)
        sem[:, :, 0] = road
        sem[int(X * 0.85), :, 1:Z // 2] = wall
        glob = centres @ ego[:3, :3].T + ego[:3, 3]
        boxes = []
        for c in range(num_cars):
            centre = np.array([100.0 + 2.0 * t + 3.0 * c, 50.0 + (-3.0 if c % 2 else 3.0), 0.3 + 0.8], float)
            yaw = 0.02 * t
            size = np.array([1.9, 4.2, 1.6])          # w, l, h
            local = (glob - centre) @ make_transform(yaw_quat(yaw), [0, 0, 0])[:3, :3]
            inside = (np.abs(local[..., 0]) <= size[1] / 2) & (np.abs(local[..., 1]) <= size[0] / 2) & \
                     (np.abs(local[..., 2]) <= size[2] / 2)
            sem[inside] = car
            inst[inside] = c + 1
            boxes.append(ObjectBox(c + 1, car, centre, size, yaw, np.array([4.0, 0.0, 0.0]), int(inside.sum())))
        occupied = sem != table.free_class
        mask_lidar = np.zeros(grid_shape, np.uint8)
        mask_lidar[:, :, : Z // 2 + 1] = 1
        mask_camera = mask_lidar.copy()
        mask_camera[: X // 4] = 0
        pts_ego = centres[occupied & (mask_lidar > 0)]
        inv = np.linalg.inv(lidar_to_ego)
        pts = pts_ego @ inv[:3, :3].T + inv[:3, 3]
        lidar = np.concatenate([pts, rng.uniform(0, 1, (len(pts), 1))], 1).astype(np.float32)
        images = [rng.integers(0, 256, (image_size[1], image_size[0], 3), dtype=np.uint8) for _ in cams]
        frames.append(FrameRecord(t, 1_000_000 + 500_000 * t, ego, images, lidar, sem, inst, mask_lidar, mask_camera,
                                  boxes))
    return SceneRecord(name, cams, lidar_to_ego, frames, class_table, tuple(float(v) for v in grid_range), voxel_size,
                       "toy scene")
