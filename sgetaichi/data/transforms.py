"""Image resize/crop that keeps the pinhole intrinsics consistent.

Convention (as engine.Cameras): pixel (u, v) has its centre at image
coordinates (u + 0.5, v + 0.5), so scaling an image by (sx, sy) scales the
continuous coordinates and hence fx, cx by sx and fy, cy by sy; cropping
shifts cx, cy by the crop offset. A window that reaches past the resized image
(a negative offset, or a resized image smaller than the output) is padded with
zeros; the intrinsics shift the same way, so the pinhole model still holds for
the image part and :func:`content_window` says where that part is.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class ResizeCrop:
    """Resize a (w, h) image to (new_w, new_h), then crop the window at (x0, y0) of size (out_w, out_h)."""

    new_w: int
    new_h: int
    x0: int
    y0: int
    out_w: int
    out_h: int
    sx: float
    sy: float


def plan_resize_crop(width: int, height: int, out_size=None, scale: float | None = None) -> ResizeCrop:
    """The resize/crop taking a (width, height) image to ``out_size`` = (H, W).

    ``scale`` None: the image is scaled uniformly until it covers (H, W), then
    cropped centred horizontally and at the bottom vertically (the sky at the top
    is what goes, as in BEVDet-style pipelines); ``out_size`` None keeps the image
    as it is. ``scale`` s (the train-time rescale, BEVDet's ``resize_lim`` draw):
    the image is scaled by s, then the same window is taken, padded with zeros where
    the scaled image does not cover it (centred horizontally, bottom-aligned); the
    output keeps ``out_size`` (or the stored (height, width)) so that a batch keeps
    one shape.
    """
    if out_size is None:
        out_h, out_w = int(height), int(width)
    else:
        out_h, out_w = (int(v) for v in out_size)
        if out_h < 1 or out_w < 1:
            raise ValueError(f"image_size must be two positive ints (H, W), got {out_size!r}")
    if scale is None:
        if out_size is None:
            return ResizeCrop(width, height, 0, 0, width, height, 1.0, 1.0)
        s = max(out_h / height, out_w / width)
        new_w, new_h = max(out_w, int(round(width * s))), max(out_h, int(round(height * s)))
    else:
        if not float(scale) > 0:
            raise ValueError(f"image scale must be > 0, got {scale!r}")
        new_w, new_h = max(1, int(round(width * float(scale)))), max(1, int(round(height * float(scale))))
    return ResizeCrop(new_w, new_h, (new_w - out_w) // 2, new_h - out_h, out_w, out_h, new_w / width, new_h / height)


def content_window(p: ResizeCrop) -> tuple[int, int, int, int]:
    """(x_start, x_end, y_start, y_end): the output pixels that hold image content (the rest is padding)."""
    return (max(0, -p.x0), min(p.out_w, p.new_w - p.x0), max(0, -p.y0), min(p.out_h, p.new_h - p.y0))


def apply_image(img: np.ndarray, p: ResizeCrop) -> np.ndarray:
    """(h, w, 3) uint8 -> (out_h, out_w, 3) uint8 (zeros where the window leaves the resized image)."""
    if (p.new_w, p.new_h) != (img.shape[1], img.shape[0]):
        shrink = p.new_w < img.shape[1]
        img = cv2.resize(img, (p.new_w, p.new_h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    x_a, x_b, y_a, y_b = content_window(p)
    if (x_a, x_b, y_a, y_b) == (0, p.out_w, 0, p.out_h):
        return img[p.y0:p.y0 + p.out_h, p.x0:p.x0 + p.out_w]
    out = np.zeros((p.out_h, p.out_w, *img.shape[2:]), img.dtype)
    out[y_a:y_b, x_a:x_b] = img[y_a + p.y0:y_b + p.y0, x_a + p.x0:x_b + p.x0]
    return out


def apply_intrinsics(k: np.ndarray, p: ResizeCrop) -> np.ndarray:
    """(3, 3) intrinsics of the source image -> intrinsics of the resized and cropped image."""
    k = np.array(k, dtype=np.float64)
    k[0] *= p.sx
    k[1] *= p.sy
    k[0, 2] -= p.x0
    k[1, 2] -= p.y0
    k[2] = [0.0, 0.0, 1.0]
    return k
