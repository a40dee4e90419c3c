"""MOTR-style tracking over instance-query slots.

A slot that detects an object keeps that object's track id (and carries its query
into the next frame); a free slot that detects something starts a new track; a
track ends after more than ``max_missed`` consecutive frames without detection.
Track ids count from 1 per sequence, grow monotonically and are never reused
within a scene.

Three score thresholds shape a track's life (LaGS: 0.4 / 0.4 / 0.2, max age 7):

- ``new_score``: a free slot whose score exceeds it starts a track;
- ``record_score``: a live track whose score exceeds it counts as seen this frame
  (its miss count resets); otherwise the miss count grows;
- ``output_score``: a live track is written to the output (its voxels get its id)
  only where its score exceeds it; a kept but unseen track stays alive silently.

A slot's score is its class score where it owns at least one thing voxel after
panoptic fusion and 0 elsewhere. With all three thresholds at 0 the life cycle is
the plain "detected or not" one (every detection starts, refreshes and shows a track).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Tracks:
    """The tracker's state for B sequences of S slots (int64 tensors).

    track_ids: (B, S) the track each slot holds (0 = none); missed: (B, S) consecutive frames
    the slot's live track went unseen; next_id: (B,) the id the sequence's next track gets.
    """

    track_ids: torch.Tensor
    missed: torch.Tensor
    next_id: torch.Tensor


def init_tracks(batch: int, slots: int, device=None) -> Tracks:
    """Fresh tracking state: no track on any slot, ids counting from 1."""
    return Tracks(torch.zeros(batch, slots, dtype=torch.long, device=device),
                  torch.zeros(batch, slots, dtype=torch.long, device=device),
                  torch.ones(batch, dtype=torch.long, device=device))


def reset_tracks(tracks: Tracks, reset: torch.Tensor) -> Tracks:
    """Fresh state for the sequences where ``reset`` (B,) is True."""
    r = reset.to(tracks.track_ids.device)
    return Tracks(torch.where(r[:, None], 0, tracks.track_ids), torch.where(r[:, None], 0, tracks.missed),
                  torch.where(r, 1, tracks.next_id))


def _as_scores(scores: torch.Tensor) -> torch.Tensor:
    return scores.float() if scores.dtype == torch.bool else scores


def update_tracks(tracks: Tracks, scores: torch.Tensor, max_missed: int, new_score: float = 0.0,
                  record_score: float = 0.0) -> Tracks:
    """Advance one frame given each slot's detection score.

    Args:
        scores: (B, S) float scores (0 = no detection) or bool "detected" (True = 1).
        max_missed: a track survives up to this many consecutive unseen frames.
        new_score / record_score: see the module docstring.
    Returns:
        the new state; ``track_ids`` of live slots are their identities this frame.
    """
    s = _as_scores(scores)
    ids, missed, next_id = tracks.track_ids, tracks.missed, tracks.next_id
    active = ids > 0
    new = (s > new_score) & ~active
    order = torch.cumsum(new.long(), dim=1)  # new tracks numbered in slot order
    ids = torch.where(new, next_id[:, None] + order - 1, ids)
    next_id = next_id + new.sum(dim=1)
    seen = new | (s > record_score)
    missed = torch.where(seen, 0, missed + (ids > 0).long())
    ended = (ids > 0) & (missed > max_missed)
    ids = torch.where(ended, 0, ids)
    missed = torch.where(ended, 0, missed)
    return Tracks(ids, missed, next_id)


def output_ids(tracks: Tracks, scores: torch.Tensor, output_score: float = 0.0) -> torch.Tensor:
    """(B, S) track ids to write out this frame: live tracks scoring above ``output_score``, else 0."""
    ids = tracks.track_ids
    return torch.where(_as_scores(scores) > output_score, ids, torch.zeros_like(ids))


def step_tracks(tracks: Tracks, scores: torch.Tensor, cfg: dict) -> tuple[Tracks, torch.Tensor]:
    """One frame of the tracker with the ``model.tracker`` config: (new state, (B, S) output ids)."""
    new = update_tracks(tracks, scores, int(cfg["max_missed"]), float(cfg.get("new_score", 0.0)),
                        float(cfg.get("record_score", 0.0)))
    return new, output_ids(new, scores, float(cfg.get("output_score", 0.0)))


def slots_to_instances(slot: torch.Tensor, track_ids: torch.Tensor) -> torch.Tensor:
    """Per-voxel track ids (B, X, Y, Z) from per-voxel slots (-1 = none) and slot track ids (B, S)."""
    b = slot.shape[0]
    flat = slot.reshape(b, -1)
    ids = track_ids.gather(1, flat.clamp_min(0))
    return torch.where(flat >= 0, ids, 0).reshape(slot.shape)
