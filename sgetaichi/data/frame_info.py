"""What a reader knows about one keyframe before loading any pixels or voxels.

Both readers (Occ3D-nuScenes, Occ3D-Waymo) turn their source (the nuScenes
devkit, or a prepared info file) into a list of :class:`FrameInfo` in scene
order; the torch datasets only ever see FrameInfos.

The prepared info file (JSON, written by ``tools/prepare_nuscenes.py`` for
nuScenes and by the Waymo writer for each Waymo split) has this structure::

    {"format": "sgetaichi.info", "version": 1,
     "dataset": "occ3d_nuscenes" | "occ3d_waymo", "split": "train",
     "class_table": "occ3d_nuscenes",
     "grid": {"range": [x0, y0, z0, x1, y1, z1], "voxel_size": 0.4, "shape": [X, Y, Z]},
     "scenes": [{"name": "scene-0001", "frames": [
         {"token": str, "prev": str ("" at the start), "next": str ("" at the end),
          "timestamp": int microseconds,
          "ego_to_global": 4x4 nested list,
          "cameras": [{"name": "CAM_FRONT", "image": path, "intrinsics": 3x3,
                       "cam_to_ego": 4x4, "width": int, "height": int}, ...],
          "lidar": {"path": path, "lidar_to_ego": 4x4, "columns": int} | null,
          "labels": path, "instances": path | null}, ...]}, ...]}

Paths are relative to the dataset root given to the reader (absolute paths
are kept as they are). Transforms are float64, ``a_to_b`` maps points in
frame a to frame b; cameras OpenCV, ego frame x forward, y left, z up.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np

from .errors import DatasetError
from .poses import check_rigid

INFO_FORMAT = "sgetaichi.info"
INFO_VERSION = 1


@dataclass
class FrameInfo:
    """One keyframe: where its files are and how its sensors sit."""

    scene: str
    scene_index: int
    frame_index: int
    token: str
    prev: str
    next: str
    timestamp_us: int
    cam_names: list
    image_paths: list            # absolute
    intrinsics: np.ndarray       # (N, 3, 3) float64, pixels, at the stored image size
    cam_to_ego: np.ndarray       # (N, 4, 4) float64
    image_sizes: list            # per camera (width, height) of the stored image
    ego_to_global: np.ndarray    # (4, 4) float64
    labels_path: str
    instances_path: str | None
    label_format: str            # "occ3d_nuscenes" or "occ3d_waymo"
    lidar_path: str | None = None
    lidar_to_ego: np.ndarray = field(default_factory=lambda: np.eye(4))
    lidar_columns: int = 5


def check_intrinsics(k, what: str) -> np.ndarray:
    arr = np.asarray(k, dtype=np.float64)
    if arr.shape != (3, 3) or not np.isfinite(arr).all():
        raise DatasetError(f"{what}: intrinsics must be a finite 3x3 matrix, got shape {arr.shape}")
    if arr[0, 0] <= 0 or arr[1, 1] <= 0 or not np.allclose(arr[2], [0, 0, 1]):
        raise DatasetError(f"{what}: intrinsics must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
    return arr


def check_scene_chain(frames: list) -> None:
    """Raise DatasetError unless ``frames`` (one scene, in order) form an unbroken prev/next chain
    with strictly increasing timestamps."""
    for i, f in enumerate(frames):
        where = f"scene {f.scene}, sample {f.token} (frame {i})"
        want_prev = frames[i - 1].token if i else ""
        want_next = frames[i + 1].token if i + 1 < len(frames) else ""
        if f.prev != want_prev:
            raise DatasetError(f"{where}: broken prev/next chain: prev is {f.prev!r}, expected {want_prev!r}")
        if f.next != want_next:
            raise DatasetError(f"{where}: broken prev/next chain: next is {f.next!r}, expected {want_next!r}")
        if i and f.timestamp_us <= frames[i - 1].timestamp_us:
            raise DatasetError(f"{where}: timestamp {f.timestamp_us} does not increase over the previous frame")


def _abs(root: str, p):
    return None if p is None else os.path.join(root, p)


def load_info(path: str, root: str, dataset: str | None = None) -> tuple[dict, list]:
    """Read an info file -> (meta dict without 'scenes', list of FrameInfo in scene order).

    Raises DatasetError for a missing/unparsable file, a wrong format, bad poses
    or intrinsics, or a broken prev/next chain.
    """
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: info file not found")
    try:
        with open(path) as fh:
            info = json.load(fh)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: not a valid JSON info file ({exc})") from exc
    if not isinstance(info, dict) or info.get("format") != INFO_FORMAT:
        raise DatasetError(f"{path}: not a {INFO_FORMAT} file (format={info.get('format') if isinstance(info, dict) else None!r})")
    if dataset is not None and info.get("dataset") != dataset:
        raise DatasetError(f"{path}: info file is for dataset {info.get('dataset')!r}, expected {dataset!r}")
    frames = []
    try:
        for si, scene in enumerate(info["scenes"]):
            scene_frames = []
            for fi, fr in enumerate(scene["frames"]):
                where = f"{path}: scene {scene['name']}, sample {fr['token']}"
                cams = fr["cameras"]
                lidar = fr.get("lidar")
                scene_frames.append(FrameInfo(
                    scene=scene["name"], scene_index=si, frame_index=fi, token=fr["token"],
                    prev=fr["prev"], next=fr["next"], timestamp_us=int(fr["timestamp"]),
                    cam_names=[c["name"] for c in cams],
                    image_paths=[_abs(root, c["image"]) for c in cams],
                    intrinsics=np.stack([check_intrinsics(c["intrinsics"], f"{where}, {c['name']}") for c in cams]),
                    cam_to_ego=np.stack([check_rigid(c["cam_to_ego"], f"{where}, {c['name']} cam_to_ego") for c in cams]),
                    image_sizes=[(int(c["width"]), int(c["height"])) for c in cams],
                    ego_to_global=check_rigid(fr["ego_to_global"], f"{where}, ego_to_global"),
                    labels_path=_abs(root, fr["labels"]), instances_path=_abs(root, fr.get("instances")),
                    label_format=info["dataset"],
                    lidar_path=_abs(root, lidar["path"]) if lidar else None,
                    lidar_to_ego=check_rigid(lidar["lidar_to_ego"], f"{where}, lidar_to_ego") if lidar else np.eye(4),
                    lidar_columns=int(lidar["columns"]) if lidar else 0,
                ))
            check_scene_chain(scene_frames)
            frames.extend(scene_frames)
    except (KeyError, TypeError, IndexError) as exc:
        raise DatasetError(f"{path}: malformed info file (missing or wrong field: {exc!r})") from exc
    meta = {k: v for k, v in info.items() if k != "scenes"}
    return meta, frames


def _rel(root: str, p):
    if p is None:
        return None
    p = os.path.abspath(p)
    r = os.path.abspath(root)
    return os.path.relpath(p, r) if p.startswith(r + os.sep) else p


def write_info(path: str, root: str, frames: list, dataset: str, split: str, class_table: str, grid: dict) -> None:
    """Write FrameInfos (in scene order) as an info file; paths are stored relative to ``root``."""
    scenes: dict = {}
    for f in frames:
        scenes.setdefault(f.scene, []).append({
            "token": f.token, "prev": f.prev, "next": f.next, "timestamp": int(f.timestamp_us),
            "ego_to_global": np.asarray(f.ego_to_global).tolist(),
            "cameras": [{"name": n, "image": _rel(root, p), "intrinsics": np.asarray(k).tolist(),
                         "cam_to_ego": np.asarray(t).tolist(), "width": int(s[0]), "height": int(s[1])}
                        for n, p, k, t, s in zip(f.cam_names, f.image_paths, f.intrinsics, f.cam_to_ego, f.image_sizes)],
            "lidar": None if f.lidar_path is None else {
                "path": _rel(root, f.lidar_path), "lidar_to_ego": np.asarray(f.lidar_to_ego).tolist(),
                "columns": int(f.lidar_columns)},
            "labels": _rel(root, f.labels_path), "instances": _rel(root, f.instances_path),
        })
    info = {"format": INFO_FORMAT, "version": INFO_VERSION, "dataset": dataset, "split": split,
            "class_table": class_table, "grid": grid,
            "scenes": [{"name": n, "frames": fr} for n, fr in scenes.items()]}
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(info, fh)
