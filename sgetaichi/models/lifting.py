"""Lift-splat (LSS / BEVDepth style): per-pixel depth distributions times context, pooled into voxels."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .camera_geometry import feature_pixel_centres, unproject


def depth_bin_centres(cfg: dict, dtype=torch.float32, device=None) -> torch.Tensor:
    """(D,) centres in metres of ``depth_bins`` linear bins over [depth_min, depth_max]."""
    d0, d1, n = cfg["depth_min"], cfg["depth_max"], cfg["depth_bins"]
    step = (d1 - d0) / n
    return d0 + (torch.arange(n, dtype=dtype, device=device) + 0.5) * step


class _ResidualBlock(nn.Module):
    """Two 3x3 convolutions with a skip; ``dilation`` widens what a cell sees (an object's bottom edge)."""

    def __init__(self, ch: int, dilation: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(ch, ch, 3, padding=dilation, dilation=dilation, bias=False), nn.BatchNorm2d(ch),
            nn.ReLU(inplace=True), nn.Conv2d(ch, ch, 3, padding=1, bias=False), nn.BatchNorm2d(ch))

    def forward(self, x):
        return F.relu(x + self.body(x))


class DepthContextHead(nn.Module):
    """Per-pixel depth logits (D bins) and context features from the neck map.

    ``depth_layers`` > 1 adds residual blocks (dilations 1, 2, 4, ...) to the depth branch only,
    BEVDepth-style: the depth of an upright surface is read from its context (where it meets the
    ground), which one 3x3 layer on a stride-8 map does not see.
    """

    def __init__(self, in_ch: int, mid_ch: int, depth_bins: int, context_ch: int, depth_layers: int = 1):
        super().__init__()
        if depth_layers < 1:
            raise ValueError(f"model.lifting.depth_layers must be >= 1, got {depth_layers}")
        self.trunk = nn.Sequential(nn.Conv2d(in_ch, mid_ch, 3, padding=1, bias=False), nn.BatchNorm2d(mid_ch),
                                   nn.ReLU(inplace=True))
        self.depth_blocks = nn.Sequential(*[_ResidualBlock(mid_ch, 2 ** i) for i in range(depth_layers - 1)])
        self.depth = nn.Conv2d(mid_ch, depth_bins, 1)
        self.context = nn.Conv2d(mid_ch, context_ch, 1)

    def forward(self, x):
        y = self.trunk(x)
        return self.depth(self.depth_blocks(y)), self.context(y)


def pool_frustum(values: torch.Tensor, points: torch.Tensor, grid) -> torch.Tensor:
    """Sum-pool frustum values into voxels.

    Args:
        values: (B, P, C) per-point features; points: (B, P, 3) ego metres.
        grid: the ``engine.VoxelGrid``.
    Returns:
        (B, C, X, Y, Z) volume; points outside the grid are dropped.
    """
    b, p, c = values.shape
    values = values.float()  # sum pooling in float32 even under bf16 autocast
    idx = grid.world_to_index(points.float())
    inside = grid.contains_index(idx)
    flat = grid.flat_index(idx.clamp_min(0)) + torch.arange(b, device=idx.device)[:, None] * grid.num_voxels
    flat, vals = flat[inside], values[inside]
    out = values.new_zeros(b * grid.num_voxels, c).index_add_(0, flat, vals)
    return out.reshape(b, *grid.shape, c).permute(0, 4, 1, 2, 3)


class Lifting(nn.Module):
    """Image features -> dense voxel volume.

    ``forward(feats (B, N, C, h, w), intrinsics (B, N, 3, 3), cam_to_ego (B, N, 4, 4), image_hw,
    lidar_depth (B, N, H, W) | None)`` returns ``(volume (B, context, X, Y, Z), depth_logits (B, N, D, h, w))``.
    ``cfg["oracle_depth"]`` (a diagnostic, not a camera-only model) lifts every cell that has a
    LiDAR return at that return's bin (:func:`oracle_depth_prob`); the logits are still returned
    and trained by the depth loss.
    """

    def __init__(self, cfg: dict, in_ch: int, grid, stride: int):
        super().__init__()
        self.cfg, self.grid, self.stride = cfg, grid, stride
        self.head = DepthContextHead(in_ch, cfg["mid_channels"], cfg["depth_bins"], cfg["context_channels"],
                                     cfg.get("depth_layers", 1))
        self.register_buffer("depths", depth_bin_centres(cfg), persistent=False)

    def forward(self, feats, intrinsics, cam_to_ego, image_hw, lidar_depth=None):
        b, n, c, h, w = feats.shape
        logits, ctx = self.head(feats.flatten(0, 1))
        d = logits.shape[1]
        logits = logits.reshape(b, n, d, h, w)
        prob = logits.softmax(dim=2)
        if self.cfg.get("oracle_depth"):
            if lidar_depth is None:
                raise KeyError("model.lifting.oracle_depth lifts with the LiDAR depth: it needs batch['lidar_depth']")
            prob = oracle_depth_prob(prob, lidar_depth, self.cfg, self.stride)
        ctx = ctx.reshape(b, n, -1, h, w)
        uv = feature_pixel_centres(h, w, self.stride, dtype=feats.dtype, device=feats.device)
        pts = unproject(uv, self.depths.to(feats.dtype), intrinsics, cam_to_ego)  # (B, N, D, h, w, 3)
        vals = prob[:, :, :, None] * ctx[:, :, None]  # (B, N, D, C, h, w)
        vals = vals.permute(0, 1, 2, 4, 5, 3).reshape(b, n * d * h * w, -1)
        volume = pool_frustum(vals, pts.reshape(b, -1, 3), self.grid)
        return volume, logits


def downsample_lidar_depth(depth: torch.Tensor, stride: int) -> torch.Tensor:
    """(B, N, H, W) metres (0 = no return) -> (B, N, H/s, W/s): the nearest return per cell, 0 where none."""
    b, n, hh, ww = depth.shape
    h, w = hh // stride, ww // stride
    d = depth[..., :h * stride, :w * stride].reshape(b, n, h, stride, w, stride)
    d = torch.where(d > 0, d, torch.full_like(d, float("inf"))).amin(dim=(3, 5))
    return torch.where(torch.isfinite(d), d, torch.zeros_like(d))


def lidar_depth_bins(lidar_depth: torch.Tensor, cfg: dict, stride: int, hw) -> tuple[torch.Tensor, torch.Tensor]:
    """The depth bin of each feature cell's nearest LiDAR return.

    Args:
        lidar_depth: (B, N, H, W) metres, 0 = none; hw: the feature map's (h, w).
    Returns:
        bins (B, N, h, w) long in [0, D), valid (B, N, h, w) bool: a return in [depth_min, depth_max).
    """
    target = downsample_lidar_depth(lidar_depth, stride)[..., :hw[0], :hw[1]]
    d0, d1, nb = cfg["depth_min"], cfg["depth_max"], cfg["depth_bins"]
    valid = (target >= d0) & (target < d1)
    bins = ((target - d0) / ((d1 - d0) / nb)).long().clamp(0, nb - 1)
    return bins, valid


def oracle_depth_prob(prob: torch.Tensor, lidar_depth: torch.Tensor, cfg: dict, stride: int) -> torch.Tensor:
    """(B, N, D, h, w) depth distributions with each cell that has a LiDAR return set to that return's one-hot bin.

    The oracle-depth diagnostic: it measures how much of the 3D error is the camera depth's, by
    lifting with the depth a LiDAR would give. Cells without a return keep ``prob``.
    """
    bins, valid = lidar_depth_bins(lidar_depth, cfg, stride, prob.shape[-2:])
    onehot = F.one_hot(bins, prob.shape[2]).permute(0, 1, 4, 2, 3).to(prob.dtype)
    return torch.where(valid[:, :, None], onehot, prob)


def depth_loss(logits: torch.Tensor, lidar_depth: torch.Tensor, cfg: dict, stride: int,
               cell_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy of the depth bins against LiDAR depth, over cells with a return in range.

    Args:
        logits: (B, N, D, h, w); lidar_depth: (B, N, H, W) metres, 0 = none.
        cell_weight: optional (B, N, h, w) weight per cell (a weighted mean over the valid cells).
    """
    bins, valid = lidar_depth_bins(lidar_depth, cfg, stride, logits.shape[-2:])
    if not bool(valid.any()):
        return logits.sum() * 0.0
    logp = F.log_softmax(logits.float(), dim=2)
    picked = logp.gather(2, bins[:, :, None]).squeeze(2)
    if cell_weight is None:
        return -(picked[valid]).mean()
    w = cell_weight[..., :logits.shape[-2], :logits.shape[-1]].to(picked.dtype)[valid]
    return -(picked[valid] * w).sum() / w.sum()
