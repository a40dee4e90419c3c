"""Random Gaussian fields for demos and benchmarks (seeded, never global randomness)."""
from __future__ import annotations

import math

import torch

from .field import GaussianField
from .geometry import random_rotations
from .grid import VoxelGrid


def random_field(grid: VoxelGrid, k: int, channels: int, generator: torch.Generator,
                 scale_range=(0.1, 1.5), dtype=torch.float32, device=None) -> GaussianField:
    """K Gaussians with means uniform in ``grid``, scales log-uniform in ``scale_range``
    metres (per axis), uniformly random rotations, opacities uniform in (0, 1) and
    standard-normal (K, channels) features.
    """
    lo = torch.tensor(grid.origin, dtype=torch.float64)
    hi = torch.tensor(grid.upper, dtype=torch.float64)
    means = lo + (hi - lo) * torch.rand(k, 3, generator=generator, dtype=torch.float64)
    a, b = math.log(scale_range[0]), math.log(scale_range[1])
    scales = torch.exp(a + (b - a) * torch.rand(k, 3, generator=generator, dtype=torch.float64))
    rotations = random_rotations(k, generator, torch.float64)
    # (0, 1): an exact 0 would be skipped by the splat, an exact 1 is harmless but rare.
    opacities = torch.rand(k, generator=generator, dtype=torch.float64).clamp(1e-6, 1 - 1e-6)
    features = torch.randn(k, channels, generator=generator, dtype=torch.float64)
    return GaussianField(*(t.to(dtype=dtype, device=device) for t in (means, scales, rotations, opacities, features)))
