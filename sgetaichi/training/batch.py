"""Moving collated batches to a device and slicing clips into frames."""
from __future__ import annotations

import numpy as np
import torch


def to_device(batch, device: torch.device):
    """``batch`` with every tensor (nested in dicts / lists) moved to ``device``; numpy arrays become tensors."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, np.ndarray) and batch.dtype != object:
        return torch.from_numpy(batch).to(device)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


def clip_length(batch: dict) -> int:
    """T of a collated clip batch (images are (B, T, N, 3, H, W))."""
    images = batch["images"]
    if images.dim() != 6:
        raise ValueError(f"clip batch images must be (B, T, N, 3, H, W), got {tuple(images.shape)}")
    return images.shape[1]


def frame_of(batch: dict, t: int, T: int) -> dict:
    """Frame ``t`` of a clip batch: tensors (B, T, ...) -> (B, ...); per-sample lists of T items -> their t-th."""
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor) and v.dim() >= 2 and v.shape[1] == T:
            out[k] = v[:, t]
        elif isinstance(v, (list, tuple)) and v and all(isinstance(x, (list, tuple)) and len(x) == T for x in v):
            out[k] = [x[t] for x in v]
        else:
            out[k] = v
    return out


def batch_size(batch: dict) -> int:
    return int(batch["images"].shape[0])
