"""Inference's post-processing of one frame: panoptic fusion, then one step of the tracker.

:class:`PostProcessor` is what ``model.predict(outputs, state)`` hands a frame to.
Panoptic fusion (:mod:`.panoptic`) turns the decoder's masks, or with
``model.panoptic.semantics: voxel_head`` the per-voxel head's classes, into per-voxel
classes and the instance slot owning each thing voxel; the tracker (:mod:`.tracker`)
gives each detecting slot its track id; the slots that hold a track carry their query
into the next frame (:meth:`ModelState.carry_over`, the one carry rule, fed by the
matching in training).
"""
from __future__ import annotations

import torch

from .model_state import ModelState
from .outputs import ModelOutputs
from .panoptic import panoptic_fusion, voxel_head_fusion
from .tracker import slots_to_instances, step_tracks


class PostProcessor:
    """Panoptic fusion + tracker (see the module docstring); a plain object, so it adds no state-dict keys.

    ``cfg`` is the model's config, read at every call (its ``panoptic`` and ``tracker``
    sections); ``labels`` the :class:`~.labels.LabelSpace`; ``num_instance`` Q_i.
    """

    def __init__(self, cfg: dict, labels, num_instance: int):
        self.cfg, self.labels, self.num_instance = cfg, labels, int(num_instance)

    @torch.no_grad()
    def __call__(self, outputs: ModelOutputs, state: ModelState) -> tuple[dict, ModelState]:
        """({"semantics": (B, X, Y, Z) class ids, "instances": (B, X, Y, Z) track ids (0 = stuff / free)},
        the state with this frame's tracks)."""
        pc, dec = self.cfg["panoptic"], outputs.decoder
        if pc["semantics"] == "voxel_head":
            sem, slot, detected, scores = voxel_head_fusion(
                outputs.voxel_sem_logits, dec.class_logits[-1], dec.mask_embed[-1], dec.mask_feats, self.labels,
                self.num_instance, pc)
        else:
            sem, slot, detected, scores = panoptic_fusion(dec.class_logits[-1], dec.mask_embed[-1], dec.mask_feats,
                                                          self.labels, self.num_instance, pc)
        tracks, shown = step_tracks(state.tracks, torch.where(detected, scores, 0.0), self.cfg["tracker"])
        pred = {"semantics": sem, "instances": slots_to_instances(slot, shown)}
        return pred, state.carry_over(dec.query_out, tracks=tracks)


__all__ = ["PostProcessor"]
