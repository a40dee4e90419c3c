"""Input checks and small conversions shared by the state operations."""
from __future__ import annotations

import math
import numbers

import torch

from .._runtime import check_device, ensure_init, ti_real  # noqa: F401  (ti_real: re-exported)
from ..field import validate_tensor

BACKENDS = ("taichi", "torch")
NO_CLASS = -1  # class of a slot that has not been decoded yet
_INTS = (torch.int32, torch.int64)


def check_backend(backend: str, *tensors_and_names) -> None:
    """Raise for an unknown backend; for "taichi", check every tensor lives on the engine's device."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "taichi":
        ensure_init()
        for t, name in tensors_and_names:
            check_device(t, name)


def check_int_tensor(t, name: str, shape: tuple, device=None) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in _INTS:
        raise TypeError(f"{name} must be an int32 or int64 tensor, got {t.dtype}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if device is not None and t.device != device:
        raise ValueError(f"{name} is on {t.device} but the other inputs are on {device}")
    return t


def check_generator(generator, device: torch.device) -> torch.Generator:
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
    if generator.device.type != device.type:
        raise ValueError(f"generator is on {generator.device} but the inputs are on {device}; "
                         f"use torch.Generator(device='{device.type}')")
    return generator


def check_real(value, name: str, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False) -> float:
    """A finite Python float in [lo, hi] (or (lo, hi] with ``lo_open``)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    if hi is not None and v > hi:
        raise ValueError(f"{name} must be <= {hi}, got {value!r}")
    return v


def check_count(value, name: str) -> int:
    """A non-negative Python int (bools and floats are refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be a non-negative int, got {value!r}")
    if int(value) < 0:
        raise ValueError(f"{name} must be a non-negative int, got {value!r}")
    return int(value)


def region_bounds(region, dtype: torch.dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """(lo (3,), hi (3,)) of an axis-aligned box given as None (everything), a VoxelGrid,
    six numbers ``[x0, y0, z0, x1, y1, z1]`` metres, or a (2, 3) tensor ``[lo, hi]``.

    A point p is inside when lo <= p < hi on every axis.
    """
    from ..grid import VoxelGrid

    if region is None:
        lo, hi = [-math.inf] * 3, [math.inf] * 3
    elif isinstance(region, VoxelGrid):
        lo, hi = list(region.origin), list(region.upper)
    else:
        vals = torch.as_tensor(region, dtype=torch.float64).flatten().tolist() \
            if not isinstance(region, torch.Tensor) else region.detach().double().flatten().tolist()
        if len(vals) != 6:
            raise ValueError("region must be None, a VoxelGrid, six numbers [x0, y0, z0, x1, y1, z1] "
                             f"or a (2, 3) tensor, got {len(vals)} values")
        lo, hi = vals[:3], vals[3:]
    if any(math.isnan(v) for v in lo + hi) or any(a >= b for a, b in zip(lo, hi)):
        raise ValueError(f"region must have lo < hi on every axis, got lo={lo}, hi={hi}")
    return (torch.tensor(lo, dtype=dtype, device=device), torch.tensor(hi, dtype=dtype, device=device))


def pruning_region(grid, margin_xy: float = 1.0, margin_z: float = 1.0) -> torch.Tensor:
    """The pruning box V_p: a grid's extent grown by ``margin_xy`` metres in x and y and by
    ``margin_z`` metres below and above.

    ``grid`` is a :class:`engine.VoxelGrid` or its range as six numbers
    ``[x0, y0, z0, x1, y1, z1]`` metres. Returns a float64 (2, 3) tensor ``[lo, hi]`` (what the
    ``region`` arguments take). For the Occ3D grid [-40, -40, -1, 40, 40, 5.4] with the default
    margins this is the paper's V_p = [-41, -41, -2, 41, 41, 6.4]. Slots whose centre leaves it
    are pruned; the margin keeps Gaussians that straddle the grid's border, whose splat still
    reaches voxels inside.
    """
    from ..grid import VoxelGrid

    margin_xy, margin_z = check_real(margin_xy, "margin_xy", lo=0.0), check_real(margin_z, "margin_z", lo=0.0)
    if isinstance(grid, VoxelGrid):
        lo, hi = list(grid.origin), list(grid.upper)
    else:
        try:
            vals = [float(v) for v in (grid.flatten().tolist() if isinstance(grid, torch.Tensor) else grid)]
        except (TypeError, ValueError):
            raise TypeError(f"grid must be a VoxelGrid or six numbers [x0, y0, z0, x1, y1, z1], got {grid!r}") from None
        if len(vals) != 6 or not all(math.isfinite(v) for v in vals) or any(a >= b for a, b in zip(vals[:3], vals[3:])):
            raise ValueError(f"grid must be a VoxelGrid or six finite numbers [x0, y0, z0, x1, y1, z1] with lo < hi, "
                             f"got {grid!r}")
        lo, hi = vals[:3], vals[3:]
    grow = [margin_xy, margin_xy, margin_z]
    return torch.tensor([[a - m for a, m in zip(lo, grow)], [b + m for b, m in zip(hi, grow)]], dtype=torch.float64)


def dynamic_class_tensor(dynamic_classes, device) -> torch.Tensor:
    """The caller's dynamic class ids as an int64 tensor (D,)."""
    if isinstance(dynamic_classes, torch.Tensor):
        if dynamic_classes.is_floating_point() or dynamic_classes.dim() > 1:
            raise TypeError("dynamic_classes must be a 1-D integer tensor or a sequence of ints")
        return dynamic_classes.to(device=device, dtype=torch.int64).flatten()
    try:
        ids = [int(c) for c in dynamic_classes]
    except (TypeError, ValueError):
        raise TypeError(f"dynamic_classes must be a sequence of ints, got {dynamic_classes!r}") from None
    if any(float(c) != int(c) for c in dynamic_classes):
        raise TypeError(f"dynamic_classes must hold ints, got {dynamic_classes!r}")
    return torch.tensor(ids, dtype=torch.int64, device=device)


def camera_arrays(cameras, dtype: torch.dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Contiguous intrinsics (N, 3, 3) and world_to_cam (N, 4, 4) in ``dtype`` on ``device``."""
    from ..cameras import Cameras

    if not isinstance(cameras, Cameras):
        raise TypeError(f"cameras must be an engine.Cameras, got {type(cameras).__name__}")
    if cameras.device != device:
        raise ValueError(f"cameras are on {cameras.device} but the points are on {device}")
    return (cameras.intrinsics.to(dtype).contiguous(), cameras.world_to_cam.to(dtype).contiguous())


__all__ = ["validate_tensor", "check_backend", "ti_real", "check_int_tensor", "check_generator",
           "check_real", "check_count", "region_bounds", "pruning_region", "dynamic_class_tensor", "camera_arrays"]
