"""Occ3D-nuScenes reader: per sample the 6 images, calibration, poses, LiDAR, labels and instance ids.

Two sources give the same :class:`~sgetaichi.data.frame_info.FrameInfo` list:

* the nuScenes devkit (``pip install nuscenes-devkit``) plus Occ3D's
  ``annotations.json`` for the split's scene list, or
* a prepared info file (``tools/prepare_nuscenes.py`` writes it with the devkit
  once; afterwards no devkit is needed).

Labels: ``<root>/gts/<scene>/<sample_token>/labels.npz`` (Occ3D) and
``instances.npz`` beside it (or under ``instances_root``); see labels_io.py.
The grid is the Occ3D one ([-40, -40, -1, 40, 40, 5.4] m, 0.4 m) unless
``annotations.json`` / the info file carries a ``grid`` entry.

Camera-to-ego transforms are expressed in the ego frame of the LIDAR_TOP
keyframe reading (the frame Occ3D labels live in): a camera captured at a
slightly different time is corrected through its own ego pose.
"""
from __future__ import annotations

import json
import os

import numpy as np

from ..classes import OCC3D_NUSCENES
from .errors import DatasetError
from .frame_info import FrameInfo, check_intrinsics, check_scene_chain, load_info
from .labels_io import read_instances, read_occ3d_labels
from .poses import check_quaternion, check_rigid, make_transform
from .sensor_io import points_to_ego, read_points

CAMERA_ORDER = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
OCC3D_GRID = {"range": [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], "voxel_size": 0.4, "shape": [200, 200, 16]}


def _record_pose(rec: dict, what: str) -> np.ndarray:
    q = check_quaternion(rec["rotation"], what)
    t = np.asarray(rec["translation"], np.float64)
    if t.shape != (3,) or not np.isfinite(t).all():
        raise DatasetError(f"{what}: translation must be 3 finite numbers, got {rec['translation']!r}")
    return check_rigid(make_transform(q, t), what)


def read_annotations(root: str) -> dict:
    path = os.path.join(root, "annotations.json")
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: Occ3D annotations.json not found (needed for the split's scene list)")
    try:
        with open(path) as fh:
            return json.load(fh)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from exc


def frames_from_devkit(nusc, scene_names, root: str, instances_root: str | None = None) -> list:
    """FrameInfos for ``scene_names`` (in that order) from a loaded ``NuScenes`` object.

    Raises DatasetError for an unknown scene, a broken prev/next chain, bad poses or intrinsics.
    """
    by_name = {s["name"]: s for s in nusc.scene}
    inst_root = instances_root or root
    frames = []
    for si, name in enumerate(scene_names):
        if name not in by_name:
            raise DatasetError(f"scene {name}: listed in the split but not in the nuScenes scene table")
        scene = by_name[name]
        tok, seen, scene_frames = scene["first_sample_token"], set(), []
        while tok:
            if tok in seen:
                raise DatasetError(f"scene {name}, sample {tok}: broken prev/next chain (loop)")
            seen.add(tok)
            try:
                sample = nusc.get("sample", tok)
            except KeyError:
                raise DatasetError(f"scene {name}: broken prev/next chain: sample {tok} does not exist") from None
            where = f"scene {name}, sample {tok}"
            if sample["scene_token"] != scene["token"]:
                raise DatasetError(f"{where}: broken prev/next chain: the sample belongs to another scene")
            lidar_sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            ego_to_global = _record_pose(nusc.get("ego_pose", lidar_sd["ego_pose_token"]), f"{where}: LIDAR_TOP ego_pose")
            global_to_ego = np.linalg.inv(ego_to_global)
            lidar_cs = nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
            names, paths, ks, c2e, sizes = [], [], [], [], []
            for cam in CAMERA_ORDER:
                if cam not in sample["data"]:
                    continue
                sd = nusc.get("sample_data", sample["data"][cam])
                cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                cam_ego = _record_pose(nusc.get("ego_pose", sd["ego_pose_token"]), f"{where}: {cam} ego_pose")
                names.append(cam)
                paths.append(os.path.join(nusc.dataroot, sd["filename"]))
                ks.append(check_intrinsics(cs["camera_intrinsic"], f"{where}: {cam}"))
                c2e.append(global_to_ego @ cam_ego @ _record_pose(cs, f"{where}: {cam} calibrated_sensor"))
                sizes.append((int(sd["width"]), int(sd["height"])))
            if not names:
                raise DatasetError(f"{where}: has no camera sample_data")
            gt_dir = os.path.join(root, "gts", name, tok)
            inst = os.path.join(inst_root, "gts", name, tok, "instances.npz")
            scene_frames.append(FrameInfo(
                scene=name, scene_index=si, frame_index=len(scene_frames), token=tok, prev=sample["prev"],
                next=sample["next"], timestamp_us=int(sample["timestamp"]), cam_names=names, image_paths=paths,
                intrinsics=np.stack(ks), cam_to_ego=np.stack(c2e), image_sizes=sizes, ego_to_global=ego_to_global,
                labels_path=os.path.join(gt_dir, "labels.npz"), instances_path=inst if os.path.isfile(inst) else None,
                label_format="occ3d_nuscenes", lidar_path=os.path.join(nusc.dataroot, lidar_sd["filename"]),
                lidar_to_ego=_record_pose(lidar_cs, f"{where}: LIDAR_TOP calibrated_sensor"), lidar_columns=5))
            tok = sample["next"]
        if scene_frames and scene_frames[-1].token != scene["last_sample_token"]:
            raise DatasetError(f"scene {name}: broken prev/next chain: the chain ends at {scene_frames[-1].token}, "
                               f"the scene's last sample is {scene['last_sample_token']}")
        check_scene_chain(scene_frames)
        frames.extend(scene_frames)
    return frames


def load_devkit(root: str, version: str, verbose: bool = False):
    """``NuScenes(version, dataroot=root)`` with a clear error when the devkit is missing."""
    try:
        from nuscenes.nuscenes import NuScenes
    except ImportError as exc:
        raise DatasetError("the nuScenes devkit is not installed (pip install nuscenes-devkit); "
                           "or pass info_file= from tools/prepare_nuscenes.py") from exc
    if not os.path.isdir(os.path.join(root, version)):
        raise DatasetError(f"{os.path.join(root, version)}: nuScenes version folder not found")
    return NuScenes(version=version, dataroot=root, verbose=verbose)


class Occ3DNuScenes:
    """The frames of one split of an Occ3D-nuScenes dataset, in scene order.

    Args:
        root: dataset root (nuScenes tables, samples/, gts/, annotations.json).
        split: "train" or "val" (the ``<split>_split`` list of annotations.json) or
            whatever split the info file was written for.
        version: nuScenes version folder for the devkit path.
        info_file: a prepared info file; when given the devkit is not used.
        instances_root: folder holding ``gts/<scene>/<token>/instances.npz`` (default ``root``).
        require_instances: raise if a sample has no instances file (default); when
            False such samples get all-zero instance ids.
    """

    table = OCC3D_NUSCENES

    def __init__(self, root: str, split: str = "train", version: str = "v1.0-trainval", info_file: str | None = None,
                 instances_root: str | None = None, require_instances: bool = True, nusc=None):
        self.root, self.split, self.require_instances = root, split, require_instances
        if info_file is not None:
            meta, self.frames = load_info(info_file, root, dataset="occ3d_nuscenes")
            if meta.get("split") != split:
                raise DatasetError(f"{info_file}: info file is for split {meta.get('split')!r}, asked for {split!r}")
            self.grid = meta.get("grid") or OCC3D_GRID
        else:
            ann = read_annotations(root)
            key = f"{split}_split"
            if key not in ann:
                raise DatasetError(f"{os.path.join(root, 'annotations.json')}: no {key!r} list "
                                   f"(has {[k for k in ann if k.endswith('_split')]})")
            self.grid = ann.get("grid") or OCC3D_GRID
            nusc = nusc if nusc is not None else load_devkit(root, version)
            self.frames = frames_from_devkit(nusc, ann[key], root, instances_root)
        if not self.frames:
            raise DatasetError(f"{root}: split {split!r} has no samples")
        self.grid_shape = tuple(int(s) for s in self.grid["shape"])

    def __len__(self) -> int:
        return len(self.frames)

    def load_labels(self, info: FrameInfo) -> dict:
        """-> semantics (X,Y,Z) uint8, instances (X,Y,Z) integer, mask_lidar / mask_camera (X,Y,Z) bool."""
        out = read_occ3d_labels(info.labels_path, self.grid_shape, self.table.num_classes)
        if info.instances_path is not None:
            out["instances"] = read_instances(info.instances_path, self.grid_shape)
        elif self.require_instances:
            raise DatasetError(f"scene {info.scene}, sample {info.token}: no instances.npz beside "
                               f"{info.labels_path}; build them with tools/prepare_nuscenes.py")
        else:
            out["instances"] = np.zeros(self.grid_shape, np.uint16)
        return out

    def load_points(self, info: FrameInfo) -> np.ndarray:
        """(P, 3) float64 LiDAR points of the keyframe in the ego frame, metres."""
        if info.lidar_path is None:
            raise DatasetError(f"scene {info.scene}, sample {info.token}: no LiDAR file in the index")
        return points_to_ego(read_points(info.lidar_path, info.lidar_columns), info.lidar_to_ego)
