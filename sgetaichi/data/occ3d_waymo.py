"""Occ3D-Waymo / TrackOcc reader: frames from the info file, labels from ``<split>/<seq>/<frame>_04.npz``.

``mask_camera`` is returned as ``mask_camera & infov`` (TrackOcc's evaluation
mask); ``infov`` itself is returned too.
"""
from __future__ import annotations

import os

from ..classes import OCC3D_WAYMO
from .errors import DatasetError
from .frame_info import FrameInfo, load_info
from .labels_io import read_waymo_labels
from .sensor_io import points_to_ego, read_points


class Occ3DWaymo:
    """The frames of one split of an Occ3D-Waymo-layout dataset, in sequence order.

    Args:
        root: dataset root (``training/``, ``validation/``, ``waymo_infos_<split>.json``).
        split: "train", "val" or "test".
        info_file: the info file (default ``<root>/waymo_infos_<split>.json``).
    """

    table = OCC3D_WAYMO

    def __init__(self, root: str, split: str = "train", info_file: str | None = None):
        self.root, self.split = root, split
        info_file = info_file or os.path.join(root, f"waymo_infos_{split}.json")
        meta, self.frames = load_info(info_file, root, dataset="occ3d_waymo")
        if meta.get("split") != split:
            raise DatasetError(f"{info_file}: info file is for split {meta.get('split')!r}, asked for {split!r}")
        if not self.frames:
            raise DatasetError(f"{info_file}: split {split!r} has no frames")
        self.grid = meta["grid"]
        self.grid_shape = tuple(int(s) for s in self.grid["shape"])

    def __len__(self) -> int:
        return len(self.frames)

    def load_labels(self, info: FrameInfo) -> dict:
        out = read_waymo_labels(info.labels_path, self.grid_shape, self.table.num_classes)
        out["mask_camera"] = out["mask_camera"] & out["infov"]
        return out

    def load_points(self, info: FrameInfo):
        if info.lidar_path is None:
            raise DatasetError(f"scene {info.scene}, frame {info.frame_index}: no LiDAR file in the index")
        return points_to_ego(read_points(info.lidar_path, info.lidar_columns), info.lidar_to_ego)
