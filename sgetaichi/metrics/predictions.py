"""The prediction file format shared by the model's test tool and ``tools/eval_predictions.py``.

One ``.npz`` per sample at ``<pred_dir>/<scene_name>/<sample_token>.npz`` with
two arrays of one shape (X, Y, Z), indexed [x, y, z] like the Occ3D labels:

- ``semantics``: uint8 class ids of the dataset's class table (free included).
- ``instances``: uint16 or int32 instance ids, 0 = no instance; ids need only be
  consistent within a scene (the tracks), not across scenes.

``scene_name`` is the nuScenes scene name (Occ3D-nuScenes) or the sequence
folder name (Occ3D-Waymo); ``sample_token`` is the nuScenes sample token, or
for Occ3D-Waymo the frame's file stem without the ``_04`` suffix (``000_04.npz``
-> ``000``). Files are written with ``np.savez_compressed``.
"""
from __future__ import annotations

import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

_INSTANCE_DTYPES = (np.uint8, np.uint16, np.int32, np.uint32, np.int64)


def prediction_path(pred_dir, scene_name: str, sample_token: str) -> Path:
    """Where the prediction of one sample lives."""
    return Path(pred_dir) / str(scene_name) / f"{sample_token}.npz"


def _validate(semantics: np.ndarray, instances: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray]:
    if semantics.ndim != 3:
        raise ValueError(f"{where}: semantics must be (X, Y, Z), got shape {semantics.shape}")
    if instances.shape != semantics.shape:
        raise ValueError(f"{where}: instances shape {instances.shape} != semantics shape {semantics.shape}")
    if not np.issubdtype(semantics.dtype, np.integer) or not np.issubdtype(instances.dtype, np.integer):
        raise ValueError(f"{where}: semantics/instances must be integer arrays, got "
                         f"{semantics.dtype}/{instances.dtype}")
    if semantics.size and (int(semantics.min()) < 0 or int(semantics.max()) > 255):
        raise ValueError(f"{where}: semantics must be class ids in 0..255 (uint8)")
    if instances.size and np.issubdtype(instances.dtype, np.signedinteger) and int(instances.min()) < 0:
        raise ValueError(f"{where}: instances has negative ids; 0 means no instance")
    if instances.size and int(instances.max()) > np.iinfo(np.int32).max:
        raise ValueError(f"{where}: instance ids must fit int32")
    return semantics.astype(np.uint8, copy=False), instances


def save_prediction(path, semantics, instances) -> Path:
    """Write one sample's prediction; creates parent folders.

    Args:
        path: the ``.npz`` file (see :func:`prediction_path`).
        semantics: (X, Y, Z) int class ids (numpy or torch), stored as uint8.
        instances: (X, Y, Z) int ids >= 0, stored as uint16 when they fit, else int32.
    """
    from .panoptic_tracking import _to_numpy

    path = Path(path)
    sem, inst = _validate(_to_numpy(semantics, "semantics"), _to_numpy(instances, "instances"), str(path))
    inst = inst.astype(np.uint16 if (inst.size == 0 or int(inst.max()) <= 65535) else np.int32, copy=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, semantics=sem, instances=inst)
    os.replace(tmp, path)   # a crash never leaves a half-written prediction behind
    return path


def load_prediction(path) -> tuple[np.ndarray, np.ndarray]:
    """Read one sample's prediction: (semantics uint8 (X, Y, Z), instances (X, Y, Z) int).

    Raises FileNotFoundError / ValueError naming the file when it is missing,
    corrupt, lacks a key, or holds arrays of the wrong shape or dtype.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"prediction file {path} does not exist")
    try:
        f = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise ValueError(f"prediction file {path} is corrupt or not an npz: {e}") from e
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise ValueError(f"prediction file {path} is a single array, not an npz with semantics and instances")
    with f:
        missing = [k for k in ("semantics", "instances") if k not in f.files]
        if missing:
            raise ValueError(f"prediction file {path} lacks key(s) {missing}; has {f.files}")
        try:
            sem, inst = f["semantics"], f["instances"]
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error) as e:
            raise ValueError(f"prediction file {path} is corrupt: {e}") from e
    if inst.dtype not in _INSTANCE_DTYPES:
        raise ValueError(f"prediction file {path}: instances dtype {inst.dtype} is not an integer id type")
    return _validate(sem, inst, f"prediction file {path}")
