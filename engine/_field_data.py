"""``FieldData``: the validated tensors of K anisotropic 3D Gaussians (no ops).

:class:`engine.GaussianField` adds the ops (``splat``, ``render_depth``) to it. The ops
check their argument against this class, so they need not import the module that
imports them (see ``engine/field.py``).
"""
from __future__ import annotations

import torch

from ._checks import validate_tensor
from .geometry import covariance, normalize_quaternion


class FieldData:
    """The tensors of a :class:`engine.GaussianField` and their checks, without the ops.

    Arguments, units and errors: see :class:`engine.GaussianField`.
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
        return (f"{type(self).__name__}(K={len(self)}, C={self.num_channels}, dtype={self.dtype}, "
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
