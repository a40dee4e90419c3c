"""Confidence: how often a slot was seen, weighted by its opacity (a visibility proxy).

Per frame and slot k:

- observation  o_k = alpha_k / (1 + |mu_k| / lam_dist) * 1[in FoV]
- update       rho_k <- rho_k + lam * o_k * (1 - rho_k)
- decay        rho_k <- lam_dyn * rho_k where the predicted class is dynamic
- eligible     (rho_k >= tau_rho or alpha_k >= tau_alpha) and lo <= mu_k < hi

The four small functions are plain torch. :func:`confidence_step` fuses all four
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
    """bool (K,): (rho >= tau_rho or alpha >= tau_alpha) and lo <= position < hi.

    ``region``: None, a VoxelGrid, six numbers [x0, y0, z0, x1, y1, z1] metres or a (2, 3) tensor.
    """
    validate_tensor(rho, "rho", (None,))
    k = rho.shape[0]
    validate_tensor(opacities, "opacities", (k,), rho.dtype, rho.device)
    validate_tensor(positions, "positions", (k, 3), rho.dtype, rho.device)
    tau_rho, tau_alpha = check_real(tau_rho, "tau_rho"), check_real(tau_alpha, "tau_alpha")
    lo, hi = region_bounds(region, positions.dtype, positions.device)
    inside = ((positions >= lo) & (positions < hi)).all(dim=-1)
    return ((rho >= tau_rho) | (opacities >= tau_alpha)) & inside


@functools.cache
def _step_kernel(real):
    seen, _ = _fov_kernel(real)
    arr1, arr2, arr3 = (ti.types.ndarray(dtype=real, ndim=n) for n in (1, 2, 3))

    @ti.kernel
    def step(means: arr2, opac: arr1, rho: arr1, classes: ti.types.ndarray(dtype=ti.i64, ndim=1),
             dyn: ti.types.ndarray(dtype=ti.i64, ndim=1), num_dyn: ti.i32, intr: arr3, w2c: arr3,
             ncam: ti.i32, width: real, height: real, box: arr1, par: arr1,
             rho_out: arr1, obs_out: arr1, fov_out: ti.types.ndarray(dtype=ti.u8, ndim=1),
             elig_out: ti.types.ndarray(dtype=ti.u8, ndim=1)):
        # par: lam, lam_dist, lam_dyn, tau_rho, tau_alpha; box: lo x y z, hi x y z
        for i in range(means.shape[0]):
            px, py, pz = means[i, 0], means[i, 1], means[i, 2]
            f = seen(px, py, pz, intr, w2c, ncam, width, height)
            a = opac[i]
            o = a / (1 + ti.sqrt(px * px + py * py + pz * pz) / par[1]) * ti.cast(f, real)
            r = rho[i] + par[0] * o * (1 - rho[i])
            c = classes[i]
            is_dyn = 0
            for d in range(num_dyn):
                if dyn[d] == c:
                    is_dyn = 1
            if is_dyn:
                r = r * par[2]
            inside = (px >= box[0] and px < box[3] and py >= box[1] and py < box[4]
                      and pz >= box[2] and pz < box[5])
            keep = (r >= par[3] or a >= par[4]) and inside
            rho_out[i], obs_out[i] = r, o
            fov_out[i], elig_out[i] = ti.cast(f, ti.u8), ti.cast(keep, ti.u8)

    return step


def confidence_step(rho: torch.Tensor, opacities: torch.Tensor, means: torch.Tensor, classes: torch.Tensor,
                    cameras, dynamic_classes=(), region=None, lam: float = 0.8, lam_dist: float = 20.0,
                    lam_dyn: float = 0.9, tau_rho: float = 0.01, tau_alpha: float = 0.01,
                    backend: str = "taichi"):
    """One frame of bookkeeping for K slots, fused: FoV -> observation -> update -> decay -> eligibility.

    Args:
        rho: (K,) confidence in [0, 1]. opacities: (K,) in [0, 1].
        means: (K, 3) decoded centres (metres, current ego frame = the cameras' world frame).
        classes: (K,) int predicted classes (any id; -1 for "none yet").
        cameras: :class:`engine.Cameras`. dynamic_classes: ids whose slots decay.
        region: the box a slot must stay inside (see :func:`eligible`).

    Returns:
        ``(rho_new (K,), obs (K,), fov bool (K,), eligible bool (K,))``; ``eligible`` is
        computed from ``rho_new``.
    """
    validate_tensor(rho, "rho", (None,))
    k, dtype, device = rho.shape[0], rho.dtype, rho.device
    validate_tensor(opacities, "opacities", (k,), dtype, device)
    validate_tensor(means, "means", (k, 3), dtype, device)
    check_int_tensor(classes, "classes", (k,), device)
    _check_unit(rho, "rho")
    _check_unit(opacities, "opacities")
    check_backend(backend, (rho, "rho"))
    if backend == "torch":
        fov = _in_fov(means, cameras, backend="torch")
        obs = observation(opacities, means, fov, lam_dist)
        new = dynamic_decay(update_confidence(rho, obs, lam), classes, dynamic_classes, lam_dyn)
        return new, obs, fov, eligible(new, opacities, means, region, tau_rho, tau_alpha)

    par = torch.tensor([check_real(lam, "lam", 0.0, 1.0), check_real(lam_dist, "lam_dist", 0.0, lo_open=True),
                        check_real(lam_dyn, "lam_dyn", 0.0, 1.0), check_real(tau_rho, "tau_rho"),
                        check_real(tau_alpha, "tau_alpha")], dtype=dtype, device=device)
    lo, hi = region_bounds(region, dtype, device)
    intr, w2c = camera_arrays(cameras, dtype, device)
    ncam = len(cameras)
    dyn = dynamic_class_tensor(dynamic_classes, device)
    num_dyn = dyn.numel()
    rho_new, obs = torch.empty_like(rho), torch.empty_like(rho)
    fov = torch.empty(k, dtype=torch.uint8, device=device)
    elig = torch.empty(k, dtype=torch.uint8, device=device)
    if k:
        _step_kernel(ti_real(dtype))(means.contiguous(), opacities.contiguous(), rho.contiguous(),
                                     classes.to(torch.int64).contiguous(), dyn, num_dyn, intr, w2c, ncam,
                                     float(cameras.width), float(cameras.height), torch.cat([lo, hi]), par,
                                     rho_new, obs, fov, elig)
    return rho_new, obs, fov.view(torch.bool), elig.view(torch.bool)
