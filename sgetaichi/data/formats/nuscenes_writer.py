"""SceneRecords -> a nuScenes-format dataset plus the Occ3D-nuScenes label files.

Layout under ``root`` (what ``NuScenes(version, dataroot=root)`` and the
Occ3D tools expect)::

    <version>/{scene,sample,sample_data,ego_pose,calibrated_sensor,sensor,log,
               instance,sample_annotation,category,attribute,visibility,map}.json
    samples/CAM_*/<log>__<CAM>__<timestamp>.jpg          RGB JPEG
    samples/LIDAR_TOP/<log>__LIDAR_TOP__<timestamp>.pcd.bin
                         float32 (P, 5): x, y, z, intensity, ring, LiDAR frame
    maps/<map token>.png                                  blank semantic prior
    gts/<scene>/<sample_token>/labels.npz                 Occ3D labels
    gts/<scene>/<sample_token>/instances.npz              per-voxel instance ids
    annotations.json                                      Occ3D annotation index

``annotations.json`` follows Occ3D-nuScenes: ``train_split`` / ``val_split``
scene-name lists and ``scene_infos[scene][sample_token]`` with ``timestamp``,
``ego_pose`` {translation, rotation}, ``gt_path``, ``prev``, ``next`` and
``camera_sensor[CAM]`` {img_path, intrinsics, extrinsic {translation, rotation}
(camera -> ego), ego_pose}. It also carries ``grid`` (range, voxel size,
shape) since the synthetic grid is configurable.

Only keyframes are written (no sweeps). Each sensor reading gets its own
ego_pose record (all equal to the keyframe's pose: the synthetic sensors are
synchronous). Instance ids in ``instances.npz`` are the generator's ids
(unique in the scene, persistent, >= 1; 0 = none).
"""
from __future__ import annotations

import json
import os

import cv2
import numpy as np

from ...classes import get_table
from ..categories import (NUSCENES_ATTRIBUTES, NUSCENES_TO_OCC3D, NUSCENES_VISIBILITY, attribute_of,
                          category_of_occ3d_class)
from ..labels_io import write_instances, write_occ3d_labels
from ..poses import matrix_to_quat, yaw_quat
from .common import grid_dict, ring_index, token, validate_scene, write_jpeg

LIDAR_CHANNEL = "LIDAR_TOP"
TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log",
          "instance", "sample_annotation", "category", "attribute", "visibility", "map")


def _pose(t: np.ndarray) -> dict:
    return {"translation": [float(v) for v in t[:3, 3]], "rotation": [float(v) for v in matrix_to_quat(t[:3, :3])]}


def _visibility_token(frame, instance_id: int) -> str:
    """nuScenes visibility level from the fraction of the object's voxels that the cameras observe."""
    sel = frame.instances == instance_id
    n = int(sel.sum())
    frac = float(frame.mask_camera[sel].astype(bool).mean()) if n else 0.0
    for (tok, _), hi in zip(NUSCENES_VISIBILITY, (0.4, 0.6, 0.8, 1.01)):
        if frac < hi:
            return tok
    return NUSCENES_VISIBILITY[-1][0]


class NuScenesWriter:
    """Streaming writer: ``add_scene`` writes one scene's files, ``close`` writes the tables.

    Args:
        root: dataset root (created).
        version: nuScenes version folder, e.g. "v1.0-trainval" or "v1.0-mini".
        jpeg_quality: JPEG quality of the camera images.
    """

    def __init__(self, root: str, version: str = "v1.0-trainval", jpeg_quality: int = 92):
        self.root, self.version, self.quality = root, version, jpeg_quality
        self.t = {name: [] for name in TABLES}
        self.splits: dict[str, list[str]] = {}
        self.scene_infos: dict = {}
        self.grid = None
        self.sensors: dict[str, str] = {}
        os.makedirs(os.path.join(root, version), exist_ok=True)
        self.t["category"] = [{"token": token("category", n), "name": n, "description": n}
                              for n in NUSCENES_TO_OCC3D]
        self.t["attribute"] = [{"token": token("attribute", n), "name": n, "description": n}
                               for n in NUSCENES_ATTRIBUTES]
        self.t["visibility"] = [{"token": tok, "level": lvl, "description": f"visibility of whole object is {lvl}"}
                                for tok, lvl in NUSCENES_VISIBILITY]

    def _sensor(self, channel: str, modality: str) -> str:
        if channel not in self.sensors:
            self.sensors[channel] = token("sensor", channel)
            self.t["sensor"].append({"token": self.sensors[channel], "channel": channel, "modality": modality})
        return self.sensors[channel]

    def add_scene(self, scene, split: str) -> None:
        """Write one SceneRecord's images, point clouds and labels; keep its table rows."""
        validate_scene(scene)
        if scene.class_table != "occ3d_nuscenes":
            raise ValueError(f"scene {scene.name}: the nuScenes writer needs class_table 'occ3d_nuscenes', "
                             f"got {scene.class_table!r}")
        if self.grid is None:
            self.grid = grid_dict(scene)
        elif grid_dict(scene) != self.grid:
            raise ValueError(f"scene {scene.name}: grid {grid_dict(scene)} differs from earlier scenes' {self.grid}")
        table = get_table(scene.class_table)
        name, t = scene.name, self.t
        log_tok = token(name, "log")
        logfile = f"sgetaichi-{name}"
        t["log"].append({"token": log_tok, "logfile": logfile, "vehicle": "sgetaichi-ego",
                         "date_captured": "2026-01-01", "location": "synthetic-town"})
        self.splits.setdefault(split, []).append(name)

        channels = [(c.name, "camera", c) for c in scene.cameras] + [(LIDAR_CHANNEL, "lidar", None)]
        calib = {}
        for ch, modality, cam in channels:
            calib[ch] = token(name, "calib", ch)
            to_ego = cam.cam_to_ego if cam is not None else scene.lidar_to_ego
            t["calibrated_sensor"].append({
                "token": calib[ch], "sensor_token": self._sensor(ch, modality), **_pose(np.asarray(to_ego)),
                "camera_intrinsic": np.asarray(cam.intrinsics).tolist() if cam is not None else []})

        n = len(scene.frames)
        sample_toks = [token(name, "sample", f.index) for f in scene.frames]
        boxes_by_inst: dict[int, list] = {}
        infos = {}
        for i, f in enumerate(scene.frames):
            ts = int(f.timestamp_us)
            t["sample"].append({"token": sample_toks[i], "timestamp": ts, "scene_token": token(name, "scene"),
                                "prev": sample_toks[i - 1] if i else "",
                                "next": sample_toks[i + 1] if i + 1 < n else ""})
            ego = _pose(np.asarray(f.ego_to_global))
            cam_infos = {}
            for ch, modality, cam in channels:
                sd_tok, ep_tok = token(name, "sd", ch, i), token(name, "ego", ch, i)
                ext = "jpg" if cam is not None else "pcd.bin"
                rel = f"samples/{ch}/{logfile}__{ch}__{ts}.{ext}"
                path = os.path.join(self.root, rel)
                if cam is not None:
                    write_jpeg(path, f.images[scene.cameras.index(cam)], self.quality)
                else:
                    pts = np.asarray(f.lidar_points, np.float32)
                    os.makedirs(os.path.dirname(path), exist_ok=True)
                    np.concatenate([pts, ring_index(pts)[:, None]], 1).astype(np.float32).tofile(path)
                t["ego_pose"].append({"token": ep_tok, "timestamp": ts, **ego})
                t["sample_data"].append({
                    "token": sd_tok, "sample_token": sample_toks[i], "ego_pose_token": ep_tok,
                    "calibrated_sensor_token": calib[ch], "timestamp": ts,
                    "fileformat": "jpg" if cam is not None else "pcd", "is_key_frame": True,
                    "height": int(cam.height) if cam is not None else 0,
                    "width": int(cam.width) if cam is not None else 0, "filename": rel,
                    "prev": token(name, "sd", ch, i - 1) if i else "",
                    "next": token(name, "sd", ch, i + 1) if i + 1 < n else ""})
                if cam is not None:
                    cam_infos[ch] = {"img_path": rel, "intrinsics": np.asarray(cam.intrinsics).tolist(),
                                     "extrinsic": _pose(np.asarray(cam.cam_to_ego)),
                                     "ego_pose": {"token": ep_tok, "timestamp": ts, **ego}}
            for b in f.boxes:
                if not table.classes[b.class_id].thing:
                    raise ValueError(f"scene {name}, frame {f.index}: box of non-thing class {b.class_id}")
                boxes_by_inst.setdefault(int(b.instance_id), []).append((i, b))
            gt_rel = f"gts/{name}/{sample_toks[i]}/labels.npz"
            write_occ3d_labels(os.path.join(self.root, gt_rel), f.semantics, f.mask_lidar, f.mask_camera)
            write_instances(os.path.join(self.root, f"gts/{name}/{sample_toks[i]}/instances.npz"), f.instances)
            infos[sample_toks[i]] = {"timestamp": ts, "ego_pose": ego, "gt_path": gt_rel,
                                     "prev": sample_toks[i - 1] if i else "",
                                     "next": sample_toks[i + 1] if i + 1 < n else "",
                                     "camera_sensor": cam_infos}
        self.scene_infos[name] = infos

        for iid, seq in sorted(boxes_by_inst.items()):
            inst_tok = token(name, "inst", iid)
            ann_toks = [token(name, "ann", iid, i) for i, _ in seq]
            classes = {b.class_id for _, b in seq}
            if len(classes) != 1:
                raise ValueError(f"scene {name}: instance {iid} changes class over time: {sorted(classes)}")
            t["instance"].append({"token": inst_tok, "category_token": token("category", category_of_occ3d_class(seq[0][1].class_id)),
                                  "nbr_annotations": len(seq), "first_annotation_token": ann_toks[0],
                                  "last_annotation_token": ann_toks[-1]})
            for k, (i, b) in enumerate(seq):
                speed = float(np.linalg.norm(np.asarray(b.velocity)[:2]))
                t["sample_annotation"].append({
                    "token": ann_toks[k], "sample_token": sample_toks[i], "instance_token": inst_tok,
                    "visibility_token": _visibility_token(scene.frames[i], iid),
                    "attribute_tokens": [token("attribute", a) for a in attribute_of(b.class_id, speed)],
                    "translation": [float(v) for v in b.center], "size": [float(v) for v in b.size],
                    "rotation": [float(v) for v in yaw_quat(float(b.yaw))],
                    "prev": ann_toks[k - 1] if k else "", "next": ann_toks[k + 1] if k + 1 < len(seq) else "",
                    "num_lidar_pts": int(b.num_lidar_pts), "num_radar_pts": 0})

        t["scene"].append({"token": token(name, "scene"), "log_token": log_tok, "nbr_samples": n,
                           "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                           "name": name, "description": scene.description or "synthetic town scene"})

    def close(self) -> None:
        """Write the JSON tables, the map and annotations.json."""
        map_tok = token("map", "synthetic-town")
        map_rel = f"maps/{map_tok}.png"
        os.makedirs(os.path.join(self.root, "maps"), exist_ok=True)
        cv2.imwrite(os.path.join(self.root, map_rel), np.full((64, 64), 255, np.uint8))
        self.t["map"] = [{"token": map_tok, "log_tokens": [r["token"] for r in self.t["log"]],
                          "category": "semantic_prior", "filename": map_rel}]
        for name in TABLES:
            with open(os.path.join(self.root, self.version, f"{name}.json"), "w") as fh:
                json.dump(self.t[name], fh)
        ann = {f"{s}_split": names for s, names in self.splits.items()}
        ann.setdefault("train_split", [])
        ann.setdefault("val_split", [])
        ann["scene_infos"] = self.scene_infos
        ann["grid"] = self.grid
        with open(os.path.join(self.root, "annotations.json"), "w") as fh:
            json.dump(ann, fh)


def write_nuscenes(scenes, root: str, version: str = "v1.0-trainval", jpeg_quality: int = 92) -> None:
    """Write an iterable of (split, SceneRecord) as one nuScenes-format dataset under ``root``."""
    w = NuScenesWriter(root, version, jpeg_quality)
    for split, scene in scenes:
        w.add_scene(scene, split)
    w.close()
