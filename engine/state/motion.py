"""Moving the state with the ego vehicle, and which slots the cameras see.

``propagate`` (positions) and ``propagate_rotations`` (quaternions) are plain torch in
float64, differentiable w.r.t. what they move;
``in_fov`` runs one Taichi thread per point over all N cameras, with a torch
twin built on :meth:`engine.Cameras.project`.
"""

import functools

import taichi as ti
import torch

from ._common import camera_arrays, check_backend, ti_real, validate_tensor


def _check_motion(ego_motion: torch.Tensor) -> torch.Tensor:
    """The (4, 4) transform as float64 on the host side of the check; raises naming ``ego_motion``."""
    validate_tensor(ego_motion, "ego_motion", (4, 4))
    t = ego_motion.detach().double()
    last = t[3].cpu()
    if not torch.allclose(last, torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
        raise ValueError(f"ego_motion must be homogeneous (last row 0 0 0 1), got {last.tolist()}")
    return t


def propagate(positions: torch.Tensor, ego_motion: torch.Tensor):
    """Move positions by a rigid ego motion (Eq. 1's geometric part: p = T mu).

    Args:
        positions: (K, 3) metres in the previous ego frame.
        ego_motion: (4, 4) ``prev_to_current`` homogeneous transform, any float dtype.

    Returns:
        ``(new_positions (K, 3), displacement (K, 3))`` in the positions' dtype: T·p in the
        current frame and ``new_positions - positions``, both computed in float64 (a float32
        transform of points 40 m out would already lose millimetres) and then rounded once.
        Differentiable w.r.t. the positions (and a transform that requires grad).
    """
    validate_tensor(positions, "positions", (None, 3))
    _check_motion(ego_motion)
    t = ego_motion.to(device=positions.device, dtype=torch.float64)
    p = positions.double()
    new = p @ t[:3, :3].T + t[:3, 3]
    return new.to(positions.dtype), (new - p).to(positions.dtype)


def _matrix_to_quaternion(r: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (4,) wxyz, w >= 0, of a float64 rotation matrix (3, 3).

    Shepperd's method: divide by the largest of the four candidate components, so no
    branch divides by a number near zero.
    """
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    cand = torch.stack([tr, r[0, 0], r[1, 1], r[2, 2]])
    i = int(torch.argmax(cand))
    if i == 0:
        s = 2.0 * torch.sqrt(1.0 + tr)
        q = torch.stack([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    elif i == 1:
        s = 2.0 * torch.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = torch.stack([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s])
    elif i == 2:
        s = 2.0 * torch.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = torch.stack([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s])
    else:
        s = 2.0 * torch.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = torch.stack([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s])
    q = q / q.norm()
    return q if q[0] >= 0 else -q


def propagate_rotations(quats: torch.Tensor, ego_motion: torch.Tensor) -> torch.Tensor:
    """Rotate Gaussian orientations with the ego motion: q' = q_T ⊗ q (left multiplication).

    Args:
        quats: (K, 4) quaternions (w, x, y, z) in the previous ego frame (need not be unit).
        ego_motion: (4, 4) ``prev_to_current`` rigid transform; its rotation block must be
            orthonormal with determinant +1 (within 1e-6).

    Returns:
        (K, 4) unit quaternions in the dtype of ``quats``, so that R(q') = R_T · R(q). The
        product and the normalisation run in float64. Differentiable w.r.t. ``quats``.
    """
    validate_tensor(quats, "quats", (None, 4))
    t = _check_motion(ego_motion).cpu()
    r = t[:3, :3]
    if not (torch.allclose(r @ r.T, torch.eye(3, dtype=torch.float64), atol=1e-6)
            and abs(float(torch.det(r)) - 1.0) < 1e-6):
        raise ValueError("ego_motion's rotation block must be a rotation (orthonormal, det +1)")
    if quats.numel() and bool((quats.detach().norm(dim=-1) == 0).any()):
        raise ValueError("quats contains a zero quaternion")
    a = _matrix_to_quaternion(r).to(quats.device)
    b = quats.double()
    aw, ax, ay, az = a.unbind()
    bw, bx, by, bz = b.unbind(-1)
    out = torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                       aw * bx + ax * bw + ay * bz - az * by,
                       aw * by - ax * bz + ay * bw + az * bx,
                       aw * bz + ax * by - ay * bx + az * bw], dim=-1)
    return (out / out.norm(dim=-1, keepdim=True)).to(quats.dtype)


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
