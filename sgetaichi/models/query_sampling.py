"""Choosing where Gaussian queries start: feature-magnitude priority, 2x2x2 thinning, sampling."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from engine import VoxelGrid


def feature_priority(volume: torch.Tensor) -> torch.Tensor:
    """(B, C, X, Y, Z) -> (B, X, Y, Z): L2 norm of each voxel's feature over the per-sample maximum."""
    norm = volume.detach().float().norm(dim=1)
    return norm / norm.flatten(1).amax(dim=1).clamp_min(1e-12)[:, None, None, None]


def thin_priority(priority: torch.Tensor) -> torch.Tensor:
    """Keep only the maximum of each 2x2x2 block (the others become 0): (B, X, Y, Z) -> same."""
    b, x, y, z = priority.shape
    p = priority[:, None]
    pooled, idx = F.max_pool3d(p, kernel_size=2, stride=2, ceil_mode=True, return_indices=True)
    keep = torch.zeros_like(p.flatten(2))
    keep.scatter_(2, idx.flatten(2), 1.0)
    return (p * keep.reshape_as(p))[:, 0]


def _sample_new():
    from engine.state import sample_new  # the engine's exact multinomial without replacement

    return sample_new


def sample_voxels(priority: torch.Tensor, n: int, generator: torch.Generator, backend: str = "taichi") -> torch.Tensor:
    """Sample ``n`` distinct voxels of one volume with probability proportional to ``priority``.

    Where fewer than ``n`` voxels have positive priority the engine fills up uniformly
    from the others, so a batch always gets ``n`` queries per sample.

    Args:
        priority: (X, Y, Z) non-negative; n <= X * Y * Z (clamped).
    Returns:
        (n, 3) int64 voxel indices.
    """
    n = min(int(n), priority.numel())
    flat = _sample_new()(priority.detach().contiguous(), n, generator, backend=backend)
    # the volume's own index space (any pyramid level): a unit grid of its shape
    return VoxelGrid((0.0, 0.0, 0.0), 1.0, tuple(priority.shape)).unflat_index(flat)


def gather_voxels(volume: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Features (K, C) of one volume (C, X, Y, Z) at integer voxel indices (K, 3)."""
    return volume[:, idx[:, 0], idx[:, 1], idx[:, 2]].T
