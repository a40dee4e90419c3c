"""3D scene augmentation: a flip of ego y and a small rotation about ego z, of a frame or a whole clip.

The images are left as they are; the *scene* is moved instead. With ``A`` the
rigid map of the ego frame (a rotation about z, optionally after the reflection
y -> -y), the frame's geometry becomes

    cam_to_ego'    = A @ cam_to_ego          (every camera moves with the scene)
    ego_to_global' = ego_to_global @ A^-1    (global points keep their place)
    ego_motion'    = A @ ego_motion @ A^-1   (prev -> cur, expressed in the new frame)

and every voxel volume (semantics, instances, masks: any array whose shape is
the grid's (X, Y, Z)) is resampled so that ``label'(p) = label(A^-1 p)`` at the
voxel centres (nearest voxel; a flip of a grid symmetric in y is exact). Since
``ego_to_cam' @ p' = ego_to_cam @ p`` each pixel still sees the same 3D point,
so images, intrinsics and LiDAR depth maps stay valid. Voxels whose source lies
outside the grid get ``fill_semantics`` and zero instance id / masks (so they
are not scored). With a flip, ``cam_to_ego'``'s rotation part has determinant
-1 (a mirrored rig): models must use it as a matrix, not as a quaternion.

A clip item (T frames: volumes (T, X, Y, Z), ``cam_to_ego`` (T, N, 4, 4),
``ego_to_global`` and ``ego_motion`` (T, 4, 4)) gets the same ``A`` on every
frame, so the clip stays one consistent scene: ``ego_motion'_t = A T_t A^-1``
moves augmented points of frame t-1 to augmented points of frame t exactly as
``T_t`` moved the originals, and ``ego_to_global'_t = ego_to_global_t A^-1`` keeps
``ego_motion' = ego_to_global'_t^-1 ego_to_global'_{t-1}``. Image-space arrays
(images, intrinsics, LiDAR depth maps) are never resampled.

The random draw of item ``i`` in ``epoch`` depends only on (seed, epoch, i), so a
resumed run and worker processes reproduce it exactly.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch.utils.data import Dataset

from sgetaichi import seeding

MASK_FILL = 0
# Per-pixel / per-camera arrays: valid as they are after the scene moves (see above).
IMAGE_KEYS = frozenset({"images", "intrinsics", "lidar_depth", "cam_to_ego", "ego_to_global", "ego_motion"})


def scene_transform(flip: bool, angle: float) -> torch.Tensor:
    """(4, 4) float64 ego-frame map: rotation by ``angle`` (radians) about z after an optional y flip."""
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
    if flip:
        rot = rot @ torch.diag(torch.tensor([1.0, -1.0, 1.0, 1.0], dtype=torch.float64))
    return rot


def source_index(transform: torch.Tensor, shape, origin, voxel_size: float) -> torch.Tensor:
    """(X, Y) int64 flat index x * Y + y of the source voxel of each target column, -1 outside.

    ``transform`` must act on x, y only (z unchanged), as :func:`scene_transform`'s do.
    """
    X, Y = int(shape[0]), int(shape[1])
    ox, oy = float(origin[0]), float(origin[1])
    xs = ox + (torch.arange(X, dtype=torch.float64) + 0.5) * voxel_size
    ys = oy + (torch.arange(Y, dtype=torch.float64) + 0.5) * voxel_size
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    inv = torch.linalg.inv(transform)[:2, :2]
    sx = inv[0, 0] * gx + inv[0, 1] * gy
    sy = inv[1, 0] * gx + inv[1, 1] * gy
    ix = torch.floor((sx - ox) / voxel_size + 1e-9).long()
    iy = torch.floor((sy - oy) / voxel_size + 1e-9).long()
    inside = (ix >= 0) & (ix < X) & (iy >= 0) & (iy < Y)
    return torch.where(inside, ix * Y + iy, torch.full_like(ix, -1))


def resample_volume(volume, index: torch.Tensor, fill, lead: int = 0):
    """``volume`` (*L, X, Y, ...) gathered at ``index`` (X, Y) (-1 -> ``fill``), the same for every
    one of the ``lead`` leading dims L (e.g. a clip's T); numpy in, numpy out."""
    as_numpy = isinstance(volume, np.ndarray)
    v = torch.as_tensor(volume)
    X, Y = v.shape[lead], v.shape[lead + 1]
    flat = v.reshape(*v.shape[:lead], X * Y, *v.shape[lead + 2:])
    out = flat.index_select(lead, index.clamp(min=0).reshape(-1)).reshape(v.shape)
    out[(slice(None),) * lead + (index < 0,)] = fill
    return out.numpy() if as_numpy else out


def _matmul(a: torch.Tensor, m):
    as_numpy = isinstance(m, np.ndarray)
    t = torch.as_tensor(m)
    r = a.to(t.dtype) @ t
    return r.numpy() if as_numpy else r


def _rmatmul(m, a: torch.Tensor):
    as_numpy = isinstance(m, np.ndarray)
    t = torch.as_tensor(m)
    r = t @ a.to(t.dtype)
    return r.numpy() if as_numpy else r


def apply_transform(item: dict, transform: torch.Tensor, origin, voxel_size: float,
                    fill_semantics: int, grid_key: str = "semantics") -> dict:
    """A new frame or clip item with the scene moved by ``transform`` (see the module docstring).

    A frame has ``item[grid_key]`` (X, Y, Z) and ``cam_to_ego`` (N, 4, 4); a clip
    (T, X, Y, Z) and (T, N, 4, 4). Every non-image array of the volume's shape is resampled.
    """
    out = dict(item)
    inv = torch.linalg.inv(transform)
    vol_shape = tuple(item[grid_key].shape)
    lead = len(vol_shape) - 3
    if lead not in (0, 1):
        raise ValueError(f"{grid_key} must be (X, Y, Z) or (T, X, Y, Z), got {vol_shape}")
    cam = item["cam_to_ego"]
    if tuple(cam.shape[:lead]) != vol_shape[:lead] or cam.ndim != 3 + lead:
        raise ValueError(f"cam_to_ego {tuple(cam.shape)} does not match {grid_key} {vol_shape} "
                         f"(a clip needs (T, N, 4, 4) beside (T, X, Y, Z))")
    # The same A for every frame: (4, 4) @ (..., 4, 4) broadcasts over T and N.
    out["cam_to_ego"] = _matmul(transform, cam)
    if "ego_to_global" in item:
        out["ego_to_global"] = _rmatmul(item["ego_to_global"], inv)
    if "ego_motion" in item:
        out["ego_motion"] = _rmatmul(_matmul(transform, item["ego_motion"]), inv)
    index = source_index(transform, vol_shape[lead:], origin, voxel_size)
    for k, v in item.items():
        if k not in IMAGE_KEYS and isinstance(v, (np.ndarray, torch.Tensor)) and tuple(v.shape) == vol_shape:
            fill = fill_semantics if k == grid_key else MASK_FILL
            out[k] = resample_volume(v, index, fill, lead)
    return out


class SceneAugment(Dataset):
    """Wraps a frame or clip dataset with the random flip / rotation of the module docstring.

    Args:
        dataset: items are frame or clip dicts (see sgetaichi.data); a clip gets one draw.
        flip_prob: probability of the y flip.
        max_rotation_deg: rotation angle uniform in [-max, max] degrees.
        origin: (3,) metres, the grid's minimum corner in the ego frame.
        voxel_size: metres.
        fill_semantics: label of voxels that come from outside the grid (masked out anyway).
        seed: base seed of the draws.
    """

    def __init__(self, dataset, flip_prob: float, max_rotation_deg: float, origin, voxel_size: float,
                 fill_semantics: int, seed: int = 0):
        if not 0.0 <= flip_prob <= 1.0:
            raise ValueError(f"flip_prob must be in [0, 1], got {flip_prob}")
        self.dataset = dataset
        self.flip_prob = float(flip_prob)
        self.max_rotation = math.radians(float(max_rotation_deg))
        self.origin = tuple(float(o) for o in origin)
        self.voxel_size = float(voxel_size)
        self.fill_semantics = int(fill_semantics)
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if callable(getattr(self.dataset, "set_epoch", None)):   # e.g. the image rescale underneath
            self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def draw(self, index: int) -> tuple[bool, float]:
        """(flip, angle in radians) of item ``index`` in the current epoch."""
        g = seeding.generator(seeding.stream_seed(self.seed, self.epoch, 7919), index)
        u = torch.rand(2, generator=g, dtype=torch.float64)
        return bool(u[0] < self.flip_prob), float((2 * u[1] - 1) * self.max_rotation)

    def __getitem__(self, index: int) -> dict:
        item = self.dataset[index]
        flip, angle = self.draw(index)
        if not flip and angle == 0.0:
            return item
        return apply_transform(item, scene_transform(flip, angle), self.origin, self.voxel_size,
                               self.fill_semantics)

    def __getattr__(self, name):
        # Forward dataset attributes (class_table, scene lists, ...) to the wrapped set.
        if name == "dataset":
            raise AttributeError(name)
        return getattr(self.dataset, name)
