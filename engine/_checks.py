"""Argument checks shared by the engine's modules: errors that name the bad argument.

It imports nothing of the engine, so that any module (cameras, the field, the ops, the
state) can use it without tying itself to another.
"""
from __future__ import annotations

import torch

_FLOATS = (torch.float32, torch.float64)


def validate_tensor(t, name: str, shape: tuple, dtype=None, device=None, finite: bool = True) -> torch.Tensor:
    """Check one input tensor; raise an error that names ``name``.

    ``shape`` holds ints or None (any size) per dimension. Returns ``t``.
    """
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if t.dtype not in _FLOATS:
        raise TypeError(f"{name} must be float32 or float64, got {t.dtype}")
    if dtype is not None and t.dtype != dtype:
        raise TypeError(f"{name} has dtype {t.dtype} but the other inputs are {dtype}")
    if device is not None and t.device != device:
        raise ValueError(f"{name} is on {t.device} but the other inputs are on {device}")
    if finite and t.numel() and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    return t


def check_choice(value, choices: tuple, name: str, who: str = "") -> str:
    """``value`` if it is one of ``choices``; else a ValueError naming ``name`` (after ``who: ``)."""
    if not isinstance(value, str) or value not in choices:
        prefix = f"{who}: " if who else ""
        raise ValueError(f"{prefix}{name} must be one of {choices}, got {value!r}")
    return value
