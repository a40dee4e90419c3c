"""Torch datasets over the readers: single frames in scene order (streaming) and T-frame clips.

A frame item is a dict:

=================  ===================  ==========================================
key                shape / type         meaning
=================  ===================  ==========================================
images             (N, 3, H, W) f32     RGB in [0, 1], after resize/crop
intrinsics         (N, 3, 3) f32        pixels, consistent with ``images``
cam_to_ego         (N, 4, 4) f32
ego_to_global      (4, 4) f64
ego_motion         (4, 4) f64           previous ego -> current ego (identity at a scene start)
is_first           bool                 first frame of its scene
lidar_depth        (N, H, W) f32        camera-z depth of the nearest LiDAR point, 0 = none
semantics          (X, Y, Z) i64        class ids of the dataset's table (free included)
instances          (X, Y, Z) i64        instance ids, 0 = none, persistent within a scene
mask_camera        (X, Y, Z) bool
mask_lidar         (X, Y, Z) bool
scene              str
scene_index        int                  position of the scene in the split
frame_index        int                  position of the frame in its scene
sample_token       str
=================  ===================  ==========================================

A clip item stacks T consecutive frames of one scene: tensors become
(T, ...), ``is_first`` / ``frame_index`` / ``scene_index`` (T,) tensors and
``sample_token`` a list of T strings; ``scene`` stays one string. A clip
that does not start at its scene's first frame has ``is_first[0]`` False and
its ``ego_motion[0]`` is the motion from the frame before the clip (a
streaming model trained on clips resets its state at every clip start).
:func:`collate` stacks items to (B, ...) and keeps strings as lists.
"""
from __future__ import annotations

import inspect

import numpy as np
import torch
from torch.utils.data import Dataset

from .errors import DatasetError
from .lidar_depth import depth_map
from .occ3d_nuscenes import Occ3DNuScenes
from .occ3d_waymo import Occ3DWaymo
from .poses import relative_motion
from .sensor_io import read_image
from .transforms import apply_image, apply_intrinsics, content_window, plan_resize_crop

FRAME_KEYS = ("images", "intrinsics", "cam_to_ego", "ego_to_global", "ego_motion", "is_first", "lidar_depth",
              "semantics", "instances", "mask_camera", "mask_lidar", "scene", "scene_index", "frame_index",
              "sample_token")


class FrameDataset(Dataset):
    """Frames of one split in scene order; iterate with ``shuffle=False`` for streaming evaluation.

    Args:
        reader: an :class:`Occ3DNuScenes` or :class:`Occ3DWaymo`.
        image_size: (H, W) output image size or None for the stored size.
        lidar_depth: compute ``lidar_depth`` (else the key holds zeros).
        min_depth, max_depth: LiDAR depth range kept in the depth maps, metres.
    """

    def __init__(self, reader, image_size=None, lidar_depth: bool = True, min_depth: float = 0.1,
                 max_depth: float | None = None):
        self.reader, self.frames = reader, reader.frames
        self.image_size = None if image_size is None else tuple(int(v) for v in image_size)
        if self.image_size is not None and len(self.image_size) != 2:
            raise ValueError(f"image_size must be (H, W), got {image_size!r}")
        self.lidar_depth, self.min_depth, self.max_depth = lidar_depth, float(min_depth), max_depth
        self.table = reader.table
        self.grid = dict(reader.grid)    # {"range": [x0, y0, z0, x1, y1, z1] m, "voxel_size": m, "shape": [X, Y, Z]}

    def __len__(self) -> int:
        return len(self.frames)

    def scenes(self) -> list[tuple[str, list[int]]]:
        """[(scene name, dataset indices in time order)] in scene order."""
        out: list = []
        for i, f in enumerate(self.frames):
            if not out or out[-1][0] != f.scene:
                out.append((f.scene, []))
            out[-1][1].append(i)
        return out

    def __getitem__(self, i: int) -> dict:
        return self.load(i)

    def load(self, i: int, image_scale: float | None = None) -> dict:
        """Frame ``i``; ``image_scale`` s (train-time rescale): every camera's stored image scaled by s,
        then cropped / zero-padded to ``image_size`` (:func:`~.transforms.plan_resize_crop`), with the
        intrinsics and the LiDAR depth maps to match (no depth in the padding, which shows nothing)."""
        if not 0 <= i < len(self.frames):
            raise IndexError(f"frame index {i} out of range 0..{len(self.frames) - 1}")
        f = self.frames[i]
        imgs, ks, plans = [], [], []
        for path, k, size in zip(f.image_paths, f.intrinsics, f.image_sizes):
            plan = plan_resize_crop(size[0], size[1], self.image_size, image_scale)
            imgs.append(apply_image(read_image(path, size), plan))
            ks.append(apply_intrinsics(k, plan))
            plans.append(plan)
        images = np.stack(imgs)
        h, w = images.shape[1:3]
        if self.lidar_depth:
            pts = self.reader.load_points(f)
            depth = np.stack([depth_map(pts, t, k, h, w, self.min_depth, self.max_depth) for t, k in zip(f.cam_to_ego, ks)])
            for d, plan in zip(depth, plans):
                x_a, x_b, y_a, y_b = content_window(plan)
                keep = np.zeros_like(d, dtype=bool)
                keep[y_a:y_b, x_a:x_b] = True
                d[~keep] = 0.0
        else:
            depth = np.zeros((len(imgs), h, w), np.float32)
        is_first = f.prev == ""
        if is_first:
            motion = np.eye(4)
        else:
            prev = self.frames[i - 1]
            if i == 0 or prev.token != f.prev:
                raise DatasetError(f"scene {f.scene}, sample {f.token}: previous sample {f.prev} is not the "
                                   f"frame before it in the index (broken prev/next chain)")
            motion = relative_motion(prev.ego_to_global, f.ego_to_global)
        lab = self.reader.load_labels(f)
        return {
            "images": torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0),
            "intrinsics": torch.from_numpy(np.stack(ks)).float(),
            "cam_to_ego": torch.from_numpy(np.asarray(f.cam_to_ego)).float(),
            "ego_to_global": torch.from_numpy(np.asarray(f.ego_to_global, np.float64)),
            "ego_motion": torch.from_numpy(motion),
            "is_first": is_first,
            "lidar_depth": torch.from_numpy(depth),
            "semantics": torch.from_numpy(lab["semantics"].astype(np.int64)),
            "instances": torch.from_numpy(lab["instances"].astype(np.int64)),
            "mask_camera": torch.from_numpy(lab["mask_camera"]),
            "mask_lidar": torch.from_numpy(lab["mask_lidar"]),
            "scene": f.scene,
            "scene_index": int(f.scene_index),
            "frame_index": int(f.frame_index),
            "sample_token": f.token,
        }


class ClipDataset(Dataset):
    """Clips of ``clip_len`` consecutive frames within one scene.

    Clips start every ``stride`` frames; a scene shorter than ``clip_len`` gives
    no clip and is listed in ``skipped_scenes``. Raises DatasetError if no scene
    is long enough.
    """

    def __init__(self, frames: FrameDataset, clip_len: int = 8, stride: int = 1):
        if clip_len < 1 or stride < 1:
            raise ValueError(f"clip_len and stride must be >= 1, got {clip_len}, {stride}")
        self.frames, self.clip_len, self.stride = frames, int(clip_len), int(stride)
        self.starts, self.skipped_scenes = [], []
        for name, idx in frames.scenes():
            if len(idx) < clip_len:
                self.skipped_scenes.append(name)
            self.starts.extend(idx[s] for s in range(0, len(idx) - clip_len + 1, stride))
        if not self.starts:
            raise DatasetError(f"no scene has {clip_len} frames (scenes: {len(frames.scenes())}); lower clip_len")
        self.table, self.grid = frames.table, frames.grid

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, i: int) -> dict:
        return self.load(i)

    def load(self, i: int, image_scale: float | None = None) -> dict:
        """Clip ``i``, every frame loaded with the same ``image_scale`` (see :meth:`FrameDataset.load`)."""
        items = [self.frames.load(self.starts[i] + t, image_scale) for t in range(self.clip_len)]
        return stack_items(items, per_item_scene=False)


def stack_items(items: list, per_item_scene: bool = True) -> dict:
    """Stack dict items: tensors -> stacked, bool/int -> tensor, str -> list (or one str if all equal
    and ``per_item_scene`` is False, for the clip's scene name)."""
    out = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        v0 = vals[0]
        if isinstance(v0, torch.Tensor):
            out[k] = torch.stack(vals)
        elif isinstance(v0, bool):
            out[k] = torch.tensor(vals, dtype=torch.bool)
        elif isinstance(v0, int):
            out[k] = torch.tensor(vals, dtype=torch.int64)
        elif k == "scene" and not per_item_scene:
            if any(v != v0 for v in vals):
                raise DatasetError(f"clip spans scenes {sorted(set(vals))}")
            out[k] = v0
        else:
            out[k] = list(vals)
    return out


def collate(batch: list) -> dict:
    """DataLoader collate: (B, ...) tensors for frame items, (B, T, ...) for clip items; strings stay lists."""
    return stack_items(batch, per_item_scene=True)


FORMATS = {"nuscenes": "nuscenes", "occ3d_nuscenes": "nuscenes", "waymo": "waymo", "occ3d_waymo": "waymo"}


def build_dataset(format: str, root: str, split: str = "train", image_size=None, clip_len: int | None = None,
                  clip_stride: int = 1, info_file: str | None = None, version: str = "v1.0-trainval",
                  instances_root: str | None = None, require_instances: bool = True, lidar_depth: bool = True,
                  min_depth: float = 0.1, max_depth: float | None = None):
    """One entry point for every dataset the readers serve.

    Args:
        format: "nuscenes" (Occ3D-nuScenes layout) or "waymo" (Occ3D-Waymo / TrackOcc layout).
        root: dataset root.
        split: "train" / "val" (/ "test").
        image_size: (H, W) of the returned images, or None for the stored size.
        clip_len: None for single frames in scene order (streaming evaluation), else T
            for clips of T consecutive frames (training).
        clip_stride: frames between clip starts.
        info_file: nuScenes only: a prepared info file (skips the devkit); Waymo: overrides
            ``<root>/waymo_infos_<split>.json``.
        version: nuScenes version folder (devkit path).
        instances_root, require_instances: nuScenes only, see :class:`Occ3DNuScenes`.
        lidar_depth, min_depth, max_depth: LiDAR depth maps, see :class:`FrameDataset`.
    Returns:
        :class:`FrameDataset` or :class:`ClipDataset`.
    """
    kind = FORMATS.get(str(format).lower())
    if kind is None:
        raise ValueError(f"unknown dataset format {format!r}; known: {sorted(FORMATS)}")
    if kind == "nuscenes":
        reader = Occ3DNuScenes(root, split, version=version, info_file=info_file, instances_root=instances_root,
                               require_instances=require_instances)
    else:
        if instances_root is not None:
            raise ValueError("instances_root applies to the nuScenes format only")
        reader = Occ3DWaymo(root, split, info_file=info_file)
    frames = FrameDataset(reader, image_size=image_size, lidar_depth=lidar_depth, min_depth=min_depth,
                          max_depth=max_depth)
    return frames if clip_len is None else ClipDataset(frames, clip_len, clip_stride)


def build_dataset_options() -> list[str]:
    """The keyword options of :func:`build_dataset` (what a config's ``data:`` section may hold)."""
    return list(inspect.signature(build_dataset).parameters)
