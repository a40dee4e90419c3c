"""The streaming encoder's own losses, each a function of tensors (one sample).

- depth splatting (DS): the decoded fine Gaussians rendered as expected depth at 1/4
  of the image size, L1 against min-pooled LiDAR depth (1-60 m, where alpha > 1e-5);
  it is what trains opacity to mean visibility, the confidence's input;
- field of view (FoV): fresh Gaussians that no camera sees should be transparent,
  mean(alpha * (1 - in_fov)) over the fresh slots;
- consistency (CL, an ablation): surviving slots should decode as they did last frame
  (after ego motion): L2 on opacity and geometry, KL on the class distribution;
- accuracy: the target of the accuracy head behind the M(r_acc) pruning policy.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

import engine


def min_pool_depth(depth: torch.Tensor, out_hw: tuple[int, int]) -> torch.Tensor:
    """Sparse depth (N, H, W) metres (0 = no return) -> (N, h, w): the nearest return per cell.

    Cells are ceil(H / h) x ceil(W / w) pixels; a cell without any return is 0.
    """
    n, h_in, w_in = depth.shape
    h, w = out_hw
    kh, kw = -(-h_in // h), -(-w_in // w)
    d = torch.where(depth > 0, depth, torch.full_like(depth, float("inf")))
    pooled = -F.max_pool2d(-d[:, None], (kh, kw), stride=(kh, kw), ceil_mode=True)[:, 0]
    pooled = pooled[:, :h, :w]
    if pooled.shape[1:] != (h, w):
        pooled = F.pad(pooled, (0, w - pooled.shape[2], 0, h - pooled.shape[1]), value=float("inf"))
    return torch.where(torch.isfinite(pooled), pooled, torch.zeros_like(pooled))


def depth_splatting_loss(means, scales, rotations, opacities, cameras, lidar_depth, downsample: int = 4,
                         depth_range=(1.0, 60.0), min_alpha: float = 1e-5, backend: str = "taichi"):
    """DS loss of one sample.

    Args:
        means, scales, rotations, opacities: (K, 3) m, (K, 3) m, (K, 4) wxyz, (K,) of the fine Gaussians.
        cameras: ``engine.Cameras`` at the full image size (world = current ego frame).
        lidar_depth: (N, H, W) camera-z LiDAR depth at the full image size, 0 = no return.
    Returns:
        scalar: mean |expected depth - LiDAR depth| over the qualifying pixels (0 if none).
    """
    cams = cameras.scaled(1.0 / downsample)
    field = engine.GaussianField(means, scales, rotations, opacities)
    depth, alpha = field.render_depth(cams.to(dtype=means.dtype), expected=True, backend=backend)
    target = min_pool_depth(lidar_depth.to(means.dtype), (cams.height, cams.width))
    return engine.losses.depth_l1(depth, alpha, target, min_alpha=min_alpha, depth_range=depth_range)


def fov_loss(opacities: torch.Tensor, in_fov: torch.Tensor, fresh: torch.Tensor) -> torch.Tensor:
    """mean(alpha * (1 - in_fov)) over the fresh slots: opacities (K,), in_fov (K,) bool, fresh (K,) bool."""
    sel = opacities[fresh]
    if sel.numel() == 0:
        return opacities.sum() * 0.0
    return (sel * (~in_fov[fresh]).to(sel.dtype)).mean()


def consistency_loss(cur: dict, prev: dict) -> torch.Tensor:
    """CL over surviving slots: current decoding ``cur`` against last frame's ``prev`` (moved by ego motion).

    Each dict holds ``opacities`` (S,), ``means`` (S, 3) m, ``scales`` (S, 3) m, unit
    ``rotations`` (S, 4) wxyz and ``class_logits`` (S, C); ``prev`` is detached. Returns mean
    squared opacity, centre and scale differences, the rotation difference 1 - |<q, q'>|
    (q and -q are the same rotation), plus KL(prev || cur) of the class distributions.
    """
    if cur["opacities"].numel() == 0:
        return cur["opacities"].sum() * 0.0
    l2 = ((cur["opacities"] - prev["opacities"]) ** 2).mean() \
        + ((cur["means"] - prev["means"]) ** 2).sum(-1).mean() \
        + ((cur["scales"] - prev["scales"]) ** 2).sum(-1).mean() \
        + (1.0 - (cur["rotations"] * prev["rotations"]).sum(-1).abs()).mean()
    kl = F.kl_div(F.log_softmax(cur["class_logits"], -1), F.log_softmax(prev["class_logits"], -1),
                  log_target=True, reduction="batchmean")
    return l2 + kl


def accuracy_target(means: torch.Tensor, classes: torch.Tensor, sem_index: torch.Tensor, grid,
                    valid: torch.Tensor | None, free_index: int):
    """Semantic correctness of each Gaussian, the accuracy head's target.

    A Gaussian is correct (1) when the voxel under its centre is occupied and its label is
    the Gaussian's argmax class; wrong (0) when the voxel is free or labelled otherwise.
    Gaussians outside the grid or over voxels the camera mask hides get weight 0.

    Args:
        means: (K, 3) metres; classes: (K,) argmax model class indices;
        sem_index: (X, Y, Z) ground truth in model indices (``free_index`` = free);
        valid: (X, Y, Z) bool or None.
    Returns:
        (target (K,) float, weight (K,) float)
    """
    idx = grid.world_to_index(means.detach())
    inside = grid.contains_index(idx)
    idx = idx.clamp_min(0).minimum(torch.tensor(grid.shape, device=idx.device) - 1)
    label = sem_index[idx[:, 0], idx[:, 1], idx[:, 2]]
    weight = inside
    if valid is not None:
        weight = weight & valid[idx[:, 0], idx[:, 1], idx[:, 2]]
    target = ((label == classes) & (label != free_index)).to(means.dtype)
    return target, weight.to(means.dtype)
