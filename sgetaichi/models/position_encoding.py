"""3D position encodings: Fourier features of normalised coordinates through an MLP."""
from __future__ import annotations

import math

import torch
from torch import nn


def fourier_features(x: torch.Tensor, num_freqs: int) -> torch.Tensor:
    """(..., c) in [0, 1] -> (..., c * 2 * num_freqs) sines and cosines."""
    freqs = (2.0 ** torch.arange(num_freqs, dtype=x.dtype, device=x.device)) * math.pi
    ang = x[..., None] * freqs
    return torch.cat([ang.sin(), ang.cos()], dim=-1).flatten(-2)


class PositionEncoder3D(nn.Module):
    """``forward(points01 (..., 3 * n_points)) -> (..., dim)``."""

    def __init__(self, dim: int, n_points: int = 1, num_freqs: int = 6):
        super().__init__()
        self.num_freqs = num_freqs
        self.mlp = nn.Sequential(nn.Linear(3 * n_points * 2 * num_freqs, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))

    def forward(self, points01):
        return self.mlp(fourier_features(points01, self.num_freqs))


def normalise_points(points: torch.Tensor, grid) -> torch.Tensor:
    """Ego points (..., 3) metres -> (..., 3) in [0, 1] over the grid's range (not clamped)."""
    lo = torch.tensor(grid.origin, dtype=points.dtype, device=points.device)
    hi = torch.tensor(grid.upper, dtype=points.dtype, device=points.device)
    return (points - lo) / (hi - lo)


def denormalise_points(points01: torch.Tensor, grid) -> torch.Tensor:
    lo = torch.tensor(grid.origin, dtype=points01.dtype, device=points01.device)
    hi = torch.tensor(grid.upper, dtype=points01.dtype, device=points01.device)
    return lo + points01 * (hi - lo)


class CameraRayEncoder(nn.Module):
    """3D position encoding of image tokens (PETR style): points along each pixel's ray.

    ``forward(intrinsics, cam_to_ego, h, w, stride, grid) -> (B, N * h * w, dim)``.
    """

    def __init__(self, dim: int, depths=(2.0, 8.0, 20.0, 40.0)):
        super().__init__()
        self.register_buffer("depths", torch.tensor(depths, dtype=torch.float32), persistent=False)
        self.encoder = PositionEncoder3D(dim, n_points=len(depths), num_freqs=4)

    def forward(self, intrinsics, cam_to_ego, h, w, stride, grid):
        from .camera_geometry import feature_pixel_centres, unproject

        uv = feature_pixel_centres(h, w, stride, device=intrinsics.device)
        pts = unproject(uv, self.depths, intrinsics, cam_to_ego)  # (B, N, D, h, w, 3)
        pts = normalise_points(pts, grid).clamp(-0.5, 1.5)
        b, n, d = pts.shape[:3]
        pts = pts.permute(0, 1, 3, 4, 2, 5).reshape(b, n * h * w, d * 3)
        return self.encoder(pts)
