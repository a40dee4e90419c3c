"""An auxiliary 2D semantic loss: per-pixel classes from LiDAR returns looked up in the occupancy labels.

Small objects are a handful of voxels but many image pixels; a class loss on the image features
teaches the backbone what a car looks like before the 3D stages have to find it. The targets need
no 2D annotation: a pixel with a LiDAR return is unprojected at its depth, moved half a voxel
further along its ray (the return lies on the surface, the labelled voxel just behind it), and
takes the class of the voxel it lands in (RenderOcc-style supervision, from the 3D labels). Pixels
without a return, landing outside the grid, or in a free voxel are ignored.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

IGNORE = -1


def pixel_class_targets(lidar_depth: torch.Tensor, sem_index: torch.Tensor, intrinsics: torch.Tensor,
                        cam_to_ego: torch.Tensor, grid, free_index: int, stride: int) -> torch.Tensor:
    """Class index per feature cell from LiDAR depth and voxel labels.

    Args:
        lidar_depth: (B, N, H, W) camera-z depth in metres, 0 = no return.
        sem_index: (B, X, Y, Z) model class index per voxel (``free_index`` = free).
        intrinsics: (B, N, 3, 3) pixels at (H, W); cam_to_ego: (B, N, 4, 4).
        grid: the ``engine.VoxelGrid`` of ``sem_index``.
        stride: the feature map's stride; each (stride x stride) cell takes the class of its
            nearest return (as the depth targets do).
    Returns:
        (B, N, H // stride, W // stride) long class index, ``IGNORE`` (-1) where unknown.
    """
    b, n, hh, ww = lidar_depth.shape
    dev = lidar_depth.device
    depth = lidar_depth.double()
    # Only the pixels with a return can get a class (about 5% of them at CPU scale), so the
    # geometry is done for those alone; every other pixel stays IGNORE, as before.
    bi, ni, vi, ui = (depth > 0).nonzero(as_tuple=True)
    pix = torch.stack([ui.double() + 0.5, vi.double() + 0.5, torch.ones_like(ui, dtype=torch.float64)], dim=-1)
    k_inv = torch.linalg.inv(intrinsics.double())[bi, ni]                                   # (R, 3, 3)
    rays = (k_inv @ pix[..., None])[..., 0]                                                 # camera, z = 1
    d = depth[bi, ni, vi, ui]
    # half a voxel past the surface, along the ray (rays have z = 1, so scale by their length)
    step = 0.5 * float(grid.voxel_size) / rays.norm(dim=-1)
    cam = rays * (d + step)[..., None]
    c2e = cam_to_ego.double()[bi, ni]
    ego = (c2e[:, :3, :3] @ cam[..., None])[..., 0] + c2e[:, :3, 3]
    idx = grid.world_to_index(ego)
    inside = grid.contains_index(idx)
    shape = torch.tensor(sem_index.shape[1:], device=dev)
    idx = torch.minimum(idx.clamp_min(0), shape - 1)
    hit = sem_index[bi, idx[:, 0], idx[:, 1], idx[:, 2]]
    hit = torch.where(inside & (hit != free_index), hit, torch.full_like(hit, IGNORE))
    label = torch.full((b, n, hh, ww), IGNORE, dtype=sem_index.dtype, device=dev)
    label[bi, ni, vi, ui] = hit
    # per cell: the nearest labelled return
    h, w = hh // stride, ww // stride
    d = torch.where(label != IGNORE, depth, torch.full_like(depth, float("inf")))
    d = d[..., :h * stride, :w * stride].reshape(b, n, h, stride, w, stride).permute(0, 1, 2, 4, 3, 5)
    lab = label[..., :h * stride, :w * stride].reshape(b, n, h, stride, w, stride).permute(0, 1, 2, 4, 3, 5)
    d, lab = d.reshape(b, n, h, w, -1), lab.reshape(b, n, h, w, -1)
    near = d.argmin(dim=-1, keepdim=True)
    out = lab.gather(-1, near).squeeze(-1)
    return torch.where(torch.isfinite(d.gather(-1, near).squeeze(-1)), out, torch.full_like(out, IGNORE))


def thing_cell_weight(targets: torch.Tensor, index_is_thing: torch.Tensor, weight: float) -> torch.Tensor:
    """(B, N, h, w) ``weight`` where a cell's target (:func:`pixel_class_targets`) is a thing class, 1 elsewhere.

    ``index_is_thing``: (C + 1,) bool per model class index (free last).
    """
    on_thing = (targets >= 0) & index_is_thing.to(targets.device)[targets.clamp_min(0)]
    return torch.where(on_thing, float(weight), 1.0)


def image_semantic_loss(logits: torch.Tensor, targets: torch.Tensor,
                        class_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Weighted mean cross-entropy over the cells with a target.

    Args:
        logits: (B, N, C, h, w) class logits per feature cell; targets: (B, N, h, w) class
            index or ``IGNORE``; class_weight: optional (>= C,) weight per class index.
    Returns:
        scalar (0 with a gradient path when no cell has a target).
    """
    lg = logits.float().permute(0, 1, 3, 4, 2).reshape(-1, logits.shape[2])
    t = targets.reshape(-1)
    keep = t != IGNORE
    if not bool(keep.any()):
        return logits.sum() * 0.0
    lg, t = lg[keep], t[keep]
    ce = F.cross_entropy(lg, t, reduction="none")
    if class_weight is None:
        return ce.mean()
    w = class_weight.to(device=ce.device, dtype=ce.dtype)[t]
    return (ce * w).sum() / w.sum()
