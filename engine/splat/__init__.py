"""Differentiable splatting of Gaussians into a dense voxel grid.

``splat(field, grid)`` evaluates every Gaussian on the voxel centres of its
reach cube and combines them per voxel, in one of two modes (see
:func:`splat`). Two backends compute the same function: ``"taichi"`` (binned
gather kernels with a hand-written backward, CPU and CUDA) and ``"torch"``
(a plain, chunked PyTorch reference).
"""
from __future__ import annotations

import math

from .._checks import check_choice
from .._field_data import FieldData
from .._runtime import check_device
from ..grid import VoxelGrid
from ._taichi import splat_taichi
from ._torch import splat_torch

MODES = ("probabilistic", "sum")
BACKENDS = ("taichi", "torch")

__all__ = ["splat", "MODES", "BACKENDS"]


def splat(field, grid, mode: str = "probabilistic", scale_multiplier: float = 3.0, min_radius: int = 1,
          backend: str = "taichi"):
    """Splat a Gaussian field's features into a dense voxel grid.

    Let e_i(x) = exp(-1/2 (x - mu_i)^T Sigma_i^-1 (x - mu_i)) at voxel centre x.
    Gaussian i reaches only the cube [c_i - r_i, c_i + r_i] of voxels (inclusive,
    clipped to the grid), c_i = floor((mu_i - origin) / voxel_size) clamped into
    the grid, r_i = max(min_radius, ceil(max(scale_i) * scale_multiplier / voxel_size)).
    Gaussians with opacity exactly 0 are skipped. Scales below
    :data:`engine.geometry.SCALE_FLOOR` (1e-6 m) are clamped up to it first, in both
    backends (no gradient flows to a scale below the floor): tinier Gaussians would
    overflow float32 and resolve nothing more on any voxel grid.

    - ``"probabilistic"`` (GaussianFormer-2): occupancy alpha = 1 - prod_i (1 - e_i);
      p_i = a_i (2 pi)^(-3/2) |Sigma_i|^(-1/2) e_i; features
      F = alpha * sum_i p_i f_i / sum_i p_i, and 0 where sum_i p_i <= 1e-9.
    - ``"sum"`` (GaussianFormer): F = sum_i a_i e_i f_i, occupancy sum_i a_i e_i.

    Args:
        field: a :class:`engine.GaussianField` with K >= 0 Gaussians and C channels
            (float32 or float64; gradients flow to means, scales, rotations,
            opacities and features).
        grid: the :class:`engine.VoxelGrid` to splat into.
        mode: "probabilistic" or "sum".
        scale_multiplier: reach in standard deviations (> 0).
        min_radius: smallest cube half-width in voxels (int >= 0).
        backend: "taichi" (tensors must be on the engine's device) or "torch".

    Returns:
        features (X, Y, Z, C) and occupancy (X, Y, Z), in the field's dtype and device.

    Raises:
        TypeError: ``field`` or ``grid`` is of the wrong type.
        ValueError: ``mode``, ``backend``, ``scale_multiplier`` or ``min_radius`` is invalid.
        engine.BackendUnavailableError: the field's tensors are not on the device the
            Taichi runtime runs on.
    """
    if not isinstance(field, FieldData):
        raise TypeError(f"splat: field must be an engine.GaussianField, got {type(field).__name__}")
    if not isinstance(grid, VoxelGrid):
        raise TypeError(f"splat: grid must be an engine.VoxelGrid, got {type(grid).__name__}")
    check_choice(mode, MODES, "mode", "splat")
    check_choice(backend, BACKENDS, "backend", "splat")
    if isinstance(scale_multiplier, bool) or not isinstance(scale_multiplier, (int, float)) \
            or not math.isfinite(scale_multiplier) or scale_multiplier <= 0:
        raise ValueError(f"splat: scale_multiplier must be a finite number > 0, got {scale_multiplier!r}")
    if isinstance(min_radius, bool) or not isinstance(min_radius, int) or min_radius < 0:
        raise ValueError(f"splat: min_radius must be an int >= 0, got {min_radius!r}")
    if backend == "torch":
        return splat_torch(field, grid, mode, float(scale_multiplier), int(min_radius))
    check_device(field.means, "splat: the field's tensors")
    return splat_taichi(field, grid, mode, float(scale_multiplier), int(min_radius))
