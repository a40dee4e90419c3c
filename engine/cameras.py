"""Pinhole cameras with OpenCV axes (x right, y down, z forward)."""
from __future__ import annotations

import torch

from .field import validate_tensor


class Cameras:
    """N pinhole cameras sharing one image size.

    Args:
        intrinsics: (N, 3, 3) matrices [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels.
        world_to_cam: (N, 4, 4) rigid transforms from the world (the Gaussians'
            frame) to each camera.
        width, height: image size in pixels.

    Pixel (u, v) has its centre at image coordinates (u + 0.5, v + 0.5); a camera
    point (X, Y, Z) projects to (fx X / Z + cx, fy Y / Z + cy).
    """

    def __init__(self, intrinsics, world_to_cam, width: int, height: int):
        validate_tensor(intrinsics, "intrinsics", (None, 3, 3))
        n = intrinsics.shape[0]
        validate_tensor(world_to_cam, "world_to_cam", (n, 4, 4), intrinsics.dtype, intrinsics.device)
        if int(width) < 1 or int(height) < 1:
            raise ValueError(f"width and height must be positive, got {width} x {height}")
        if n and bool((intrinsics[:, 0, 0] <= 0).any() | (intrinsics[:, 1, 1] <= 0).any()):
            raise ValueError("intrinsics: focal lengths fx, fy must be positive")
        if n:
            rot = world_to_cam[:, :3, :3].double()
            eye = torch.eye(3, dtype=torch.float64, device=rot.device)
            if not torch.allclose(rot @ rot.transpose(1, 2), eye.expand_as(rot), atol=1e-4) or \
                    not torch.allclose(world_to_cam[:, 3].double(), torch.tensor([0, 0, 0, 1.0], dtype=torch.float64, device=rot.device).expand(n, 4)):
                raise ValueError("world_to_cam must hold rigid transforms (orthonormal rotation, last row 0 0 0 1)")
        self.intrinsics, self.world_to_cam = intrinsics, world_to_cam
        self.width, self.height = int(width), int(height)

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
