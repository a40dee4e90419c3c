"""Rigid transforms on the host: quaternions <-> matrices, validation, relative motion.

Quaternions are (w, x, y, z) as nuScenes stores them; transforms are float64
(4, 4) matrices named ``a_to_b``.
"""
from __future__ import annotations

import numpy as np

from .errors import DatasetError


def quat_to_matrix(q) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) -> (3, 3) rotation matrix, float64."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def make_transform(rotation, translation) -> np.ndarray:
    """(4, 4) float64 transform from a (3, 3) matrix or (4,) wxyz quaternion and a (3,) translation in metres."""
    rot = np.asarray(rotation, dtype=np.float64)
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(rot) if rot.shape == (4,) else rot
    t[:3, 3] = np.asarray(translation, dtype=np.float64)
    return t


def yaw_quat(yaw: float) -> np.ndarray:
    """(4,) wxyz quaternion of a rotation by ``yaw`` radians about z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def check_rigid(t, what: str, atol: float = 1e-5) -> np.ndarray:
    """Return ``t`` as a float64 (4, 4) array, or raise DatasetError naming ``what``.

    Rigid: finite, orthonormal rotation with determinant +1, last row 0 0 0 1.
    """
    arr = np.asarray(t, dtype=np.float64)
    if arr.shape != (4, 4):
        raise DatasetError(f"{what}: transform must be 4x4, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise DatasetError(f"{what}: transform holds non-finite values (NaN or inf)")
    rot = arr[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=atol) or np.linalg.det(rot) < 0:
        raise DatasetError(f"{what}: transform is not rigid (rotation not orthonormal with det +1)")
    if not np.allclose(arr[3], [0, 0, 0, 1], atol=atol):
        raise DatasetError(f"{what}: transform is not rigid (last row {arr[3].tolist()} != [0, 0, 0, 1])")
    return arr


def check_quaternion(q, what: str) -> np.ndarray:
    """A finite (4,) quaternion of unit norm (to 1e-3), or DatasetError naming ``what``."""
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (4,) or not np.isfinite(arr).all():
        raise DatasetError(f"{what}: rotation must be 4 finite numbers (w, x, y, z), got {q!r}")
    if abs(np.linalg.norm(arr) - 1.0) > 1e-3:
        raise DatasetError(f"{what}: rotation quaternion has norm {np.linalg.norm(arr):.6f}, not 1 (non-rigid pose)")
    return arr


def relative_motion(prev_ego_to_global: np.ndarray, ego_to_global: np.ndarray) -> np.ndarray:
    """(4, 4) prev-ego -> current-ego transform: maps a point fixed in the world from the
    previous ego frame into the current one (``inv(cur) @ prev``)."""
    return np.linalg.inv(ego_to_global) @ prev_ego_to_global
