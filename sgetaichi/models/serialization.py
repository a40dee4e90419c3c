"""Space-filling-curve serialisation of 3D points: Hilbert and Morton (Z-order) codes.

Codes are int64 over a cube of side 2**depth (depth <= 20). Sorting points by
their code gives the serialised order the point transformer windows over.
"""
from __future__ import annotations

import torch

CURVES = ("hilbert", "morton")


def _check(coords: torch.Tensor, depth: int):
    if coords.dtype not in (torch.int32, torch.int64) or coords.shape[-1] != 3:
        raise ValueError(f"coords must be integer (..., 3), got {coords.dtype} {tuple(coords.shape)}")
    if not 1 <= depth <= 20:
        raise ValueError(f"depth must be in [1, 20], got {depth}")


def _interleave(x, y, z, depth: int) -> torch.Tensor:
    """Bits of (x, y, z) interleaved, x most significant within each triple."""
    code = torch.zeros_like(x)
    for b in range(depth - 1, -1, -1):
        code = (code << 3) | (((x >> b) & 1) << 2) | (((y >> b) & 1) << 1) | ((z >> b) & 1)
    return code


def morton_encode(coords: torch.Tensor, depth: int = 8) -> torch.Tensor:
    """Morton codes (...,) of integer coordinates (..., 3) in [0, 2**depth)."""
    _check(coords, depth)
    c = coords.long()
    return _interleave(c[..., 0], c[..., 1], c[..., 2], depth)


def hilbert_encode(coords: torch.Tensor, depth: int = 8) -> torch.Tensor:
    """Hilbert codes (...,) of integer coordinates (..., 3) in [0, 2**depth).

    Skilling's axes-to-transpose transform (AIP Conf. Proc. 707, 2004), vectorised:
    undo the excess work of the inverse, Gray-encode, then interleave the bits.
    Consecutive codes are face neighbours on the grid.
    """
    _check(coords, depth)
    x = [coords[..., i].long().clone() for i in range(3)]
    q = 1 << (depth - 1)
    while q > 1:
        p = q - 1
        for i in range(3):
            hit = (x[i] & q) != 0
            t = (x[0] ^ x[i]) & p
            if i == 0:
                x[0] = torch.where(hit, x[0] ^ p, x[0])
            else:
                x0_new = torch.where(hit, x[0] ^ p, x[0] ^ t)
                x[i] = torch.where(hit, x[i], x[i] ^ t)
                x[0] = x0_new
        q >>= 1
    for i in range(1, 3):
        x[i] = x[i] ^ x[i - 1]
    t = torch.zeros_like(x[0])
    q = 1 << (depth - 1)
    while q > 1:
        t = torch.where((x[2] & q) != 0, t ^ (q - 1), t)
        q >>= 1
    x = [xi ^ t for xi in x]
    return _interleave(x[0], x[1], x[2], depth)


def encode(coords: torch.Tensor, curve: str = "hilbert", depth: int = 8) -> torch.Tensor:
    if curve == "hilbert":
        return hilbert_encode(coords, depth)
    if curve == "morton":
        return morton_encode(coords, depth)
    raise ValueError(f"curve must be one of {CURVES}, got {curve!r}")


def serialize(points01: torch.Tensor, curve: str = "hilbert", depth: int = 8) -> torch.Tensor:
    """The serialised order of points (B, K, 3) with coordinates in [0, 1]: (B, K) argsort indices."""
    q = (points01.detach().clamp(0, 1) * (1 << depth)).long().clamp_max((1 << depth) - 1)
    return encode(q, curve, depth).argsort(dim=-1)
