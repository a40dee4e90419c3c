"""``GaussianField``: K anisotropic 3D Gaussians as torch tensors, and the ops on them.

The tensors and their checks live in :class:`engine._field_data.FieldData`, which the
ops take; this module adds the ops as methods. The imports run one way only
(field -> splat, raster -> _field_data), so no module needs one that needs it back.
"""
from __future__ import annotations

from ._checks import validate_tensor  # noqa: F401  (its home before engine._checks; still importable here)
from ._field_data import FieldData
from .raster import render_depth as _render_depth
from .splat import splat as _splat


class GaussianField(FieldData):
    """K Gaussians: the engine's central object.

    Args:
        means: (K, 3) centres in metres.
        scales: (K, 3) standard deviations (metres) along the rotated axes; positive
            (the ops clamp them up to :data:`engine.geometry.SCALE_FLOOR`, 1e-6 m).
        rotations: (K, 4) quaternions (w, x, y, z); normalised inside, so gradients
            flow through the normalisation.
        opacities: (K,) in [0, 1].
        features: (K, C) per-Gaussian feature vectors (C >= 1); optional for depth
            rendering, where a (K, 1) zero tensor is used.

    All tensors share one float dtype (float32 or float64) and one device.
    Covariance is ``R S S^T R^T``. Nothing is copied: autograd flows back to the
    tensors given here.

    Raises:
        TypeError, ValueError: naming the argument (wrong type, shape, dtype or device,
            non-finite values, scales <= 0, a zero quaternion, opacities outside [0, 1]).
    """

    def splat(self, grid, mode: str = "probabilistic", scale_multiplier: float = 3.0,
              min_radius: int = 1, backend: str = "taichi"):
        """Splat the features into a dense voxel grid (see :func:`engine.splat.splat`).

        Returns ``(features (X, Y, Z, C), occupancy (X, Y, Z))``.
        """
        return _splat(self, grid, mode=mode, scale_multiplier=scale_multiplier,
                      min_radius=min_radius, backend=backend)

    def render_depth(self, cameras, near: float = 0.01, far: float = 1e10, backend: str = "taichi", **kwargs):
        """Render depth and alpha onto pinhole cameras (see :func:`engine.raster.render_depth`).

        Returns ``(depth (N, H, W), alpha (N, H, W))``.
        """
        return _render_depth(self, cameras, near=near, far=far, backend=backend, **kwargs)
