"""Which voxels the training losses count (``model.loss.region``).

- ``camera``: this frame's ``mask_camera`` (the voxels visible now; the earlier
  behaviour, and the evaluation's mask);
- ``observed``: the voxels some frame of the clip has seen so far: the union of the
  camera masks of the clip's frames up to this one (warm-up frames included, since
  the state saw them), each earlier frame's mask moved into this frame's ego frame.
  It rewards memory without asking the model to guess what no frame has seen;
- ``all``: every voxel (labels complete, as in the synthetic world).

The clip's earlier frames reach the losses as ``batch["clip_history"]`` (the trainer
puts it there for clip samples): ``{"mask_camera": (B, T, X, Y, Z), "ego_to_global":
(B, T, 4, 4), "is_first": (B, T)}``, frames 0..t of the clip, the last being this
frame. Without it (a lone frame) the observed region is this frame's mask.
"""
from __future__ import annotations

import torch

REGIONS = ("camera", "observed", "all")


def observed_region(masks: torch.Tensor, ego_to_global: torch.Tensor, origin, voxel_size: float,
                    is_first: torch.Tensor | None = None) -> torch.Tensor:
    """The union of T frames' masks in the last frame's ego frame.

    Args:
        masks: (B, T, X, Y, Z) bool, frame s's voxels in frame s's ego grid (the last is the current frame).
        ego_to_global: (B, T, 4, 4) each frame's ego pose.
        origin: (3,) metres, the grid's minimum corner; voxel_size: metres. A point p lies in
            voxel floor((p - origin) / voxel_size).
        is_first: optional (B, T) bool, a scene starts at that frame: frames before the last
            start up to t are left out (their scene is another one).
    Returns:
        (B, X, Y, Z) bool: voxel v of the last frame is in the region when the centre of some
        voxel of some frame s's mask, moved by ego_to_global_t^-1 ego_to_global_s, falls in v
        (centres moved out of the grid are dropped). The last frame's own mask is in it as is.
    """
    if masks.dim() != 5:
        raise ValueError(f"masks must be (B, T, X, Y, Z), got {tuple(masks.shape)}")
    b_n, t_n = masks.shape[:2]
    if tuple(ego_to_global.shape) != (b_n, t_n, 4, 4):
        raise ValueError(f"ego_to_global must be ({b_n}, {t_n}, 4, 4) beside masks {tuple(masks.shape)}, "
                         f"got {tuple(ego_to_global.shape)}")
    dev = masks.device
    shape = torch.tensor(masks.shape[2:], device=dev)
    o = torch.as_tensor(origin, dtype=torch.float64, device=dev)
    vs = float(voxel_size)
    out = masks[:, -1].bool().clone()
    poses = ego_to_global.to(device=dev, dtype=torch.float64)
    for b in range(b_n):
        first = 0
        if is_first is not None:
            starts = torch.nonzero(is_first[b].bool()).flatten()
            first = int(starts[-1]) if len(starts) else 0
        to_now = torch.linalg.inv(poses[b, -1])
        flat = out[b].view(-1)
        for s in range(first, t_n - 1):
            idx = torch.nonzero(masks[b, s].bool())                   # (P, 3) voxel indices of frame s
            if not len(idx):
                continue
            centres = o + (idx.to(torch.float64) + 0.5) * vs          # frame s ego, metres
            t = to_now @ poses[b, s]                                  # frame s ego -> frame t ego
            moved = centres @ t[:3, :3].T + t[:3, 3]
            cell = torch.floor((moved - o) / vs).long()
            inside = ((cell >= 0) & (cell < shape)).all(-1)
            cell = cell[inside]
            flat[(cell[:, 0] * shape[1] + cell[:, 1]) * shape[2] + cell[:, 2]] = True
    return out


def check_region(region) -> str:
    """``region`` if it is one of :data:`REGIONS` (the config rule and this module's argument check)."""
    if region not in REGIONS:
        raise ValueError(f"model.loss.region must be one of {REGIONS}, got {region!r}")
    return region


def loss_region(region: str, batch: dict, use_camera_mask: bool, origin, voxel_size: float):
    """(B, X, Y, Z) bool voxels the losses count, or None for every voxel (see the module docstring)."""
    check_region(region)
    if region == "all" or (region == "camera" and not use_camera_mask):
        return None
    if "mask_camera" not in batch:
        if region == "observed":
            raise KeyError("model.loss.region = observed needs batch['mask_camera']")
        return None   # as before: no camera mask, every voxel
    mask = batch["mask_camera"].bool()
    hist = batch.get("clip_history")
    if region == "camera" or hist is None or hist["mask_camera"].shape[1] <= 1:
        return mask
    return observed_region(hist["mask_camera"], hist["ego_to_global"], origin, voxel_size, hist.get("is_first"))


__all__ = ["REGIONS", "check_region", "observed_region", "loss_region"]
