"""Small differentiable geometry helpers shared by the engine's ops (pure torch)."""
from __future__ import annotations

import torch

# Smallest standard deviation (metres) splat and render_depth use: they clamp scales up to
# it. In float32 the splat weight 1 / (s0 s1 s2) overflows below ~5e-13 m (NaN features)
# and intermediate gradients earlier; 1 micrometre leaves every intermediate finite with a
# wide margin, and it is far below what a voxel or a pixel resolves.
SCALE_FLOOR = 1e-6


def floor_scales(scales: torch.Tensor) -> torch.Tensor:
    """``scales`` (..., 3) metres clamped up to :data:`SCALE_FLOOR`; no gradient flows below it."""
    return scales.clamp_min(SCALE_FLOOR)


def normalize_quaternion(q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Unit quaternions (..., 4), wxyz; gradients flow through the normalisation."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quaternion_to_rotation(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) wxyz (normalised inside)."""
    w, x, y, z = normalize_quaternion(q).unbind(-1)
    r = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return r.reshape(*q.shape[:-1], 3, 3)


def covariance(scales: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """Covariances (..., 3, 3) = R S S^T R^T from scales (..., 3) and quaternions (..., 4)."""
    m = quaternion_to_rotation(rotations) * scales.unsqueeze(-2)
    return m @ m.transpose(-1, -2)


def precision(scales: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """Inverse covariances (..., 3, 3) = R S^-2 R^T, computed without a matrix inverse."""
    m = quaternion_to_rotation(rotations) / scales.unsqueeze(-2)
    return m @ m.transpose(-1, -2)


def random_rotations(n: int, generator: torch.Generator | None = None, dtype=torch.float32) -> torch.Tensor:
    """Uniformly random unit quaternions (n, 4), wxyz."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    return normalize_quaternion(q).to(dtype)


def transform_points(points: torch.Tensor, a_to_b: torch.Tensor) -> torch.Tensor:
    """Points (..., 3) in frame a mapped to frame b by a 4x4 matrix ``a_to_b``."""
    t = a_to_b.to(points.dtype)
    return points @ t[:3, :3].T + t[:3, 3]
