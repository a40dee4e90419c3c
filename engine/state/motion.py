"""Moving the state with the ego vehicle, and which slots the cameras see.

``propagate`` is plain torch (differentiable w.r.t. positions and the transform);
``in_fov`` runs one Taichi thread per point over all N cameras, with a torch
twin built on :meth:`engine.Cameras.project`.
"""

import functools

import taichi as ti
import torch

from ._common import camera_arrays, check_backend, ti_real, validate_tensor


def propagate(positions: torch.Tensor, ego_motion: torch.Tensor):
    """Move positions by a rigid ego motion.

    Args:
        positions: (K, 3) metres in the previous ego frame.
        ego_motion: (4, 4) ``prev_to_current`` homogeneous transform (any float dtype;
            applied in the positions' dtype).

    Returns:
        ``(new_positions (K, 3), displacement (K, 3))``: T·p in the current frame and
        ``new_positions - positions`` (what the feature-aware EMC reads). Differentiable.
    """
    validate_tensor(positions, "positions", (None, 3))
    validate_tensor(ego_motion, "ego_motion", (4, 4))
    last = ego_motion[3].detach().double().cpu()
    if not torch.allclose(last, torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
        raise ValueError(f"ego_motion must be homogeneous (last row 0 0 0 1), got {last.tolist()}")
    t = ego_motion.to(device=positions.device, dtype=positions.dtype)
    new = positions @ t[:3, :3].T + t[:3, 3]
    return new, new - positions


@functools.cache
def _fov_kernel(real):
    @ti.func
    def seen(px, py, pz, intr: ti.template(), w2c: ti.template(), ncam, width, height):
        """1 where (px, py, pz) projects inside at least one camera's image, else 0."""
        hit = 0
        for c in range(ncam):
            x = w2c[c, 0, 0] * px + w2c[c, 0, 1] * py + w2c[c, 0, 2] * pz + w2c[c, 0, 3]
            y = w2c[c, 1, 0] * px + w2c[c, 1, 1] * py + w2c[c, 1, 2] * pz + w2c[c, 1, 3]
            z = w2c[c, 2, 0] * px + w2c[c, 2, 1] * py + w2c[c, 2, 2] * pz + w2c[c, 2, 3]
            if z > 0:
                u = intr[c, 0, 0] * x / z + intr[c, 0, 2]
                v = intr[c, 1, 1] * y / z + intr[c, 1, 2]
                if u >= 0 and u < width and v >= 0 and v < height:
                    hit = 1
        return hit

    @ti.kernel
    def fov(points: ti.types.ndarray(dtype=real, ndim=2), intr: ti.types.ndarray(dtype=real, ndim=3),
            w2c: ti.types.ndarray(dtype=real, ndim=3), ncam: ti.i32, width: real, height: real,
            out: ti.types.ndarray(dtype=ti.u8, ndim=1)):
        for i in range(points.shape[0]):
            out[i] = ti.cast(seen(points[i, 0], points[i, 1], points[i, 2], intr, w2c, ncam, width, height), ti.u8)

    return seen, fov


def in_fov(points: torch.Tensor, cameras, backend: str = "taichi") -> torch.Tensor:
    """Which points at least one camera sees.

    Args:
        points: (K, 3) metres in the cameras' world frame.
        cameras: :class:`engine.Cameras` (N cameras, one image size W x H).
        backend: "taichi" (one thread per point) or "torch" (the reference).

    Returns:
        bool (K,): True where, in at least one camera, the camera depth z > 0 and the
        projection (u, v) = (fx X/Z + cx, fy Y/Z + cy) lies in 0 <= u < W, 0 <= v < H.
    """
    validate_tensor(points, "points", (None, 3))
    intr, w2c = camera_arrays(cameras, points.dtype, points.device)
    check_backend(backend, (points, "points"))
    if backend == "torch":
        if len(cameras) == 0:
            return torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
        uv, z = cameras.to(dtype=points.dtype).project(points)
        inside = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < cameras.width) & \
            (uv[..., 1] >= 0) & (uv[..., 1] < cameras.height)
        return inside.any(dim=0)
    out = torch.zeros(points.shape[0], dtype=torch.uint8, device=points.device)
    if points.shape[0] and len(cameras):
        _fov_kernel(ti_real(points.dtype))[1](points.contiguous(), intr, w2c, len(cameras),
                                              float(cameras.width), float(cameras.height), out)
    return out.view(torch.bool)
