"""Confidence: how often a slot was seen, weighted by its opacity (a visibility proxy).

After decoding frame t, per slot k with decoded centre c_k (current ego frame),
opacity alpha_k and argmax class:

- observation  o_k = alpha_k / (1 + |c_k| / lam_dist) * 1[c_k in this frame's FoV]
- update       rho_k <- rho_k + lam * o_k * (1 - rho_k)
- decay        rho_k <- lam_dyn * rho_k where the argmax class is dynamic

and at the refresh of frame t+1, on the ego-motion-compensated centre p_k:

- eligible     rho_k >= tau_rho and alpha_k >= tau_alpha and lo <= p_k < hi

The small functions are plain torch. :func:`confidence_step` fuses the first three
(and the FoV test over N cameras) into one Taichi pass over the slots; its torch
backend composes the small functions, and tests hold the two together.
None of this is differentiable: confidence is bookkeeping, not a learned quantity.
"""

import functools

import taichi as ti
import torch

from ._common import (camera_arrays, check_backend, check_int_tensor, check_real, dynamic_class_tensor,
                      region_bounds, ti_real, validate_tensor)
from .motion import _fov_kernel, in_fov as _in_fov


def _check_unit(t, name):
    if t.numel() and bool(((t < 0) | (t > 1)).any()):
        raise ValueError(f"{name} must lie in [0, 1]")


def observation(opacities: torch.Tensor, means: torch.Tensor, in_fov: torch.Tensor,
                lam_dist: float = 20.0) -> torch.Tensor:
    """o = alpha / (1 + |mu| / lam_dist) where in_fov, else 0.

    Args:
        opacities: (K,) in [0, 1].
        means: (K, 3) decoded centres, metres in the ego frame (|mu| is the range to the ego origin).
        in_fov: bool (K,).
        lam_dist: metres; the range at which an observation counts half.

    Returns:
        (K,) observations in [0, 1], dtype of ``opacities``.
    """
    validate_tensor(opacities, "opacities", (None,))
    k = opacities.shape[0]
    validate_tensor(means, "means", (k, 3), opacities.dtype, opacities.device)
    if not isinstance(in_fov, torch.Tensor) or in_fov.dtype != torch.bool or in_fov.shape != (k,):
        raise ValueError(f"in_fov must be a bool tensor of shape ({k},)")
    lam_dist = check_real(lam_dist, "lam_dist", lo=0.0, lo_open=True)
    return opacities / (1 + means.norm(dim=-1) / lam_dist) * in_fov.to(opacities.dtype)


def update_confidence(rho: torch.Tensor, obs: torch.Tensor, lam: float = 0.8) -> torch.Tensor:
    """rho + lam * obs * (1 - rho): rho (K,) and obs (K,) in [0, 1]; lam in [0, 1]."""
    validate_tensor(rho, "rho", (None,))
    validate_tensor(obs, "obs", (rho.shape[0],), rho.dtype, rho.device)
    lam = check_real(lam, "lam", 0.0, 1.0)
    return rho + lam * obs * (1 - rho)


def dynamic_decay(rho: torch.Tensor, classes: torch.Tensor, dynamic_classes, lam_dyn: float = 0.9) -> torch.Tensor:
    """rho * lam_dyn where ``classes`` (K,) int is one of ``dynamic_classes`` (ids chosen by the caller)."""
    validate_tensor(rho, "rho", (None,))
    check_int_tensor(classes, "classes", (rho.shape[0],), rho.device)
    dyn = dynamic_class_tensor(dynamic_classes, rho.device)
    lam_dyn = check_real(lam_dyn, "lam_dyn", 0.0, 1.0)
    return torch.where(torch.isin(classes, dyn), rho * lam_dyn, rho)


def eligible(rho: torch.Tensor, opacities: torch.Tensor, positions: torch.Tensor, region=None,
             tau_rho: float = 0.01, tau_alpha: float = 0.01) -> torch.Tensor:
    """bool (K,): rho >= tau_rho and alpha >= tau_alpha and lo <= position < hi.

    ``region``: None, a VoxelGrid, six numbers [x0, y0, z0, x1, y1, z1] metres or a (2, 3) tensor.
    """
    validate_tensor(rho, "rho", (None,))
    k = rho.shape[0]
    validate_tensor(opacities, "opacities", (k,), rho.dtype, rho.device)
    validate_tensor(positions, "positions", (k, 3), rho.dtype, rho.device)
    tau_rho, tau_alpha = check_real(tau_rho, "tau_rho"), check_real(tau_alpha, "tau_alpha")
    lo, hi = region_bounds(region, positions.dtype, positions.device)
    inside = ((positions >= lo) & (positions < hi)).all(dim=-1)
    return (rho >= tau_rho) & (opacities >= tau_alpha) & inside


@functools.cache
def _step_kernel(real):
    seen, _ = _fov_kernel(real)
    arr1, arr2, arr3 = (ti.types.ndarray(dtype=real, ndim=n) for n in (1, 2, 3))

    @ti.kernel
    def step(means: arr2, opac: arr1, rho: arr1, classes: ti.types.ndarray(dtype=ti.i64, ndim=1),
             dyn: ti.types.ndarray(dtype=ti.i64, ndim=1), num_dyn: ti.i32, intr: arr3, w2c: arr3,
             ncam: ti.i32, width: real, height: real, lam: real, lam_dist: real, lam_dyn: real,
             rho_out: arr1, obs_out: arr1, fov_out: ti.types.ndarray(dtype=ti.u8, ndim=1)):
        for i in range(means.shape[0]):
            px, py, pz = means[i, 0], means[i, 1], means[i, 2]
            f = seen(px, py, pz, intr, w2c, ncam, width, height)
            o = opac[i] / (1 + ti.sqrt(px * px + py * py + pz * pz) / lam_dist) * ti.cast(f, real)
            r = rho[i] + lam * o * (1 - rho[i])
            c = classes[i]
            is_dyn = 0
            for d in range(num_dyn):
                if dyn[d] == c:
                    is_dyn = 1
            if is_dyn:
                r = r * lam_dyn
            rho_out[i], obs_out[i], fov_out[i] = r, o, ti.cast(f, ti.u8)

    return step


def confidence_step(rho: torch.Tensor, opacities: torch.Tensor, means: torch.Tensor, classes: torch.Tensor,
                    cameras, dynamic_classes=(), lam: float = 0.8, lam_dist: float = 20.0, lam_dyn: float = 0.9,
                    backend: str = "taichi"):
    """One frame's confidence update for K decoded slots, fused: FoV -> observation -> update -> decay.

    Args:
        rho: (K,) confidence in [0, 1] before this frame. opacities: (K,) this frame's decoded alpha in [0, 1].
        means: (K, 3) this frame's decoded centres (metres, current ego frame = the cameras' world frame).
        classes: (K,) int argmax classes (any id; -1 for "none yet").
        cameras: :class:`engine.Cameras` of this frame. dynamic_classes: ids whose slots decay.
        lam, lam_dist (metres, > 0), lam_dyn: see the module docstring.

    Returns:
        ``(rho_new (K,), obs (K,), fov bool (K,))``.
    """
    validate_tensor(rho, "rho", (None,))
    k, dtype, device = rho.shape[0], rho.dtype, rho.device
    validate_tensor(opacities, "opacities", (k,), dtype, device)
    validate_tensor(means, "means", (k, 3), dtype, device)
    check_int_tensor(classes, "classes", (k,), device)
    _check_unit(rho, "rho")
    _check_unit(opacities, "opacities")
    check_backend(backend, (rho, "rho"))
    lam, lam_dyn = check_real(lam, "lam", 0.0, 1.0), check_real(lam_dyn, "lam_dyn", 0.0, 1.0)
    lam_dist = check_real(lam_dist, "lam_dist", 0.0, lo_open=True)
    if backend == "torch":
        fov = _in_fov(means, cameras, backend="torch")
        obs = observation(opacities, means, fov, lam_dist)
        return dynamic_decay(update_confidence(rho, obs, lam), classes, dynamic_classes, lam_dyn), obs, fov

    intr, w2c = camera_arrays(cameras, dtype, device)
    dyn = dynamic_class_tensor(dynamic_classes, device)
    rho_new, obs = torch.empty_like(rho), torch.empty_like(rho)
    fov = torch.empty(k, dtype=torch.uint8, device=device)
    if k:
        _step_kernel(ti_real(dtype))(means.contiguous(), opacities.contiguous(), rho.contiguous(),
                                     classes.to(torch.int64).contiguous(), dyn, dyn.numel(), intr, w2c, len(cameras),
                                     float(cameras.width), float(cameras.height), lam, lam_dist, lam_dyn,
                                     rho_new, obs, fov)
    return rho_new, obs, fov.view(torch.bool)
