"""Datasets: the Occ3D-nuScenes / Occ3D-Waymo readers, sequence sampling, format writers, synthetic world.

Public API::

    build_dataset(format, root, split, image_size=None, clip_len=None, ...)  # one entry point
    FrameDataset, ClipDataset, collate                                     # torch side
    Occ3DNuScenes, Occ3DWaymo, FrameInfo                                   # readers
    NuScenesWriter, WaymoWriter, write_nuscenes, write_waymo               # writers (sgetaichi.data.formats)
    DatasetError                                                           # every bad-input error
"""
from . import records
from .dataset import FRAME_KEYS, ClipDataset, FrameDataset, build_dataset, collate
from .errors import DatasetError
from .frame_info import FrameInfo
from .occ3d_nuscenes import Occ3DNuScenes
from .occ3d_waymo import Occ3DWaymo

__all__ = ["records", "build_dataset", "FrameDataset", "ClipDataset", "collate", "FRAME_KEYS", "DatasetError",
           "FrameInfo", "Occ3DNuScenes", "Occ3DWaymo"]
