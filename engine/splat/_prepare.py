"""Per-Gaussian quantities both splat backends share: reach cubes, precisions, weights.

Everything here is (K, ...)-sized torch work: cheap next to the per-(Gaussian,
voxel) work, and differentiable through plain torch autograd, so the kernels
only need gradients with respect to the precision and the weight.
"""
from __future__ import annotations

import math

import torch

from ..geometry import precision

# (2 pi)^(-3/2): the normalisation of a 3D Gaussian density.
NORM_3D = (2.0 * math.pi) ** -1.5
# Index pairs of the 6 unique entries of a symmetric 3x3 matrix: xx yy zz xy xz yz.
SYM6 = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def reach_cubes(means: torch.Tensor, scales: torch.Tensor, grid, scale_multiplier: float, min_radius: int):
    """Inclusive voxel index ranges each Gaussian reaches, clipped to the grid.

    c_i = floor((mu_i - origin) / voxel_size) clamped into the grid and
    r_i = max(min_radius, ceil(max(scale_i) * scale_multiplier / voxel_size));
    the cube is [c_i - r_i, c_i + r_i] per axis, clipped. Computed in float64 so
    float32 and float64 inputs of equal value get the same cubes.

    Args:
        means: (K, 3) metres.  scales: (K, 3) metres.
    Returns:
        (lo, hi): (K, 3) int64 each, inclusive, with 0 <= lo <= hi < shape.
    """
    dev = means.device
    origin = torch.tensor(grid.origin, dtype=torch.float64, device=dev)
    shape = torch.tensor(grid.shape, dtype=torch.int64, device=dev)
    with torch.no_grad():
        centre = torch.floor((means.detach().double() - origin) / grid.voxel_size)
        # Clamp in float first: a Gaussian astronomically far away must not overflow int64.
        centre = centre.clamp(min=0.0, max=float(max(grid.shape))).long()
        centre = torch.minimum(centre, shape - 1)
        smax = scales.detach().double().max(dim=1).values if len(means) else scales.new_zeros(0).double()
        radius = torch.ceil(smax * float(scale_multiplier) / grid.voxel_size)
        radius = radius.clamp(max=float(max(grid.shape))).long().clamp(min=int(min_radius))
        lo = torch.clamp(centre - radius[:, None], min=0)
        hi = torch.minimum(centre + radius[:, None], shape - 1)
    return lo, hi


def precision_and_weight(scales: torch.Tensor, rotations: torch.Tensor, opacities: torch.Tensor, mode: str):
    """Precision matrices and per-Gaussian weights, differentiable.

    Returns:
        prec: (K, 3, 3) inverse covariances, m^-2.
        weight: (K,) a_i (2 pi)^(-3/2) |Sigma_i|^(-1/2) for "probabilistic" (the
            density's peak times the opacity), a_i for "sum".
    """
    prec = precision(scales, rotations)
    if mode == "probabilistic":
        # |Sigma|^(1/2) = s0 s1 s2 because R is orthonormal. A product of reciprocals, not
        # 1 / prod: the division's backward squares the product, which underflows float32
        # for scales near the floor (NaN gradients at 1e-7 m).
        weight = opacities * NORM_3D * scales.reciprocal().prod(dim=1)
    else:
        weight = opacities
    return prec, weight


def sym6(prec: torch.Tensor) -> torch.Tensor:
    """(K, 6) unique entries xx yy zz xy xz yz of (K, 3, 3) symmetric matrices."""
    rows = [prec[:, a, b] for a, b in SYM6]
    return torch.stack(rows, dim=1) if len(prec) else prec.new_zeros(0, 6)
