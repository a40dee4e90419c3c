"""Hidden voxels: voxels the cameras do not see now but saw earlier in the scene.

For frame t of a scene, a voxel v is **hidden** when

- v is not in ``mask_camera_t``, and
- v contains the centre c of a voxel that was in ``mask_camera_s`` for some
  earlier frame s < t of the same scene, that centre moved into frame t's ego
  frame by the ego poses: ``p = (ego_to_global_t^-1 . ego_to_global_s) c``.

"v contains p" means ``floor((p - origin) / voxel_size) == index(v)``; points that
land outside the grid are dropped. Its **age** is t - s for the latest such s
(how many frames ago it was last visible), binned as 1-2, 3-5 and 6 or more.

Every earlier frame's centres are moved directly into frame t with the product of
the two poses. Warping one running "last seen" volume forward frame by frame would
be cheaper, but each step re-voxelises: it snaps every moved point back to a voxel
centre, so sub-voxel ego motion is lost at every step and the errors add up (an ego
creeping 0.3 voxels a frame would never move the running volume at all, while the
direct warp moves frame s's centres by 0.3 (t - s) voxels). The direct form costs
sum over s < t of |mask_camera_s| point transforms per frame: about 40 x 30 000
points per frame for the 100 x 100 x 8 tiny world, a few tens of milliseconds.

These voxels are meaningful only where the labels are complete behind occluders
(the synthetic world; see docs/data.md). The functions below are plain numpy.
"""
from __future__ import annotations

import numbers

import numpy as np

# (label, first age, last age or None for no upper end): frames since last visible
AGE_BINS = (("1-2", 1, 2), ("3-5", 3, 5), ("6+", 6, None))


def parse_grid(grid, name: str = "grid") -> tuple[np.ndarray, float]:
    """(origin (3,) float64 metres, voxel size float metres) of a grid.

    ``grid``: the data readers' dict ``{"range": [x0, y0, z0, x1, y1, z1], "voxel_size": v, ...}``
    or a pair ``(origin (3,), voxel_size)``. Raises ValueError naming ``name`` otherwise.
    """
    try:
        if isinstance(grid, dict):
            origin, size = np.asarray(grid["range"], np.float64)[:3], grid["voxel_size"]
            if len(grid["range"]) != 6:
                raise ValueError
        else:
            origin, size = grid
            origin = np.asarray(origin, np.float64)
        size = float(size) if isinstance(size, numbers.Real) and not isinstance(size, bool) else float("nan")
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{name} must be a dict with 'range' (6 numbers, metres) and 'voxel_size', or "
                         f"(origin (3,), voxel_size), got {grid!r}") from None
    if origin.shape != (3,) or not np.isfinite(origin).all() or not (np.isfinite(size) and size > 0):
        raise ValueError(f"{name}: origin must be 3 finite numbers and voxel_size a positive number, got {grid!r}")
    return origin, size


def check_pose(ego_to_global, where: str) -> np.ndarray:
    """``ego_to_global`` as a (4, 4) float64 array; ValueError naming ``where`` if it is missing,
    not (4, 4), not finite (NaN poses) or its last row is not [0, 0, 0, 1]."""
    if ego_to_global is None:
        raise ValueError(f"{where}: ego_to_global is missing; hidden-voxel scoring needs every frame's ego pose")
    if not isinstance(ego_to_global, np.ndarray):
        try:
            import torch

            if isinstance(ego_to_global, torch.Tensor):
                ego_to_global = ego_to_global.detach().cpu().numpy()
        except ImportError:  # pragma: no cover - torch is a hard dependency of the project
            pass
    t = np.asarray(ego_to_global, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"{where}: ego_to_global must be a (4, 4) matrix, got shape {t.shape}")
    if not np.isfinite(t).all():
        raise ValueError(f"{where}: ego_to_global has non-finite values (NaN or inf): {t.tolist()}")
    if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{where}: ego_to_global's last row must be [0, 0, 0, 1], got {t[3].tolist()}")
    return t


def voxel_centres(mask: np.ndarray, origin: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) float64 metres: the centres origin + (index + 0.5) * voxel_size of the True voxels
    of ``mask`` (X, Y, Z), in the mask's own ego frame."""
    idx = np.argwhere(mask)
    return origin + (idx + 0.5) * voxel_size


def voxels_containing(points: np.ndarray, origin: np.ndarray, voxel_size: float, shape) -> np.ndarray:
    """int64 (M,) flat [x, y, z] indices of the voxels of a grid ``shape`` that contain ``points``
    (N, 3) metres: floor((p - origin) / voxel_size); points outside the grid are dropped (M <= N)."""
    idx = np.floor((points - origin) / voxel_size).astype(np.int64)
    inside = ((idx >= 0) & (idx < np.asarray(shape))).all(axis=1)
    return np.ravel_multi_index(tuple(idx[inside].T), tuple(shape))


def age_bin(age: np.ndarray) -> np.ndarray:
    """int (N,) index into :data:`AGE_BINS` of ages (N,) >= 1 (frames since last visible)."""
    out = np.full(age.shape, len(AGE_BINS) - 1, dtype=np.intp)
    for b in range(len(AGE_BINS) - 2, -1, -1):
        out[age <= AGE_BINS[b][2]] = b
    return out


class SceneVisibility:
    """The camera-visible voxel centres of a scene's earlier frames, with their poses.

    ``last_seen`` gives, for the grid of the current frame, the latest earlier frame
    whose visible voxel centres land in each voxel; ``add`` records the current frame
    afterwards. Memory: the centres of every earlier frame of the open scene (float64
    (N_s, 3) each).
    """

    def __init__(self):
        self.frames: list[tuple[int, np.ndarray, np.ndarray]] = []  # (s, centres (N_s, 3) ego s, ego_to_global_s)

    def last_seen(self, ego_to_global: np.ndarray, origin: np.ndarray, voxel_size: float, shape) -> np.ndarray:
        """int64 ``shape``: the latest earlier frame s whose camera-visible centres, moved by
        ego_to_global_t^-1 . ego_to_global_s, fall in the voxel; -1 where none does."""
        last = np.full(int(np.prod(shape)), -1, dtype=np.int64)
        to_t = np.linalg.inv(ego_to_global)
        for s, centres, pose in self.frames:  # ascending s: a later frame overwrites an earlier one
            rel = to_t @ pose
            flat = voxels_containing(centres @ rel[:3, :3].T + rel[:3, 3], origin, voxel_size, shape)
            last[flat] = s
        return last.reshape(shape)

    def add(self, frame: int, camera_mask: np.ndarray, ego_to_global: np.ndarray, origin: np.ndarray,
            voxel_size: float) -> None:
        self.frames.append((int(frame), voxel_centres(camera_mask, origin, voxel_size), ego_to_global))


def hidden_scores(confusion: np.ndarray, segmentation_scores) -> dict:
    """The hidden-voxel results from per-age-bin confusion matrices (B, C, C) [gt, pred].

    ``segmentation_scores(matrix)`` -> dict with mIoU, IoU and per_class_IoU (the metric's own).
    Returns mIoU_hidden, IoU_hidden, per_class_IoU_hidden, num_hidden_voxels and
    mIoU_hidden_by_age {label: {mIoU, IoU, num_voxels}}.
    """
    total = segmentation_scores(confusion.sum(axis=0))
    by_age = {}
    for (label, _, _), m in zip(AGE_BINS, confusion):
        seg = segmentation_scores(m)
        by_age[label] = {"mIoU": seg["mIoU"], "IoU": seg["IoU"], "num_voxels": int(m.sum())}
    return {"mIoU_hidden": total["mIoU"], "IoU_hidden": total["IoU"],
            "per_class_IoU_hidden": total["per_class_IoU"], "num_hidden_voxels": int(confusion.sum()),
            "mIoU_hidden_by_age": by_age}
