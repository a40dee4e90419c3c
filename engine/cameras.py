"""Pinhole cameras with OpenCV axes (x right, y down, z forward)."""
from __future__ import annotations

import operator

import torch

from ._checks import validate_tensor


def _image_size(value, name: str) -> int:
    """``value`` as a positive int; an error naming ``name`` for anything else (no rounding)."""
    if isinstance(value, bool):
        raise TypeError(f"Cameras: {name} must be a positive int (pixels), got {value!r}")
    try:
        size = operator.index(value)
    except TypeError:
        raise TypeError(f"Cameras: {name} must be a positive int (pixels), got {value!r} "
                        f"({type(value).__name__})") from None
    if size < 1:
        raise ValueError(f"Cameras: {name} must be a positive int (pixels), got {size}")
    return size


class Cameras:
    """N pinhole cameras sharing one image size.

    Args:
        intrinsics: (N, 3, 3) matrices [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels.
        world_to_cam: (N, 4, 4) rigid transforms from the world (the Gaussians'
            frame) to each camera.
        width, height: image size in pixels, positive ints (numpy and 0-dim torch
            integers too; 2.5, 320.0 and "320" are refused, not rounded).

    Raises:
        TypeError, ValueError: naming the argument, for a wrong type, shape or size,
            non-finite values, focal lengths <= 0, an intrinsics row 3 other than
            (0, 0, 1) or a world_to_cam that is not rigid.

    Pixel (u, v) has its centre at image coordinates (u + 0.5, v + 0.5); a camera
    point (X, Y, Z) projects to (fx X / Z + cx, fy Y / Z + cy).
    """

    def __init__(self, intrinsics, world_to_cam, width: int, height: int):
        validate_tensor(intrinsics, "intrinsics", (None, 3, 3))
        n = intrinsics.shape[0]
        validate_tensor(world_to_cam, "world_to_cam", (n, 4, 4), intrinsics.dtype, intrinsics.device)
        width, height = _image_size(width, "width"), _image_size(height, "height")
        if n and bool((intrinsics[:, 0, 0] <= 0).any() | (intrinsics[:, 1, 1] <= 0).any()):
            raise ValueError("intrinsics: focal lengths fx, fy must be positive")
        if n:
            # The projection reads fx, fy, cx, cy only: any other last row would be ignored
            # silently (a projective matrix is not a pinhole camera of this model).
            last = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64, device=intrinsics.device)
            bad = (intrinsics[:, 2].double() - last).abs().amax(dim=1) > 1e-6
            if bool(bad.any()):
                i = int(torch.nonzero(bad)[0])
                raise ValueError(f"intrinsics[{i}]: the last row must be (0, 0, 1), got "
                                 f"{tuple(round(float(v), 6) for v in intrinsics[i, 2])}")
        if n:
            rot = world_to_cam[:, :3, :3].double()
            eye = torch.eye(3, dtype=torch.float64, device=rot.device)
            if not torch.allclose(rot @ rot.transpose(1, 2), eye.expand_as(rot), atol=1e-4) or \
                    not torch.allclose(world_to_cam[:, 3].double(), torch.tensor([0, 0, 0, 1.0], dtype=torch.float64, device=rot.device).expand(n, 4)):
                raise ValueError("world_to_cam must hold rigid transforms (orthonormal rotation, last row 0 0 0 1)")
        self.intrinsics, self.world_to_cam = intrinsics, world_to_cam
        self.width, self.height = width, height

    def __len__(self) -> int:
        return self.intrinsics.shape[0]

    def __repr__(self) -> str:
        return f"Cameras(N={len(self)}, {self.width}x{self.height}, dtype={self.dtype})"

    @property
    def dtype(self) -> torch.dtype:
        return self.intrinsics.dtype

    @property
    def device(self) -> torch.device:
        return self.intrinsics.device

    def to(self, dtype=None, device=None) -> "Cameras":
        return Cameras(self.intrinsics.to(device=device, dtype=dtype), self.world_to_cam.to(device=device, dtype=dtype),
                       self.width, self.height)

    def scaled(self, factor: float) -> "Cameras":
        """The same cameras at ``factor`` times the image size (e.g. 0.25 for the depth loss)."""
        k = self.intrinsics.clone()
        k[:, :2] *= factor
        return Cameras(k, self.world_to_cam, round(self.width * factor), round(self.height * factor))

    def to_camera(self, points: torch.Tensor) -> torch.Tensor:
        """World points (K, 3) in each camera's frame, (N, K, 3)."""
        r, t = self.world_to_cam[:, :3, :3].to(points.dtype), self.world_to_cam[:, :3, 3].to(points.dtype)
        return torch.einsum("nij,kj->nki", r, points) + t[:, None, :]

    def project(self, points: torch.Tensor):
        """Project world points (K, 3): image coordinates (N, K, 2) and camera depth z (N, K).

        Points with z <= 0 get non-finite or meaningless coordinates; mask them by depth.
        """
        pc = self.to_camera(points)
        z = pc[..., 2]
        k = self.intrinsics.to(points.dtype)
        u = k[:, None, 0, 0] * pc[..., 0] / z + k[:, None, 0, 2]
        v = k[:, None, 1, 1] * pc[..., 1] / z + k[:, None, 1, 2]
        return torch.stack([u, v], dim=-1), z
