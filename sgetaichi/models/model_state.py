"""The typed state a model carries from one frame to the next (for B sequences at once).

:class:`ModelState` holds the decoder's tracked instance queries and the tracker's
identities, and the Gaussian encoder's own state (``None`` for the per-frame encoder,
a :class:`~sgetaichi.models.encoders.StreamState` for SGE). Every part follows
one protocol:

- ``detach()``: the same state without autograd history (frames of a clip are
  back-propagated one at a time);
- ``reset(mask)``: fresh state for the sequences where ``mask`` (B,) is True (a scene
  starts there), the others untouched.

The state is immutable: methods return a new one. One frame advances it in three steps,
each a method here and written nowhere else:

1. :meth:`ModelState.reset` where a scene starts (the model's forward and warm-up);
2. :meth:`ModelState.after_forward`: the encoder's carried state and the box head's boxes
   (the forward; the warm-up frames set the encoder's alone);
3. :meth:`ModelState.carry_over`: which instance slots carry their query into the next
   frame, the one rule for both paths: a slot carries when it holds an object, in
   training the ground-truth object it was matched to (the criterion), at inference a
   live track (the post-processor).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import torch

from .tracker import Tracks, init_tracks, reset_tracks


def detach_tree(value):
    """``value`` with every tensor detached: tensors, dicts, lists, tuples and objects with ``detach()``."""
    if isinstance(value, torch.Tensor):
        return value.detach()
    if isinstance(value, dict):
        return {k: detach_tree(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(detach_tree(v) for v in value)
    if hasattr(value, "detach"):
        return value.detach()
    return value


@dataclasses.dataclass(frozen=True)
class ModelState:
    """Per-sequence state of :class:`~sgetaichi.models.OccupancyModel` for B sequences.

    Attributes:
        queries: (B, Q, D) the decoder's instance-query outputs of the last frame.
        carry: bool (B, Q): which slots carry their query into the next frame
            (training: matched to a ground-truth object; inference: holding a live track).
        slot_gt: int64 (B, Q): the ground-truth instance id a slot was matched to (-1 none);
            training keeps a matched object on its slot.
        tracks: the tracker's :class:`~.tracker.Tracks` (track ids per slot, missed frames, next id).
        encoder: the Gaussian encoder's state, or None (per-frame encoder, or nothing seen yet).
        boxes: (B, Q, 10) the box head's last boxes (None without a box head): where tracked
            slots start their next frame; read only for carried slots.
        gt_centres: training only, the centres of the objects the slots were matched to (for
            velocity targets); read only for slots with a ``slot_gt``.
    """

    queries: torch.Tensor
    carry: torch.Tensor
    slot_gt: torch.Tensor
    tracks: Tracks
    encoder: Any = None
    boxes: torch.Tensor | None = None
    gt_centres: Any = None

    @classmethod
    def fresh(cls, batch: int, num_queries: int, dim: int, device) -> "ModelState":
        """The state before the first frame of B sequences."""
        return cls(queries=torch.zeros(batch, num_queries, dim, device=device),
                   carry=torch.zeros(batch, num_queries, dtype=torch.bool, device=device),
                   slot_gt=torch.full((batch, num_queries), -1, dtype=torch.long, device=device),
                   tracks=init_tracks(batch, num_queries, device), encoder=None)

    @property
    def batch(self) -> int:
        return self.carry.shape[0]

    def replace(self, **changes) -> "ModelState":
        return dataclasses.replace(self, **changes)

    def after_forward(self, encoder, boxes: torch.Tensor | None = None) -> "ModelState":
        """The state after this frame's forward: the encoder's state to carry (None: nothing)
        and, with the box head, the last layer's boxes (B, Q_i, 10), kept detached (None: unchanged)."""
        return dataclasses.replace(self, encoder=encoder, boxes=self.boxes if boxes is None else boxes.detach())

    def carry_over(self, queries: torch.Tensor, *, slot_gt: torch.Tensor | None = None, gt_centres=None,
                   tracks: Tracks | None = None) -> "ModelState":
        """The state after this frame's instance slots were matched (training) or tracked (inference).

        ``queries``: (B, Q_i, D) this frame's instance-query outputs. Exactly one of ``slot_gt``
        ((B, Q_i) matched ground-truth id, -1 none; with ``gt_centres`` (B, Q_i, 3) or None: the
        matched objects' centres, kept from the last frame where None) and ``tracks`` (the
        tracker's :class:`~.tracker.Tracks`). A slot carries its query into the next frame
        when it holds an object: ``slot_gt >= 0``, or a track id > 0.
        """
        if (slot_gt is None) == (tracks is None):
            raise ValueError("carry_over takes either slot_gt (training) or tracks (inference)")
        if slot_gt is not None:
            return dataclasses.replace(self, queries=queries, slot_gt=slot_gt, carry=slot_gt >= 0,
                                       gt_centres=self.gt_centres if gt_centres is None else gt_centres)
        return dataclasses.replace(self, queries=queries, tracks=tracks, carry=tracks.track_ids > 0)

    def detach(self) -> "ModelState":
        # the tracks are int64 ids and counts: nothing to detach
        return dataclasses.replace(self, queries=self.queries.detach(),
                                   encoder=None if self.encoder is None else self.encoder.detach(),
                                   boxes=detach_tree(self.boxes), gt_centres=detach_tree(self.gt_centres))

    def reset(self, mask: torch.Tensor) -> "ModelState":
        """Fresh state where ``mask`` (B,) bool is True."""
        if tuple(mask.shape) != (self.batch,):
            raise ValueError(f"reset mask must have shape ({self.batch},), got {tuple(mask.shape)}")
        r = mask.to(device=self.carry.device, dtype=torch.bool)
        if not bool(r.any()):
            return self
        encoder = None if self.encoder is None else self.encoder.reset(r)
        # boxes and gt_centres are read only through carry / slot_gt, which the reset clears
        return dataclasses.replace(self, carry=self.carry & ~r[:, None],
                                   slot_gt=torch.where(r[:, None], -1, self.slot_gt),
                                   tracks=reset_tracks(self.tracks, r), encoder=encoder)
