"""Differentiable depth rendering of Gaussians onto pinhole cameras (3DGS conventions, as gsplat).

:func:`render_depth` composes three small ops:

1. :func:`~engine.raster._project.project_gaussians` (torch, autograd): EWA projection
   to 2D means, conics and depths, with gsplat's Jacobian clamp and 0.3 px^2 low-pass;
2. :func:`~engine.raster._tiles.bin_gaussians` (torch, no grad): footprints binned into
   16 x 16 tiles, each tile's list sorted front to back;
3. :func:`~engine.raster._taichi.composite` (Taichi, hand-written backward): per-pixel
   front-to-back compositing.

``backend="torch"`` replaces steps 2-3 by the brute-force reference
:func:`~engine.raster._torch.composite_reference` (every Gaussian against every pixel).
"""
from __future__ import annotations

import math

from .._checks import check_choice
from .._field_data import FieldData
from .._runtime import check_device
from ..cameras import Cameras
from ..geometry import floor_scales
from ._project import Projected, project_gaussians
from ._taichi import composite
from ._tiles import bin_gaussians
from ._torch import composite_reference

BACKENDS = ("taichi", "torch")

__all__ = ["render_depth", "project_gaussians", "bin_gaussians", "composite", "composite_reference",
           "Projected", "BACKENDS"]


def _check_args(field, cameras, near, far, backend, alpha_cap):
    if not isinstance(field, FieldData):
        raise TypeError(f"field must be an engine.GaussianField, got {type(field).__name__}")
    if not isinstance(cameras, Cameras):
        raise TypeError(f"cameras must be an engine.Cameras, got {type(cameras).__name__}")
    check_choice(backend, BACKENDS, "backend")
    if not (isinstance(near, (int, float)) and math.isfinite(near) and near > 0):
        raise ValueError(f"near must be a positive finite number (metres), got {near!r}")
    if not (isinstance(far, (int, float)) and far > near):
        raise ValueError(f"far must be a number larger than near={near}, got {far!r}")
    if not (isinstance(alpha_cap, (int, float)) and 0 < alpha_cap <= 1):
        raise ValueError(f"alpha_cap must lie in (0, 1], got {alpha_cap!r}")
    if cameras.device != field.device:
        raise ValueError(f"cameras are on {cameras.device} but the field is on {field.device}")
    if backend == "taichi":
        check_device(field.means, "field.means")


def render_depth(field: FieldData, cameras: Cameras, near: float = 0.01, far: float = 1e10,
                 backend: str = "taichi", alpha_cap: float = 0.999, expected: bool = False):
    """Render the depth and accumulated alpha of ``field`` on every camera.

    Per pixel (u, v), centre (u + 0.5, v + 0.5), the Gaussians with camera depth
    in [near, far] are composited front to back by the depth z of their means (ties
    by Gaussian index): ``alpha_i = min(alpha_cap, o_i exp(-d^T Sigma2D^-1 d / 2))``;
    a Gaussian with ``alpha_i < 1/255`` is skipped; compositing stops before the
    Gaussian that would take the transmittance to ``T (1 - alpha_i) <= 1e-4``;
    ``w_i = alpha_i T_i``. Scales below :data:`engine.geometry.SCALE_FLOOR` (1e-6 m) are
    clamped up to it (no gradient flows to a scale below the floor), as in :func:`engine.splat`.

    Args:
        field: K Gaussians (float32 or float64).
        cameras: N pinhole cameras on the field's device (cast to the field's dtype).
        near, far: depth range in metres; Gaussians outside are culled.
        backend: "taichi" (tiled kernels) or "torch" (brute-force reference, small sizes only).
        alpha_cap: the largest alpha one Gaussian may reach (gsplat 1.5: 0.999).
        expected: return the expected depth ``sum w z / max(sum w, 1e-10)`` (gsplat's
            "ED") instead of the accumulated ``sum w z``.

    Returns:
        ``(depth (N, H, W) metres, alpha (N, H, W))``, differentiable with respect to
        means, scales, rotations (through their normalisation) and opacities.
    """
    _check_args(field, cameras, near, far, backend, alpha_cap)
    dtype = field.dtype
    proj = project_gaussians(field.means, floor_scales(field.scales), field.rotations, cameras.intrinsics.to(dtype),
                             cameras.world_to_cam.to(dtype), cameras.width, cameras.height, float(near), float(far))
    opac = field.opacities.expand(len(cameras), -1)
    w, h = cameras.width, cameras.height
    if backend == "taichi":
        bins = bin_gaussians(proj.means2d.detach(), proj.variances.detach(), proj.depths.detach(),
                             opac.detach(), proj.valid, w, h)
        depth, alpha = composite(proj.means2d, proj.conics, opac, proj.depths, bins, w, h, alpha_cap)
    else:
        depth, alpha = composite_reference(proj.means2d, proj.conics, opac, proj.depths, proj.valid, w, h, alpha_cap)
    if expected:
        depth = depth / alpha.clamp_min(1e-10)
    return depth, alpha
