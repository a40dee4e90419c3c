"""Decoding query features into 3D Gaussians (one head per stream)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .position_encoding import denormalise_points


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    x = x.clamp(eps, 1 - eps)
    return torch.log(x / (1 - x))


@dataclass
class Gaussians:
    """B batches of K Gaussians (all tensors batched).

    means (B, K, 3) metres; scales (B, K, 3) metres; rotations (B, K, 4) unit wxyz;
    opacities (B, K) in (0, 1); class_logits (B, K, C-1) over the non-free classes;
    embeddings (B, K, E).
    """

    means: torch.Tensor
    scales: torch.Tensor
    rotations: torch.Tensor
    opacities: torch.Tensor
    class_logits: torch.Tensor
    embeddings: torch.Tensor

    @staticmethod
    def cat(items: list["Gaussians"]) -> "Gaussians":
        return Gaussians(*[torch.cat([getattr(g, f) for g in items], dim=1) for f in
                           ("means", "scales", "rotations", "opacities", "class_logits", "embeddings")])


class GaussianHead(nn.Module):
    """``forward(feats (B, K, D), coords01 (B, K, 3)) -> Gaussians``.

    centre = sigmoid(delta + inverse_sigmoid(coord)) mapped to the grid's range;
    scale = lo + sigmoid(.) (hi - lo); rotation normalised; opacity sigmoid.
    """

    def __init__(self, dim: int, num_classes: int, embed_dim: int, scale_range, grid):
        super().__init__()
        self.grid, self.scale_range = grid, tuple(float(s) for s in scale_range)
        self.trunk = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU(inplace=True))
        self.geometry = nn.Linear(dim, 3 + 3 + 4 + 1)
        self.classes = nn.Linear(dim, num_classes)
        self.embed = nn.Linear(dim, embed_dim)
        with torch.no_grad():
            self.geometry.weight.mul_(0.1)
            self.geometry.bias.zero_()
            self.geometry.bias[6] = 1.0  # identity rotation
            self.geometry.bias[3:6] = -1.0  # start near the smaller scales

    def forward(self, feats, coords01) -> Gaussians:
        y = self.trunk(feats)
        g = self.geometry(y)
        delta, s, q, o = g[..., :3], g[..., 3:6], g[..., 6:10], g[..., 10]
        centre01 = torch.sigmoid(delta + inverse_sigmoid(coords01))
        lo, hi = self.scale_range
        scales = lo + torch.sigmoid(s) * (hi - lo)
        rot = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        return Gaussians(denormalise_points(centre01, self.grid), scales, rot, torch.sigmoid(o),
                         self.classes(y), self.embed(y))
