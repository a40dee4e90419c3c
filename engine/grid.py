"""Axis-aligned dense voxel grids indexed [x, y, z]."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch


def _three(values, name: str, kind) -> tuple:
    """``values`` as a 3-tuple of ``kind`` (float or int); errors name the argument.

    Ints must be integral: a shape of 2.7 is refused rather than truncated to 2."""
    try:
        items = list(values)
    except TypeError:
        raise TypeError(f"VoxelGrid: {name} must be a sequence of 3 numbers, got {values!r}") from None
    if len(items) != 3:
        raise ValueError(f"VoxelGrid: {name} must have 3 values, got {values!r}")
    try:
        out = tuple(float(v) for v in items)
    except (TypeError, ValueError):
        raise TypeError(f"VoxelGrid: {name} must be a sequence of 3 numbers, got {values!r}") from None
    if kind is int:
        if not all(math.isfinite(v) and v == int(v) for v in out):
            raise ValueError(f"VoxelGrid: {name} must be 3 positive ints, got {values!r}")
        out = tuple(int(v) for v in out)
    return out


@dataclass(frozen=True)
class VoxelGrid:
    """A dense grid of ``shape`` voxels, each ``voxel_size`` metres on a side.

    ``origin`` is the grid's minimum corner in metres; voxel (i, j, k) has its
    centre at ``origin + (index + 0.5) * voxel_size``.
    """

    origin: tuple[float, float, float]
    voxel_size: float
    shape: tuple[int, int, int]

    def __post_init__(self):
        origin = _three(self.origin, "origin", float)
        if not all(math.isfinite(v) for v in origin):
            raise ValueError(f"VoxelGrid: origin must be finite, got {self.origin!r}")
        shape = _three(self.shape, "shape", int)
        if min(shape) < 1:
            raise ValueError(f"VoxelGrid: shape must be 3 positive ints, got {self.shape!r}")
        try:
            voxel_size = float(self.voxel_size)
        except (TypeError, ValueError):
            raise TypeError(f"VoxelGrid: voxel_size must be a number, got {self.voxel_size!r}") from None
        if not (math.isfinite(voxel_size) and voxel_size > 0):
            raise ValueError(f"VoxelGrid: voxel_size must be finite and positive, got {self.voxel_size!r}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "voxel_size", voxel_size)

    @classmethod
    def occ3d(cls) -> "VoxelGrid":
        """The Occ3D-nuScenes grid: [-40, -40, -1] to [40, 40, 5.4] m at 0.4 m, 200 x 200 x 16."""
        return cls(origin=(-40.0, -40.0, -1.0), voxel_size=0.4, shape=(200, 200, 16))

    @classmethod
    def from_range(cls, pc_range, voxel_size: float) -> "VoxelGrid":
        """Grid covering ``pc_range = [x0, y0, z0, x1, y1, z1]`` metres."""
        lo, hi = pc_range[:3], pc_range[3:]
        shape = tuple(int(round((h - l) / voxel_size)) for l, h in zip(lo, hi))
        return cls(origin=tuple(lo), voxel_size=voxel_size, shape=shape)

    @property
    def num_voxels(self) -> int:
        x, y, z = self.shape
        return x * y * z

    @property
    def upper(self) -> tuple[float, float, float]:
        """The maximum corner in metres."""
        return tuple(o + n * self.voxel_size for o, n in zip(self.origin, self.shape))

    def centers(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """Voxel centres, (X, Y, Z, 3) metres."""
        axes = [
            o + (torch.arange(n, dtype=torch.float64, device=device) + 0.5) * self.voxel_size
            for o, n in zip(self.origin, self.shape)
        ]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).to(dtype)

    def world_to_index(self, points: torch.Tensor) -> torch.Tensor:
        """Integer voxel indices (..., 3) of points (..., 3) metres; may lie outside the grid."""
        origin = torch.tensor(self.origin, dtype=points.dtype, device=points.device)
        return torch.floor((points - origin) / self.voxel_size).long()

    def index_to_world(self, index: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
        """Centres (..., 3) metres of integer voxel indices (..., 3)."""
        origin = torch.tensor(self.origin, dtype=dtype, device=index.device)
        return origin + (index.to(dtype) + 0.5) * self.voxel_size

    def contains_index(self, index: torch.Tensor) -> torch.Tensor:
        """Bool (...,): whether integer indices (..., 3) lie inside the grid."""
        shape = torch.tensor(self.shape, device=index.device)
        return ((index >= 0) & (index < shape)).all(dim=-1)

    def flat_index(self, index: torch.Tensor) -> torch.Tensor:
        """Row-major flat indices (...,) of integer indices (..., 3) inside the grid."""
        _, y, z = self.shape
        return (index[..., 0] * y + index[..., 1]) * z + index[..., 2]

    def unflat_index(self, flat: torch.Tensor) -> torch.Tensor:
        """Integer indices int64 (..., 3) [x, y, z] of row-major flat indices (...,): the inverse of
        :meth:`flat_index`.

        Raises TypeError for a non-integer tensor and ValueError for an index outside
        ``[0, num_voxels)`` (a wrapped index would silently name another voxel).
        """
        if not isinstance(flat, torch.Tensor):
            raise TypeError(f"flat must be a torch.Tensor, got {type(flat).__name__}")
        if flat.is_floating_point() or flat.is_complex() or flat.dtype == torch.bool:
            raise TypeError(f"flat must be an integer tensor, got {flat.dtype}")
        flat = flat.long()
        if flat.numel() and bool(((flat < 0) | (flat >= self.num_voxels)).any()):
            raise ValueError(f"flat indices must lie in [0, {self.num_voxels}) for grid shape {self.shape}, "
                             f"got values in [{int(flat.min())}, {int(flat.max())}]")
        _, y, z = self.shape
        return torch.stack([flat // (y * z), (flat // z) % y, flat % z], dim=-1)
