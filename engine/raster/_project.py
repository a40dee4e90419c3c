"""EWA projection of 3D Gaussians onto pinhole cameras (pure torch, differentiable by autograd).

The conventions are gsplat's (``fully_fused_projection`` with the pinhole model):

- camera-space mean ``m = R mu + t``, covariance ``R Sigma R^T``;
- 2D mean ``(fx x / z + cx, fy y / z + cy)`` of the unclamped camera-space mean;
- 2D covariance ``J Sigma_cam J^T + 0.3 I``, with the Jacobian evaluated at
  ``tx = z clamp(x / z, -(cx / fx + 0.3 W / (2 fx)), (W - cx) / fx + 0.3 W / (2 fx))``
  and ``ty`` likewise (the clamp is asymmetric when the principal point is off centre);
- conic = inverse of the 2D covariance stored as ``(a, b, c)`` with
  ``sigma(d) = 0.5 (a dx^2 + c dy^2) + b dx dy``;
- Gaussians whose camera depth lies outside ``[near, far]`` are invalid (culled).

Both backends of :func:`engine.raster.render_depth` use this one function, so
they can only differ in the compositing.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from ..geometry import covariance

EPS2D = 0.3  # gsplat's low-pass filter added to the 2D covariance, px^2
_CLAMP_MARGIN = 0.3  # gsplat lets the Jacobian see 30% of the half-FoV beyond the image


class Projected(NamedTuple):
    """Per (camera, Gaussian) screen-space quantities; N cameras, K Gaussians."""

    means2d: torch.Tensor  # (N, K, 2) pixels
    conics: torch.Tensor  # (N, K, 3) px^-2, inverse 2D covariance (a, b, c)
    depths: torch.Tensor  # (N, K) metres, camera z of the mean
    variances: torch.Tensor  # (N, K, 2) px^2, diagonal of the 2D covariance (footprints)
    valid: torch.Tensor  # (N, K) bool, near <= z <= far


def project_gaussians(means, scales, rotations, intrinsics, world_to_cam, width: int, height: int,
                      near: float, far: float) -> Projected:
    """Project K Gaussians onto N cameras.

    Args:
        means (K, 3) m, scales (K, 3) m, rotations (K, 4) wxyz (normalised inside).
        intrinsics (N, 3, 3) px, world_to_cam (N, 4, 4); both in the Gaussians' dtype.
        width, height: image size in pixels (the Jacobian clamp depends on it).
        near, far: depth range in metres.

    Invalid Gaussians (depth outside [near, far]) get finite placeholder values
    (computed at z = 1) so that no NaN/inf reaches autograd; their gradients are 0
    because the compositor never uses them.
    """
    rot, trans = world_to_cam[:, :3, :3], world_to_cam[:, :3, 3]
    mc = torch.einsum("nij,kj->nki", rot, means) + trans[:, None, :]
    cov = covariance(scales, rotations)
    cov_c = torch.einsum("nij,kjl,nml->nkim", rot, cov, rot)
    x, y, z = mc.unbind(-1)
    valid = (z >= near) & (z <= far)
    zs = torch.where(valid, z, torch.ones_like(z))

    fx, fy = intrinsics[:, 0, 0, None], intrinsics[:, 1, 1, None]
    cx, cy = intrinsics[:, 0, 2, None], intrinsics[:, 1, 2, None]
    half_x, half_y = 0.5 * width / fx, 0.5 * height / fy  # tan of the half field of view
    lim_x_neg, lim_x_pos = cx / fx + _CLAMP_MARGIN * half_x, (width - cx) / fx + _CLAMP_MARGIN * half_x
    lim_y_neg, lim_y_pos = cy / fy + _CLAMP_MARGIN * half_y, (height - cy) / fy + _CLAMP_MARGIN * half_y
    tx = zs * torch.clamp(x / zs, min=-lim_x_neg, max=lim_x_pos)
    ty = zs * torch.clamp(y / zs, min=-lim_y_neg, max=lim_y_pos)

    # J = [[j00, 0, j02], [0, j11, j12]]; J S J^T written out (S symmetric).
    j00, j11 = fx / zs, fy / zs
    j02, j12 = -fx * tx / (zs * zs), -fy * ty / (zs * zs)
    s00, s01, s02 = cov_c[..., 0, 0], cov_c[..., 0, 1], cov_c[..., 0, 2]
    s11, s12, s22 = cov_c[..., 1, 1], cov_c[..., 1, 2], cov_c[..., 2, 2]
    c00 = j00 * j00 * s00 + 2 * j00 * j02 * s02 + j02 * j02 * s22 + EPS2D
    c11 = j11 * j11 * s11 + 2 * j11 * j12 * s12 + j12 * j12 * s22 + EPS2D
    c01 = j00 * j11 * s01 + j00 * j12 * s02 + j02 * j11 * s12 + j02 * j12 * s22
    det = c00 * c11 - c01 * c01  # >= 0.09: the low-pass keeps it positive definite
    conics = torch.stack([c11 / det, -c01 / det, c00 / det], dim=-1)
    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], dim=-1)
    return Projected(means2d, conics, z, torch.stack([c00, c11], dim=-1), valid)
