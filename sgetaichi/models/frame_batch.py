"""The batch the model reads for one frame: its checks, cameras, ego motion and image tokens.

A frame batch holds, for B sequences of N cameras: ``images`` (B, N, 3, H, W) in [0, 1],
``intrinsics`` (B, N, 3, 3), ``cam_to_ego`` (B, N, 4, 4), ``is_first`` (B,) bool (a scene
starts) and optionally ``ego_motion`` (B, 4, 4) previous ego -> current ego (identity
where absent), ``lidar_depth`` (B, N, H, W) and the labels the losses read.
"""
from __future__ import annotations

import torch
from torch import nn

import engine

from .point_transformer import ImageContext
from .position_encoding import CameraRayEncoder

BATCH_KEYS = ("images", "intrinsics", "cam_to_ego", "is_first")


def check_batch(batch: dict) -> None:
    """Raise KeyError / ValueError naming the key where the batch misses or misshapes one."""
    for k in BATCH_KEYS:
        if k not in batch:
            raise KeyError(f"model batch is missing {k!r}; it has {sorted(batch)}")
    im = batch["images"]
    if im.dim() != 5 or im.shape[2] != 3:
        raise ValueError(f"batch['images'] must be (B, N, 3, H, W), got {tuple(im.shape)}")
    b, n = im.shape[:2]
    if tuple(batch["intrinsics"].shape) != (b, n, 3, 3) or tuple(batch["cam_to_ego"].shape) != (b, n, 4, 4):
        raise ValueError(f"batch intrinsics {tuple(batch['intrinsics'].shape)} / cam_to_ego "
                         f"{tuple(batch['cam_to_ego'].shape)} do not match images (B={b}, N={n})")
    if not bool(torch.isfinite(batch["cam_to_ego"]).all()):
        raise ValueError("batch['cam_to_ego'] contains NaN or infinite values")


def image_hw(batch: dict) -> tuple:
    """(H, W) of the batch's images."""
    return tuple(batch["images"].shape[-2:])


def ego_motion(batch: dict) -> torch.Tensor:
    """(B, 4, 4) float64 on the images' device: ``batch["ego_motion"]``, or the identity where absent."""
    images = batch["images"]
    motion = batch.get("ego_motion")
    if motion is None:
        motion = torch.eye(4, dtype=torch.float64).expand(images.shape[0], 4, 4)
    motion = motion.to(device=images.device, dtype=torch.float64)
    if not bool(torch.isfinite(motion).all()):
        raise ValueError("batch['ego_motion'] contains NaN or infinite values")
    return motion


def frame_cameras(intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, image_hw) -> list:
    """B ``engine.Cameras`` (world = ego) from (B, N, 3, 3) intrinsics and (B, N, 4, 4) cam_to_ego."""
    h, w = (int(v) for v in image_hw)
    w2c = torch.linalg.inv(cam_to_ego.double()).to(intrinsics.dtype)
    return [engine.Cameras(intrinsics[b], w2c[b], width=w, height=h) for b in range(intrinsics.shape[0])]


class ImageTokens(nn.Module):
    """Neck maps -> tokens for one consumer: (B, N, C, h, w) -> ImageContext at ``dim`` channels."""

    def __init__(self, in_ch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(in_ch, dim, 1)
        self.rays = CameraRayEncoder(dim)

    def forward(self, feats, intrinsics, cam_to_ego, image_hw, stride, grid) -> ImageContext:
        b, n, c, h, w = feats.shape
        f = self.proj(feats.flatten(0, 1)).reshape(b, n, -1, h, w)
        tokens = f.permute(0, 1, 3, 4, 2).reshape(b, n * h * w, -1)
        pos = self.rays(intrinsics.float(), cam_to_ego.float(), h, w, stride, grid)
        return ImageContext(tokens, pos, f, intrinsics.float(), cam_to_ego.float(), image_hw)


__all__ = ["BATCH_KEYS", "check_batch", "image_hw", "ego_motion", "frame_cameras", "ImageTokens"]
