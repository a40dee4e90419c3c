"""An mmdet3d (v1.1 format) Waymo info pickle, as TrackOcc uses, converted into the sgetaichi info
file that :class:`sgetaichi.data.Occ3DWaymo` reads (what ``tools/prepare_waymo.py`` does).

The pickle holds ``{"metainfo": ..., "data_list": [info, ...]}`` with, per frame, ``sample_idx``
(split * 1e6 + sequence * 1000 + frame), ``timestamp`` (us), ``ego2global`` (4x4),
``images[CAM] = {img_path, cam2img, lidar2cam, height?, width?}`` (mmdet3d's Waymo "lidar" frame
is the vehicle frame, so cam_to_ego = inv(lidar2cam)) and ``lidar_points = {lidar_path,
num_pts_feats?}``. Image paths are joined with ``<data-root>/<split dir>/image_<k>`` (k = camera
position in CAM_FRONT, CAM_FRONT_LEFT, CAM_FRONT_RIGHT, CAM_SIDE_LEFT, CAM_SIDE_RIGHT) and LiDAR
paths with ``<data-root>/<split dir>/velodyne`` as TrackOcc's data_prefix does; labels are
``<occ-root>/<split dir>/<sequence:03d>/<frame:03d>_04.npz``. The info file stores paths
relative to --occ-root (the reader's root).
"""
from __future__ import annotations

import os
import pickle

from .errors import DatasetError

WAYMO_CAMS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_SIDE_LEFT", "CAM_SIDE_RIGHT")


def convert_waymo_infos(pkl_path: str, data_root: str, occ_root: str, split: str, out: str,
                        grid: dict | None = None) -> int:
    """Write the info file ``out`` for ``split`` ("train", "val", "test"); returns the number of frames."""
    import cv2
    import numpy as np

    from .formats.waymo_writer import WAYMO_SPLIT_DIRS
    from .frame_info import FrameInfo, check_scene_chain, write_info
    from .occ3d_nuscenes import OCC3D_GRID
    from .poses import check_rigid

    try:
        with open(pkl_path, "rb") as fh:
            data = pickle.load(fh)
        infos = data["data_list"]
    except (OSError, pickle.UnpicklingError, KeyError, TypeError, EOFError) as exc:
        raise DatasetError(f"{pkl_path}: not an mmdet3d info pickle with 'data_list' ({exc!r})") from exc
    sdir = WAYMO_SPLIT_DIRS[split]
    infos = sorted(infos, key=lambda i: int(i["sample_idx"]))
    frames, sizes = [], {}
    seqs: dict = {}
    for info in infos:
        seqs.setdefault(int(info["sample_idx"]) // 1000 % 1000, []).append(info)
    for si, (seq, seq_infos) in enumerate(sorted(seqs.items())):
        toks = [str(int(i["sample_idx"])) for i in seq_infos]
        scene_frames = []
        for fi, info in enumerate(seq_infos):
            where = f"{pkl_path}: sample_idx {toks[fi]}"
            names, paths, ks, c2e, wh = [], [], [], [], []
            for ci, cam in enumerate(WAYMO_CAMS):
                if cam not in info["images"]:
                    continue
                img = info["images"][cam]
                path = os.path.join(data_root, sdir, f"image_{ci}", img["img_path"])
                if "width" in img and "height" in img:
                    size = (int(img["width"]), int(img["height"]))
                else:      # read the real size once per camera
                    if cam not in sizes:
                        im = cv2.imread(path)
                        if im is None:
                            raise DatasetError(f"{where}: {path}: image file not found or corrupt")
                        sizes[cam] = (im.shape[1], im.shape[0])
                    size = sizes[cam]
                names.append(cam)
                paths.append(path)
                ks.append(np.asarray(img["cam2img"], np.float64)[:3, :3])
                c2e.append(np.linalg.inv(check_rigid(img["lidar2cam"], f"{where}, {cam} lidar2cam")))
                wh.append(size)
            frame = int(info["sample_idx"]) % 1000
            scene_frames.append(FrameInfo(
                scene=f"{sdir}-{seq:03d}", scene_index=si, frame_index=fi, token=toks[fi],
                prev=toks[fi - 1] if fi else "", next=toks[fi + 1] if fi + 1 < len(toks) else "",
                timestamp_us=int(info["timestamp"]), cam_names=names, image_paths=paths, intrinsics=np.stack(ks),
                cam_to_ego=np.stack(c2e), image_sizes=wh,
                ego_to_global=check_rigid(info["ego2global"], f"{where}, ego2global"),
                labels_path=os.path.join(occ_root, sdir, f"{seq:03d}", f"{frame:03d}_04.npz"), instances_path=None,
                label_format="occ3d_waymo",
                lidar_path=os.path.join(data_root, sdir, "velodyne", info["lidar_points"]["lidar_path"]),
                lidar_to_ego=np.eye(4), lidar_columns=int(info["lidar_points"].get("num_pts_feats", 6))))
        check_scene_chain(scene_frames)
        frames.extend(scene_frames)
    write_info(out, occ_root, frames, dataset="occ3d_waymo", split=split, class_table="occ3d_waymo",
               grid=grid or OCC3D_GRID)
    return len(frames)
