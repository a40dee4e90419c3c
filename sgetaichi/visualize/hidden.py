"""Hidden voxels: places seen earlier in a scene that the cameras do not see now.

The voxels of frame t that are hidden are those outside ``mask_camera_t`` that
contain the centre of a voxel that was inside ``mask_camera_s`` for some earlier
frame s of the same scene, that centre carried into frame t's ego frame by
``ego_to_global_t^-1 . ego_to_global_s``. Indexing is ``floor((p - origin) / voxel_size)``
per axis (the grid's [x, y, z] order); centres that land outside the grid are dropped.

This is the figure tools' own copy of the rule; the occlusion metrics compute the
same set, and the two should become one function.
"""
from __future__ import annotations

import numpy as np


def voxel_centres(index: np.ndarray, origin, voxel_size) -> np.ndarray:
    """(N, 3) integer voxel indices -> (N, 3) float64 centres in metres: origin + (index + 0.5) * voxel_size."""
    o = np.asarray(origin, np.float64).reshape(1, 3)
    v = np.broadcast_to(np.asarray(voxel_size, np.float64), (3,)).reshape(1, 3)
    return o + (np.asarray(index, np.float64) + 0.5) * v


def hidden_voxels(mask_camera, ego_to_global, origin, voxel_size) -> np.ndarray:
    """The hidden voxels of every frame of one scene (see the module docstring).

    Args:
        mask_camera: (T, X, Y, Z) bool, frame t's camera-visibility mask, frames in time order.
        ego_to_global: (T, 4, 4) float64 ego poses of the same frames.
        origin: (3,) metres, the grid's lower corner (``pc_range[:3]``).
        voxel_size: metres (a float, or three per-axis sizes).

    Returns:
        (T, X, Y, Z) bool; frame 0 has no hidden voxel.
    """
    masks = np.asarray(mask_camera, dtype=bool)
    poses = np.asarray(ego_to_global, dtype=np.float64)
    if masks.ndim != 4:
        raise ValueError(f"hidden_voxels: mask_camera must be (T, X, Y, Z), got shape {masks.shape}")
    if poses.shape != (masks.shape[0], 4, 4):
        raise ValueError(f"hidden_voxels: ego_to_global must be ({masks.shape[0]}, 4, 4), got {poses.shape}")
    shape = np.array(masks.shape[1:])
    o = np.asarray(origin, np.float64).reshape(1, 3)
    v = np.broadcast_to(np.asarray(voxel_size, np.float64), (3,)).reshape(1, 3)
    out = np.zeros_like(masks)
    seen = []   # (N_s, 3) global coordinates of the voxel centres each earlier frame saw
    for t in range(masks.shape[0]):
        if seen:
            glob = np.concatenate(seen)
            to_ego = np.linalg.inv(poses[t])
            p = glob @ to_ego[:3, :3].T + to_ego[:3, 3]
            idx = np.floor((p - o) / v).astype(np.int64)
            inside = np.all((idx >= 0) & (idx < shape), axis=1)
            idx = idx[inside]
            hid = np.zeros(masks.shape[1:], bool)
            hid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
            out[t] = hid & ~masks[t]
        c = voxel_centres(np.argwhere(masks[t]), o[0], v[0])
        seen.append(c @ poses[t][:3, :3].T + poses[t][:3, 3])
    return out


def best_window(counts, length: int) -> int:
    """The first frame of the ``length`` consecutive frames with the most hidden voxels in all.

    ``counts`` (T,) per-frame hidden-voxel counts; ties go to the earliest window; a scene
    shorter than ``length`` gives 0.
    """
    c = np.asarray(counts, np.float64)
    if length < 1:
        raise ValueError(f"best_window: length must be >= 1, got {length}")
    if len(c) <= length:
        return 0
    sums = np.convolve(c, np.ones(length), mode="valid")
    return int(np.argmax(sums))


__all__ = ["voxel_centres", "hidden_voxels", "best_window"]
