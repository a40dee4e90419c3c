"""SceneRecords -> the Occ3D-Waymo / TrackOcc voxel layout plus a documented info file.

Layout under ``root``::

    <split_dir>/<sequence:03d>/<frame:03d>_04.npz    voxel labels (TrackOcc keys)
    <split_dir>/<sequence:03d>/images/<frame:03d>_<CAM>.jpg
    <split_dir>/<sequence:03d>/lidar/<frame:03d>.bin  float32 (P, 4) x, y, z, intensity, LiDAR frame
    waymo_infos_<split>.json                          the info file (see frame_info.py)

``split_dir`` is ``training`` / ``validation`` / ``testing`` for the splits
``train`` / ``val`` / ``test`` as in TrackOcc. Each npz holds ``semantics``
(uint8, Occ3D-Waymo ids, 15 = free), ``instances`` (uint16, 0 = none; only
Waymo thing classes vehicle, pedestrian, cyclist carry ids), ``mask_lidar``,
``mask_camera`` and ``infov`` (uint8 0/1). ``infov`` marks the voxels whose
centre projects into at least one camera. The info file keeps, per frame,
the camera images with their intrinsics and camera-to-ego transforms, the
LiDAR file with its LiDAR-to-ego transform, the ego-to-global pose, the
prev/next chain and the label path; its ``scenes[i].name`` is the generator's
scene name and the sequence folder is the scene's position in its split.

Scenes generated with Occ3D-nuScenes classes are mapped onto the Waymo table
with :data:`~sgetaichi.data.categories.OCC3D_NUSCENES_TO_WAYMO`.
"""
from __future__ import annotations

import os

import numpy as np

from ...classes import OCC3D_WAYMO
from ..categories import nuscenes_to_waymo_lut
from ..frame_info import FrameInfo, write_info
from ..labels_io import write_waymo_labels
from .common import grid_dict, token, validate_scene, write_jpeg

WAYMO_SPLIT_DIRS = {"train": "training", "val": "validation", "test": "testing"}


def voxel_centers(grid: dict) -> np.ndarray:
    """(X, Y, Z, 3) float64 voxel centres in the ego frame, metres."""
    lo = np.asarray(grid["range"][:3], np.float64)
    vs = float(grid["voxel_size"])
    axes = [lo[d] + (np.arange(grid["shape"][d]) + 0.5) * vs for d in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def infov_mask(cameras, grid: dict) -> np.ndarray:
    """(X, Y, Z) bool: voxel centre projects inside at least one camera image (in front of it)."""
    c = voxel_centers(grid).reshape(-1, 3)
    out = np.zeros(len(c), bool)
    for cam in cameras:
        ego_to_cam = np.linalg.inv(np.asarray(cam.cam_to_ego))
        p = c @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
        z = p[:, 2]
        ok = z > 1e-3
        uv = p[ok] @ np.asarray(cam.intrinsics).T
        u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        idx = np.flatnonzero(ok)
        out[idx[(u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)]] = True
    return out.reshape(grid["shape"])


class WaymoWriter:
    """Streaming writer: ``add_scene`` writes one scene's files, ``close`` writes the info files."""

    def __init__(self, root: str, jpeg_quality: int = 92):
        self.root, self.quality = root, jpeg_quality
        self.frames: dict[str, list] = {}
        self.grid = None
        os.makedirs(root, exist_ok=True)

    def add_scene(self, scene, split: str) -> None:
        validate_scene(scene)
        if split not in WAYMO_SPLIT_DIRS:
            raise ValueError(f"unknown split {split!r}; known: {sorted(WAYMO_SPLIT_DIRS)}")
        if scene.class_table == "occ3d_nuscenes":
            lut = nuscenes_to_waymo_lut()
        elif scene.class_table == "occ3d_waymo":
            lut = np.arange(OCC3D_WAYMO.num_classes, dtype=np.uint8)
        else:
            raise ValueError(f"scene {scene.name}: unknown class table {scene.class_table!r}")
        grid = grid_dict(scene)
        if self.grid is None:
            self.grid = grid
        elif grid != self.grid:
            raise ValueError(f"scene {scene.name}: grid {grid} differs from earlier scenes' {self.grid}")
        thing = np.zeros(256, bool)
        thing[OCC3D_WAYMO.thing_classes] = True
        infov = infov_mask(scene.cameras, grid)
        frames = self.frames.setdefault(split, [])
        seq = f"{len({f.scene for f in frames}):03d}"
        base = os.path.join(self.root, WAYMO_SPLIT_DIRS[split], seq)
        n = len(scene.frames)
        toks = [token("waymo", scene.name, f.index) for f in scene.frames]
        for i, f in enumerate(scene.frames):
            sem = lut[np.asarray(f.semantics)]
            inst = np.where(thing[sem], np.asarray(f.instances), 0)
            labels = os.path.join(base, f"{i:03d}_04.npz")
            write_waymo_labels(labels, sem, inst, f.mask_lidar, f.mask_camera, infov)
            paths = []
            for cam, img in zip(scene.cameras, f.images):
                p = os.path.join(base, "images", f"{i:03d}_{cam.name}.jpg")
                write_jpeg(p, img, self.quality)
                paths.append(p)
            lidar = os.path.join(base, "lidar", f"{i:03d}.bin")
            os.makedirs(os.path.dirname(lidar), exist_ok=True)
            np.asarray(f.lidar_points, np.float32).tofile(lidar)
            frames.append(FrameInfo(
                scene=scene.name, scene_index=0, frame_index=i, token=toks[i],
                prev=toks[i - 1] if i else "", next=toks[i + 1] if i + 1 < n else "",
                timestamp_us=int(f.timestamp_us), cam_names=[c.name for c in scene.cameras], image_paths=paths,
                intrinsics=np.stack([c.intrinsics for c in scene.cameras]),
                cam_to_ego=np.stack([c.cam_to_ego for c in scene.cameras]),
                image_sizes=[(c.width, c.height) for c in scene.cameras],
                ego_to_global=np.asarray(f.ego_to_global), labels_path=labels, instances_path=None,
                label_format="occ3d_waymo", lidar_path=lidar, lidar_to_ego=np.asarray(scene.lidar_to_ego),
                lidar_columns=4))

    def close(self) -> None:
        for split, frames in self.frames.items():
            write_info(os.path.join(self.root, f"waymo_infos_{split}.json"), self.root, frames,
                       dataset="occ3d_waymo", split=split, class_table="occ3d_waymo", grid=self.grid)


def write_waymo(scenes, root: str, jpeg_quality: int = 92) -> None:
    """Write an iterable of (split, SceneRecord) in the Occ3D-Waymo layout under ``root``."""
    w = WaymoWriter(root, jpeg_quality)
    for split, scene in scenes:
        w.add_scene(scene, split)
    w.close()
