"""Reading and writing the per-frame voxel label files, with validation.

Files (all ``np.savez_compressed``; every array indexed [X, Y, Z]):

* Occ3D-nuScenes ``labels.npz``: ``semantics`` uint8 class ids (17 = free),
  ``mask_lidar`` and ``mask_camera`` uint8 0/1 - exactly as the released files.
* sgetaichi ``instances.npz`` (beside ``labels.npz``): ``instances`` uint16,
  the per-voxel instance id; 0 = no instance (stuff or free); an id is unique in
  its scene and the same object keeps it in every frame. Synthetic data: the
  generator's object id; real nuScenes: the ids ``tools/prepare_nuscenes.py``
  assigns from the boxes (1-based, order of first appearance in the scene).
* Occ3D-Waymo / TrackOcc ``<frame:03d>_04.npz``: ``semantics`` uint8 (15 = free),
  ``instances`` uint16 (0 = none), ``mask_lidar``, ``mask_camera``, ``infov``
  uint8 0/1 (TrackOcc reads the three masks with ``.astype(bool)``).

Every reader raises :class:`DatasetError` naming the file and the reason for a
missing, truncated or corrupt file, a missing key, or a wrong shape or dtype.
"""
from __future__ import annotations

import os
import zipfile

import numpy as np

from .errors import DatasetError

OCC3D_LABEL_KEYS = ("semantics", "mask_lidar", "mask_camera")
WAYMO_LABEL_KEYS = ("semantics", "instances", "mask_lidar", "mask_camera", "infov")


def save_npz(path: str, **arrays) -> None:
    """Write ``arrays`` to ``path`` compressed, creating folders; atomic (temp file + rename)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def load_npz(path: str, keys, shape=None) -> dict:
    """Load ``keys`` from the npz file ``path`` as numpy arrays of equal shape.

    Args:
        keys: names that must be present.
        shape: expected (X, Y, Z) or None to take the first array's shape.
    Raises:
        DatasetError: missing/corrupt/truncated file, missing key, shape mismatch.
    """
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: label file not found")
    out = {}
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in keys if k not in data.files]
            if missing:
                raise DatasetError(f"{path}: missing key(s) {missing}; the file has {sorted(data.files)}")
            for k in keys:
                out[k] = np.asarray(data[k])
    except DatasetError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
        raise DatasetError(f"{path}: corrupt or truncated npz file ({type(exc).__name__}: {exc})") from exc
    ref = tuple(shape) if shape is not None else out[keys[0]].shape
    if len(ref) != 3:
        raise DatasetError(f"{path}: '{keys[0]}' must be a 3-D [X, Y, Z] grid, got shape {ref}")
    for k, a in out.items():
        if a.shape != ref:
            raise DatasetError(f"{path}: '{k}' has shape {a.shape}, expected {ref}")
    return out


def _check_dtype(path: str, key: str, arr: np.ndarray, allowed) -> None:
    if arr.dtype not in [np.dtype(d) for d in allowed]:
        raise DatasetError(f"{path}: '{key}' has dtype {arr.dtype}, expected one of {[np.dtype(d).name for d in allowed]}")


def _check_mask(path: str, key: str, arr: np.ndarray) -> np.ndarray:
    _check_dtype(path, key, arr, (np.uint8, np.bool_))
    if arr.dtype == np.uint8 and arr.max(initial=0) > 1:
        raise DatasetError(f"{path}: '{key}' must hold 0/1, found value {int(arr.max())}")
    return arr.astype(bool)


def _check_semantics(path: str, arr: np.ndarray, num_classes: int) -> np.ndarray:
    _check_dtype(path, "semantics", arr, (np.uint8,))
    if arr.max(initial=0) >= num_classes:
        raise DatasetError(f"{path}: 'semantics' holds class id {int(arr.max())} >= {num_classes} classes")
    return arr


def _check_instances(path: str, arr: np.ndarray) -> np.ndarray:
    _check_dtype(path, "instances", arr, (np.uint8, np.uint16, np.int16, np.int32, np.int64))
    if arr.dtype.kind == "i" and arr.min(initial=0) < 0:
        raise DatasetError(f"{path}: 'instances' holds negative id {int(arr.min())}")
    return arr


def read_occ3d_labels(path: str, shape=None, num_classes: int = 18) -> dict:
    """Occ3D-nuScenes labels.npz -> {'semantics': uint8, 'mask_lidar': bool, 'mask_camera': bool}, each (X, Y, Z)."""
    d = load_npz(path, OCC3D_LABEL_KEYS, shape)
    return {
        "semantics": _check_semantics(path, d["semantics"], num_classes),
        "mask_lidar": _check_mask(path, "mask_lidar", d["mask_lidar"]),
        "mask_camera": _check_mask(path, "mask_camera", d["mask_camera"]),
    }


def read_instances(path: str, shape=None) -> np.ndarray:
    """sgetaichi instances.npz -> (X, Y, Z) integer instance ids (0 = none)."""
    return _check_instances(path, load_npz(path, ("instances",), shape)["instances"])


def read_waymo_labels(path: str, shape=None, num_classes: int = 16) -> dict:
    """Occ3D-Waymo / TrackOcc ``*_04.npz`` -> semantics uint8, instances int, and bool masks."""
    d = load_npz(path, WAYMO_LABEL_KEYS, shape)
    return {
        "semantics": _check_semantics(path, d["semantics"], num_classes),
        "instances": _check_instances(path, d["instances"]),
        "mask_lidar": _check_mask(path, "mask_lidar", d["mask_lidar"]),
        "mask_camera": _check_mask(path, "mask_camera", d["mask_camera"]),
        "infov": _check_mask(path, "infov", d["infov"]),
    }


def write_occ3d_labels(path: str, semantics, mask_lidar, mask_camera) -> None:
    save_npz(path, semantics=np.asarray(semantics, np.uint8), mask_lidar=np.asarray(mask_lidar, np.uint8),
             mask_camera=np.asarray(mask_camera, np.uint8))


def write_instances(path: str, instances) -> None:
    inst = np.asarray(instances)
    if inst.size and (inst.min() < 0 or inst.max() > np.iinfo(np.uint16).max):
        raise ValueError(f"{path}: instance ids must lie in 0..65535")
    save_npz(path, instances=inst.astype(np.uint16))


def write_waymo_labels(path: str, semantics, instances, mask_lidar, mask_camera, infov) -> None:
    save_npz(path, semantics=np.asarray(semantics, np.uint8), instances=np.asarray(instances, np.uint16),
             mask_lidar=np.asarray(mask_lidar, np.uint8), mask_camera=np.asarray(mask_camera, np.uint8),
             infov=np.asarray(infov, np.uint8))
