"""Confidence: how often a slot was seen, weighted by its opacity (a visibility proxy).

After decoding frame t, per slot k with decoded centre c_k (current ego frame),
opacity alpha_k and argmax class:

- observation  o_k = alpha_k / (1 + |c_k| / lam_dist) * 1[c_k in this frame's FoV]
- update       rho_k <- rho_k + lam * o_k * (1 - rho_k)
- decay        rho_k <- lam_dyn * rho_k where the argmax class is dynamic

and at the refresh of frame t+1, on the ego-motion-compensated centre p_k:

- eligible     (rho_k >= tau_rho or alpha_k >= tau_alpha) and lo <= p_k < hi

The paper's rule: a slot is kept if it is visible now (alpha) OR was observed well in
the past (rho). The OR is what lets an occluded slot, whose opacity is trained to mean
visibility and so goes faint, survive on its accumulated confidence.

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
from .motion import in_fov as _in_fov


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

    The paper's K' = {k | (rho_k >= tau_rho or alpha_k >= tau_alpha) and p_k in V_p}: either
    visible in the current frame or observed well in the past. The torch reference of the
    eligibility that the Taichi EMC kernel and the fused CPU prune kernel re-derive.

    Args:
        rho: (K,) accumulated confidence. opacities: (K,) the last decoded alpha.
        positions: (K, 3) metres (the compensated centres p = T mu).
        region: None, a VoxelGrid, six numbers [x0, y0, z0, x1, y1, z1] metres or a (2, 3) tensor.
        tau_rho, tau_alpha: the thresholds (the paper's 0.01 each).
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
def _step_kernel(real, serial: bool):
    arr2 = ti.types.ndarray(dtype=real, ndim=2)

    @ti.kernel
    def step(src: arr2, classes: ti.types.ndarray(dtype=ti.i64, ndim=1), par: ti.types.ndarray(dtype=ti.f64, ndim=1),
             out: arr2):
        # src (K, 5): c xyz, alpha, rho; out (K, 3): rho_new, obs, fov (0 / 1)
        # par: lam, lam_dist, lam_dyn, width, height, N cameras, D dynamic ids, the D ids, then per
        # camera intrinsics (9) and world_to_cam's top rows (12); packed because every ndarray
        # argument of a launch costs tens of microseconds on the CPU
        ti.loop_config(serialize=serial)
        for i in range(src.shape[0]):
            lam, lam_dist, lam_dyn = ti.cast(par[0], real), ti.cast(par[1], real), ti.cast(par[2], real)
            width, height = ti.cast(par[3], real), ti.cast(par[4], real)
            ncam, ndyn = ti.cast(par[5], ti.i32), ti.cast(par[6], ti.i32)
            px, py, pz = src[i, 0], src[i, 1], src[i, 2]
            f = 0
            for c in range(ncam):  # the same arithmetic, in the same dtype, as Cameras.project
                o = 7 + ndyn + 21 * c
                x = ti.cast(par[o + 9], real) * px + ti.cast(par[o + 10], real) * py \
                    + ti.cast(par[o + 11], real) * pz + ti.cast(par[o + 12], real)
                y = ti.cast(par[o + 13], real) * px + ti.cast(par[o + 14], real) * py \
                    + ti.cast(par[o + 15], real) * pz + ti.cast(par[o + 16], real)
                z = ti.cast(par[o + 17], real) * px + ti.cast(par[o + 18], real) * py \
                    + ti.cast(par[o + 19], real) * pz + ti.cast(par[o + 20], real)
                if z > 0:
                    u = ti.cast(par[o], real) * x / z + ti.cast(par[o + 2], real)
                    v = ti.cast(par[o + 4], real) * y / z + ti.cast(par[o + 5], real)
                    if u >= 0 and u < width and v >= 0 and v < height:
                        f = 1
            a, r = src[i, 3], src[i, 4]
            obs = a / (1 + ti.sqrt(px * px + py * py + pz * pz) / lam_dist) * ti.cast(f, real)
            r = r + lam * obs * (1 - r)
            is_dyn = 0
            for d in range(ndyn):
                if ti.cast(par[7 + d], ti.i64) == classes[i]:
                    is_dyn = 1
            if is_dyn:
                r = r * lam_dyn
            out[i, 0], out[i, 1], out[i, 2] = r, obs, ti.cast(f, real)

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

    intr, w2c = camera_arrays(cameras, torch.float64, device)
    dyn = dynamic_class_tensor(dynamic_classes, device)
    ncam = intr.shape[0]
    par = torch.cat([torch.tensor([lam, lam_dist, lam_dyn, float(cameras.width), float(cameras.height), ncam,
                                   dyn.numel()], dtype=torch.float64, device=device), dyn.double(),
                     torch.cat([intr.reshape(ncam, 9), w2c[:, :3].reshape(ncam, 12)], 1).reshape(-1)])
    out = torch.empty(k, 3, dtype=dtype, device=device)
    if k:
        src = torch.cat([means, opacities[:, None], rho[:, None]], 1)
        _step_kernel(ti_real(dtype), device.type == "cpu" and k * max(ncam, 1) <= 65536)(
            src, classes.to(torch.int64).contiguous(), par, out)
    return out[:, 0], out[:, 1], out[:, 2] > 0
