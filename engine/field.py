"""``GaussianField``: K anisotropic 3D Gaussians as torch tensors, and the ops on them."""
from __future__ import annotations

import torch

from .geometry import covariance, normalize_quaternion

_FLOATS = (torch.float32, torch.float64)


def validate_tensor(t, name: str, shape: tuple, dtype=None, device=None, finite: bool = True) -> torch.Tensor:
    """Check one input tensor; raise an error that names ``name``.

    ``shape`` holds ints or None (any size) per dimension. Returns ``t``.
    """
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if t.dtype not in _FLOATS:
        raise TypeError(f"{name} must be float32 or float64, got {t.dtype}")
    if dtype is not None and t.dtype != dtype:
        raise TypeError(f"{name} has dtype {t.dtype} but the other inputs are {dtype}")
    if device is not None and t.device != device:
        raise ValueError(f"{name} is on {t.device} but the other inputs are on {device}")
    if finite and t.numel() and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    return t


class GaussianField:
    """K Gaussians: the engine's central object.

    Args:
        means: (K, 3) centres in metres.
        scales: (K, 3) standard deviations (metres) along the rotated axes; positive.
        rotations: (K, 4) quaternions (w, x, y, z); normalised inside, so gradients
            flow through the normalisation.
        opacities: (K,) in [0, 1].
        features: (K, C) per-Gaussian feature vectors (C >= 1); optional for depth
            rendering, where a (K, 1) zero tensor is used.

    All tensors share one float dtype (float32 or float64) and one device.
    Covariance is ``R S S^T R^T``. Nothing is copied: autograd flows back to the
    tensors given here.
    """

    def __init__(self, means, scales, rotations, opacities, features=None):
        validate_tensor(means, "means", (None, 3))
        dtype, device, k = means.dtype, means.device, means.shape[0]
        validate_tensor(scales, "scales", (k, 3), dtype, device)
        validate_tensor(rotations, "rotations", (k, 4), dtype, device)
        validate_tensor(opacities, "opacities", (k,), dtype, device)
        if features is None:
            features = torch.zeros(k, 1, dtype=dtype, device=device)
        validate_tensor(features, "features", (k, None), dtype, device)
        if features.shape[1] < 1:
            raise ValueError("features must have at least one channel, got shape (K, 0)")
        if k and bool((scales <= 0).any()):
            raise ValueError("scales must be strictly positive")
        if k and bool((rotations.norm(dim=-1) < 1e-12).any()):
            raise ValueError("rotations contains a zero quaternion")
        if k and bool(((opacities < 0) | (opacities > 1)).any()):
            raise ValueError("opacities must lie in [0, 1]")
        self.means, self.scales, self.rotations = means, scales, rotations
        self.opacities, self.features = opacities, features

    def __len__(self) -> int:
        return self.means.shape[0]

    def __repr__(self) -> str:
        return (f"GaussianField(K={len(self)}, C={self.num_channels}, dtype={self.dtype}, "
                f"device={self.device})")

    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def num_channels(self) -> int:
        return self.features.shape[1]

    def unit_rotations(self) -> torch.Tensor:
        """(K, 4) normalised quaternions."""
        return normalize_quaternion(self.rotations)

    def covariances(self) -> torch.Tensor:
        """(K, 3, 3) covariances in m^2."""
        return covariance(self.scales, self.rotations)

    def splat(self, grid, mode: str = "probabilistic", scale_multiplier: float = 3.0,
              min_radius: int = 1, backend: str = "taichi"):
        """Splat the features into a dense voxel grid (see :func:`engine.splat.splat`).

        Returns ``(features (X, Y, Z, C), occupancy (X, Y, Z))``.
        """
        from .splat import splat

        return splat(self, grid, mode=mode, scale_multiplier=scale_multiplier,
                     min_radius=min_radius, backend=backend)

    def render_depth(self, cameras, near: float = 0.01, far: float = 1e10, backend: str = "taichi", **kwargs):
        """Render depth and alpha onto pinhole cameras (see :func:`engine.raster.render_depth`).

        Returns ``(depth (N, H, W), alpha (N, H, W))``.
        """
        from .raster import render_depth

        return render_depth(self, cameras, near=near, far=far, backend=backend, **kwargs)
