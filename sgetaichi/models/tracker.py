"""MOTR-style tracking over instance-query slots.

A slot that detects an object keeps that object's track id (and carries its query
into the next frame); a free slot that detects something starts a new track; a
track ends after more than ``max_missed`` consecutive frames without detection.
Track ids count from 1 per sequence and are stable over a scene.
"""
from __future__ import annotations

import torch


def init_tracks(batch: int, slots: int, device=None) -> dict:
    """Fresh tracking state: ``track_ids`` (B, S) (0 = no track), ``missed`` (B, S), ``next_id`` (B,)."""
    return {"track_ids": torch.zeros(batch, slots, dtype=torch.long, device=device),
            "missed": torch.zeros(batch, slots, dtype=torch.long, device=device),
            "next_id": torch.ones(batch, dtype=torch.long, device=device)}


def reset_tracks(tracks: dict, reset: torch.Tensor) -> dict:
    """Fresh state for the sequences where ``reset`` (B,) is True."""
    r = reset.to(tracks["track_ids"].device)
    return {"track_ids": torch.where(r[:, None], 0, tracks["track_ids"]),
            "missed": torch.where(r[:, None], 0, tracks["missed"]),
            "next_id": torch.where(r, 1, tracks["next_id"])}


def update_tracks(tracks: dict, detected: torch.Tensor, max_missed: int) -> dict:
    """Advance one frame given which slots detected an object, (B, S) bool.

    Returns the new state; ``track_ids`` of detected slots are their identities this frame.
    """
    ids, missed, next_id = tracks["track_ids"], tracks["missed"], tracks["next_id"]
    active = ids > 0
    new = detected & ~active
    order = torch.cumsum(new.long(), dim=1)  # new tracks numbered in slot order
    ids = torch.where(new, next_id[:, None] + order - 1, ids)
    next_id = next_id + new.sum(dim=1)
    missed = torch.where(detected, 0, missed + (ids > 0).long())
    ended = (ids > 0) & (missed > max_missed)
    ids = torch.where(ended, 0, ids)
    missed = torch.where(ended, 0, missed)
    return {"track_ids": ids, "missed": missed, "next_id": next_id}


def slots_to_instances(slot: torch.Tensor, track_ids: torch.Tensor) -> torch.Tensor:
    """Per-voxel track ids (B, X, Y, Z) from per-voxel slots (-1 = none) and slot track ids (B, S)."""
    b = slot.shape[0]
    flat = slot.reshape(b, -1)
    ids = track_ids.gather(1, flat.clamp_min(0))
    return torch.where(flat >= 0, ids, 0).reshape(slot.shape)
