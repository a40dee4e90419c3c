"""A minimal ground-truth iterator over the Occ3D file layouts, for scoring saved predictions.

Kept small on purpose: the dataset readers of :mod:`sgetaichi.data` may later
replace it. It reads only the voxel labels.

Occ3D-nuScenes (``fmt="occ3d_nuscenes"``)
    ``<root>/gts/<scene_name>/<sample_token>/labels.npz`` (keys semantics,
    mask_lidar, mask_camera; uint8 (X, Y, Z)) and the per-voxel instance ids in
    ``<root>/gts/<scene_name>/<sample_token>/instances.npz`` (key instances).
    Scenes: the ``order`` given (a list of scene names, or a dict scene name ->
    list of sample tokens), else ``<root>/annotations.json``'s ``<split>_split``
    list (a split that it lacks, or a split asked for without the file, is an
    error listing the splits there are), else the ``scenes`` passed in, else
    every scene folder under ``gts/``.
    Frames within a scene: the order's token list; else by
    ``annotations.json``'s ``scene_infos[scene][token]["timestamp"]``; else
    sample-folder name order.

Occ3D-Waymo (``fmt="occ3d_waymo"``)
    ``<root>/<split>/<sequence>/<frame>_04.npz`` with keys semantics,
    instances, mask_camera, mask_lidar, infov. Scenes: the ``order`` list,
    else every sequence folder of the split (name order). Frames: by the
    frame number (the stem before ``_04`` read as an integer; name order for
    non-numeric stems). The sample token is that stem, e.g. ``000``.

Valid masks (``mask``): "camera" -> mask_camera (Waymo: mask_camera & infov),
"lidar" -> mask_lidar, "none" -> every voxel. ``GTFrame.camera`` is always the
camera mask (what the hidden-voxel figures need, whatever ``mask`` is).

Ego poses and the grid (for the hidden-voxel figures): :func:`sample_poses` reads
Occ3D-nuScenes' ``annotations.json`` ``scene_infos[scene][token]["ego_pose"]``
({translation, rotation wxyz}, ego -> global); :func:`grid_of` its ``grid`` entry, else
the Occ3D grid. The Occ3D-Waymo label files carry no poses.
"""
from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from sgetaichi.errors import DatasetError
from sgetaichi.data.occ3d_nuscenes import OCC3D_GRID
from sgetaichi.data.poses import check_quaternion, check_rigid, make_transform

FORMATS = ("occ3d_nuscenes", "occ3d_waymo")
MASKS = ("camera", "lidar", "none")
WAYMO_SUFFIX = "_04"


@dataclass
class GTSample:
    """Where one sample's ground truth lives."""

    scene: str
    token: str
    files: tuple            # the npz files read for it


@dataclass
class GTFrame:
    scene: str
    token: str
    semantics: np.ndarray   # (X, Y, Z) uint8 class ids
    instances: np.ndarray   # (X, Y, Z) int, 0 = no instance
    valid: np.ndarray       # (X, Y, Z) bool
    camera: np.ndarray | None = None   # (X, Y, Z) bool camera mask (Waymo: mask_camera & infov)


def _read_npz(path: Path, keys) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"ground-truth file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as f:
            missing = [k for k in keys if k not in f.files]
            if missing:
                raise KeyError(f"ground-truth file {path} lacks key(s) {missing}; has {f.files}")
            return {k: f[k] for k in keys}
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error, AttributeError, TypeError) as e:
        raise ValueError(f"ground-truth file {path} is corrupt or not an npz: {e}") from e


def _check_shapes(arrays: dict, where: Path) -> None:
    shape = arrays["semantics"].shape
    if len(shape) != 3:
        raise ValueError(f"{where}: semantics must be (X, Y, Z), got shape {shape}")
    for k, a in arrays.items():
        if a.shape != shape:
            raise ValueError(f"{where}: {k} has shape {a.shape}, semantics has {shape}")
        if not np.issubdtype(a.dtype, np.integer) and a.dtype != np.bool_:
            raise ValueError(f"{where}: {k} has dtype {a.dtype}, expected integers")


def _load_order(order) -> dict | None:
    """Normalise an order (path to json, list of scenes, or dict scene -> tokens) to a dict."""
    if order is None:
        return None
    if isinstance(order, (str, Path)):
        p = Path(order)
        try:
            order = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"order file {p} cannot be read as json: {e}") from e
    if isinstance(order, list):
        return {str(s): None for s in order}
    if isinstance(order, dict):
        return {str(s): (None if t is None else [str(x) for x in t]) for s, t in order.items()}
    raise ValueError(f"order must be a list of scene names or a dict scene -> sample tokens, got "
                     f"{type(order).__name__}")


def nuscenes_splits(ann: dict) -> list[str]:
    """The split names of an Occ3D ``annotations.json`` dict (its ``<split>_split`` keys)."""
    return sorted(k[: -len("_split")] for k in ann if k.endswith("_split"))


def _frame_key(stem: str):
    return (0, int(stem), stem) if stem.isdigit() else (1, 0, stem)


def list_samples(fmt: str, root, split: str | None = None, order=None, scenes=None) -> list[GTSample]:
    """The samples of a split in evaluation order (scene by scene, frames in time order)."""
    root = Path(root)
    order = _load_order(order)
    if fmt == "occ3d_nuscenes":
        return _list_nuscenes(root, split, order, scenes)
    if fmt == "occ3d_waymo":
        return _list_waymo(root, split, order)
    raise ValueError(f"unknown ground-truth format {fmt!r}; known: {FORMATS}")


def _list_nuscenes(root: Path, split, order, scenes) -> list[GTSample]:
    gts = root / "gts"
    if not gts.is_dir():
        raise FileNotFoundError(f"Occ3D-nuScenes ground truth folder {gts} does not exist")
    ann_path = root / "annotations.json"
    infos = {}
    split_scenes = None
    if ann_path.is_file():
        try:
            ann = json.loads(ann_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{ann_path} cannot be read as json: {e}") from e
        infos = ann.get("scene_infos", {}) or {}
        if split is not None and order is None:
            if f"{split}_split" not in ann:
                raise DatasetError(f"{ann_path} has no split {split!r}; its splits: {nuscenes_splits(ann)}")
            split_scenes = [str(s) for s in ann[f"{split}_split"]]
    elif split is not None and order is None and scenes is None:
        raise DatasetError(f"split {split!r} asked for, but {ann_path} (the Occ3D split lists) does not exist; "
                           "pass an order of scenes instead")
    if order is not None:
        scene_list = list(order)
    elif split_scenes is not None:
        scene_list = split_scenes
    elif scenes is not None:
        scene_list = [str(s) for s in scenes]
    else:
        scene_list = sorted(p.name for p in gts.iterdir() if p.is_dir())
    out = []
    for scene in scene_list:
        tokens = order.get(scene) if order is not None else None
        if tokens is None:
            scene_dir = gts / scene
            if not scene_dir.is_dir():
                raise FileNotFoundError(f"scene {scene}: ground truth folder {scene_dir} does not exist")
            tokens = sorted(p.name for p in scene_dir.iterdir() if p.is_dir())
            info = infos.get(scene)
            if info and all(t in info and "timestamp" in info[t] for t in tokens):
                tokens.sort(key=lambda t: info[t]["timestamp"])
        for t in tokens:
            d = gts / scene / t
            out.append(GTSample(scene, t, (d / "labels.npz", d / "instances.npz")))
    return out


def _list_waymo(root: Path, split, order) -> list[GTSample]:
    if split is None:
        raise ValueError("Occ3D-Waymo ground truth needs a split (the folder under the root)")
    base = root / split
    if not base.is_dir():
        there = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        raise DatasetError(f"Occ3D-Waymo split folder {base} does not exist; the splits under {root}: {there}")
    seqs = list(order) if order is not None else sorted(p.name for p in base.iterdir() if p.is_dir())
    out = []
    for seq in seqs:
        d = base / seq
        if not d.is_dir():
            raise FileNotFoundError(f"sequence {seq}: folder {d} does not exist")
        tokens = order.get(seq) if order is not None else None
        if tokens is None:
            stems = [p.name[: -len(WAYMO_SUFFIX + ".npz")] for p in d.glob(f"*{WAYMO_SUFFIX}.npz")]
            tokens = sorted(stems, key=_frame_key)
        for t in tokens:
            out.append(GTSample(seq, t, (d / f"{t}{WAYMO_SUFFIX}.npz",)))
    return out


def read_sample(fmt: str, sample: GTSample, mask: str = "camera") -> GTFrame:
    """Read one sample's semantics, instance ids and valid mask."""
    if mask not in MASKS:
        raise ValueError(f"mask must be one of {MASKS}, got {mask!r}")
    if fmt == "occ3d_nuscenes":
        labels_path, inst_path = sample.files
        arrays = _read_npz(labels_path, ("semantics", "mask_lidar", "mask_camera"))
        arrays["instances"] = _read_npz(inst_path, ("instances",))["instances"]
        _check_shapes(arrays, labels_path.parent)
        camera = arrays["mask_camera"] != 0
        valid = {"camera": camera, "lidar": arrays["mask_lidar"] != 0}.get(mask)
    elif fmt == "occ3d_waymo":
        (path,) = sample.files
        arrays = _read_npz(path, ("semantics", "instances", "mask_camera", "mask_lidar", "infov"))
        _check_shapes(arrays, path)
        camera = (arrays["mask_camera"] != 0) & (arrays["infov"] != 0)
        valid = {"camera": camera, "lidar": arrays["mask_lidar"] != 0}.get(mask)
    else:
        raise ValueError(f"unknown ground-truth format {fmt!r}; known: {FORMATS}")
    if valid is None:
        valid = np.ones(arrays["semantics"].shape, dtype=bool)
    return GTFrame(sample.scene, sample.token, arrays["semantics"], arrays["instances"], valid, camera)


def _annotations(root: Path, why: str) -> tuple[Path, dict]:
    path = Path(root) / "annotations.json"
    if not path.is_file():
        raise DatasetError(f"{why} needs {path} (the Occ3D annotation index with the ego poses); it does not exist")
    try:
        return path, json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path} cannot be read as json: {e}") from e


def sample_poses(fmt: str, root, samples, why: str = "hidden-voxel scoring") -> dict:
    """{(scene, token): (4, 4) float64 ego_to_global} for ``samples``, or DatasetError naming the file
    and the sample whose pose is missing or not a finite rigid transform (NaN poses included)."""
    if fmt != "occ3d_nuscenes":
        raise DatasetError(f"{why} needs ego poses, and the {fmt} ground-truth files carry none "
                           f"(only occ3d_nuscenes' annotations.json has them)")
    path, ann = _annotations(root, why)
    infos = ann.get("scene_infos") or {}
    out = {}
    for s in samples:
        where = f"{path}: scene_infos[{s.scene!r}][{s.token!r}]['ego_pose']"
        rec = (infos.get(s.scene) or {}).get(s.token, {}).get("ego_pose")
        if not isinstance(rec, dict) or "rotation" not in rec or "translation" not in rec:
            raise DatasetError(f"{where} is missing; {why} needs every sample's ego pose "
                               "({translation, rotation})")
        t = np.asarray(rec["translation"], dtype=np.float64)
        if t.shape != (3,) or not np.isfinite(t).all():
            raise DatasetError(f"{where}: translation must be 3 finite numbers, got {rec['translation']!r}")
        out[(s.scene, s.token)] = check_rigid(make_transform(check_quaternion(rec["rotation"], where), t), where)
    return out


def grid_of(fmt: str, root, why: str = "hidden-voxel scoring") -> dict:
    """The grid {"range", "voxel_size", "shape"} of the ground truth: annotations.json's ``grid``
    entry (the synthetic world writes one), else the Occ3D-nuScenes grid."""
    if fmt != "occ3d_nuscenes":
        raise DatasetError(f"{why}: the {fmt} ground-truth files record no grid or poses")
    _, ann = _annotations(root, why)
    return ann.get("grid") or OCC3D_GRID


def iter_frames(fmt: str, root, split=None, mask: str = "camera", order=None, scenes=None) -> Iterator[GTFrame]:
    """Every frame of a split, scene by scene in time order (see the module docstring)."""
    for s in list_samples(fmt, root, split, order, scenes):
        yield read_sample(fmt, s, mask)
