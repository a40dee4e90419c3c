"""Camera geometry shared by lifting and image sampling: frustums, projections, feature sampling.

Conventions: cameras as OpenCV (x right, y down, z forward), points in the ego
frame in metres; a pixel (u, v) has its centre at image coordinates (u+0.5, v+0.5).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def feature_pixel_centres(h: int, w: int, stride: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Image coordinates (h, w, 2) (u, v) of the centres of the cells of a stride-``stride`` map."""
    v = (torch.arange(h, dtype=dtype, device=device) + 0.5) * stride
    u = (torch.arange(w, dtype=dtype, device=device) + 0.5) * stride
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], dim=-1)


def unproject(uv: torch.Tensor, depth: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor) -> torch.Tensor:
    """Ego points for pixels at depths.

    Args:
        uv: (h, w, 2) image coordinates.
        depth: (D,) metres along the camera z axis.
        intrinsics: (B, N, 3, 3); cam_to_ego: (B, N, 4, 4).
    Returns:
        (B, N, D, h, w, 3) ego points, metres.
    """
    dtype = uv.dtype
    k_inv = torch.linalg.inv(intrinsics.to(torch.float64)).to(dtype)
    ones = torch.ones_like(uv[..., :1])
    rays = torch.einsum("bnij,hwj->bnhwi", k_inv, torch.cat([uv, ones], dim=-1))  # z = 1
    pts = rays[:, :, None] * depth.to(dtype)[None, None, :, None, None, None]
    rot, t = cam_to_ego[..., :3, :3].to(dtype), cam_to_ego[..., :3, 3].to(dtype)
    return torch.einsum("bnij,bndhwj->bndhwi", rot, pts) + t[:, :, None, None, None, :]


def project(points: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, eps: float = 1e-3):
    """Project ego points (B, K, 3) into every camera.

    Returns ``(uv (B, N, K, 2) image coordinates, depth (B, N, K) metres)``; points
    behind a camera get depth <= eps and arbitrary uv.
    """
    ego_to_cam = torch.linalg.inv(cam_to_ego.to(torch.float64)).to(points.dtype)
    pc = torch.einsum("bnij,bkj->bnki", ego_to_cam[..., :3, :3], points) + ego_to_cam[..., None, :3, 3]
    z = pc[..., 2]
    k = intrinsics.to(points.dtype)
    xy = pc[..., :2] / z.clamp_min(eps)[..., None]
    uv = torch.einsum("bnij,bnkj->bnki", k[..., :2, :2], xy) + k[..., None, :2, 2]
    return uv, z


def sample_image_features(feats: torch.Tensor, uv: torch.Tensor, depth: torch.Tensor, image_hw) -> tuple:
    """Bilinear samples of per-camera feature maps at image coordinates.

    Args:
        feats: (B, N, C, h, w) feature maps covering the whole image.
        uv: (B, N, K, 2) image coordinates; depth: (B, N, K) metres.
        image_hw: (H, W) image size in pixels.
    Returns:
        ``(samples (B, N, K, C), valid (B, N, K) bool)``; invalid samples are zero.
    """
    b, n, c, h, w = feats.shape
    height, width = image_hw
    grid = torch.stack([uv[..., 0] / width * 2 - 1, uv[..., 1] / height * 2 - 1], dim=-1)
    valid = (depth > 0.1) & (grid.abs() <= 1).all(dim=-1)
    out = F.grid_sample(feats.reshape(b * n, c, h, w), grid.reshape(b * n, 1, -1, 2).to(feats.dtype),
                        mode="bilinear", padding_mode="zeros", align_corners=False)
    out = out.reshape(b, n, c, -1).permute(0, 1, 3, 2)
    return out * valid[..., None].to(out.dtype), valid


def sample_across_cameras(feats, points, intrinsics, cam_to_ego, image_hw) -> torch.Tensor:
    """Features (B, K, C) at ego points (B, K, 3): the mean over the cameras that see each point.

    Each camera samples only the points that project inside it (a point is usually seen
    by one or two of the N cameras), so the work does not grow with N.
    """
    b, n, c, h, w = feats.shape
    height, width = image_hw
    uv, z = project(points, intrinsics, cam_to_ego)
    grid = torch.stack([uv[..., 0] / width * 2 - 1, uv[..., 1] / height * 2 - 1], dim=-1)
    valid = (z > 0.1) & (grid.abs() <= 1).all(dim=-1)  # (B, N, K)
    k = points.shape[1]
    total = feats.new_zeros(b * k, c)
    for bi in range(b):
        for ni in range(n):
            idx = torch.nonzero(valid[bi, ni]).squeeze(1)
            if len(idx) == 0:
                continue
            g = grid[bi, ni, idx].to(feats.dtype).reshape(1, 1, -1, 2)
            s = F.grid_sample(feats[bi, ni][None], g, mode="bilinear", padding_mode="zeros", align_corners=False)
            rows = idx + bi * k  # distinct within one camera: a plain (parallel) indexed write suffices
            total[rows] = total[rows] + s[0, :, 0].T.to(total.dtype)
    count = valid.sum(dim=1).clamp_min(1).to(feats.dtype).reshape(b * k, 1)
    return (total / count).reshape(b, k, c)
