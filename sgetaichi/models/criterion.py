"""The training criterion of one frame: the matching, every loss, and which queries carry over.

:class:`Criterion` is what ``model.losses(outputs, batch, state)`` hands a frame to, kept
apart from the model as DETR / Mask2Former keep theirs, so that the forward stays a
pipeline. For B samples it computes

- the voxels the losses count (``model.loss.region``, :mod:`.loss_region`);
- the decoder's set losses: points sampled per sample, segments from the labels,
  Hungarian matching, class / mask / Dice (/ box) losses (:mod:`.set_losses`);
- the dense losses: the splatted Gaussians' semantics, the optional per-voxel and 2D
  class heads, the lifting's depth;
- the encoder's own losses (SGE: depth splatting, FoV, consistency, accuracy);

and returns the state with this frame's matching: each matched thing keeps its slot,
and :meth:`ModelState.carry_over` (the one carry rule, fed by the tracks at inference)
decides from it which slots carry their query into the next frame.
"""
from __future__ import annotations

import torch

from .image_semantics import image_semantic_loss, pixel_class_targets, thing_cell_weight
from .lifting import depth_loss
from .loss_region import loss_region
from .losses import gaussian_semantic_loss, voxel_semantic_loss
from .matching import batch_box_targets, build_segments, sample_points
from .model_state import ModelState
from .outputs import ModelOutputs
from .set_losses import assigned_slots, decoder_losses

#: the encoder's own losses; each weighted by ``model.loss.<name>_weight``
ENCODER_LOSSES = ("depth_splat", "fov", "consistency", "accuracy")


class Criterion:
    """The losses of one frame (see the module docstring); a plain object, so it adds no state-dict keys.

    ``cfg`` is the model's config, read at every call (the same dict as ``model.cfg``);
    ``labels`` the :class:`~.labels.LabelSpace`, ``grid`` the voxel grid, ``stride`` the
    neck's (the depth loss's cells).
    """

    def __init__(self, cfg: dict, labels, grid, stride: int):
        self.cfg, self.labels, self.grid, self.stride = cfg, labels, grid, stride
        self.num_instance = int(cfg["decoder"]["instance_queries"])

    def __call__(self, outputs: ModelOutputs, batch: dict, state: ModelState, generator: torch.Generator,
                 encoder) -> tuple[dict, ModelState]:
        """({name: weighted scalar}, "loss" their sum; the state with this frame's matching).

        ``generator``: the CPU generator of this call's point sampling; ``encoder``: the
        model's Gaussian encoder (its ``losses`` reads ``outputs.encoder_aux``).
        """
        valid = self.region(batch)
        out, slot_gt, centres = self.set_losses(outputs, batch, state, valid, generator)
        sem_index = self.labels.to_index(batch["semantics"])
        out.update(self.dense_losses(outputs, batch, sem_index, valid))
        out.update(self.encoder_losses(outputs, batch, sem_index, valid, encoder))
        out["loss"] = sum(out.values())
        return out, state.carry_over(outputs.decoder.query_out, slot_gt=slot_gt, gt_centres=centres)

    def region(self, batch: dict):
        """(B, X, Y, Z) bool: the voxels this frame's losses count (``model.loss.region``), or None: all.

        "observed" reads ``batch["clip_history"]``, the clip so far.
        """
        lc = self.cfg["loss"]
        return loss_region(lc["region"], batch, lc["use_camera_mask"], self.grid.origin, self.grid.voxel_size)

    def set_losses(self, outputs: ModelOutputs, batch: dict, state: ModelState, valid, generator):
        """The decoder's weighted set losses and the matching: (losses, slot_gt (B, Q_i), gt_centres).

        ``slot_gt``: the ground-truth instance id each instance slot was matched to (-1 none);
        ``gt_centres``: (B, Q_i, 3) the matched objects' centres with the box head, else None.
        """
        lc = self.cfg["loss"]
        sem, inst = batch["semantics"], batch["instances"]
        pts, seg_pts, segments = [], [], []
        for i in range(sem.shape[0]):
            v = None if valid is None else valid[i]
            segs = build_segments(sem[i], inst[i], self.labels, v)
            p = sample_points(sem[i], self.labels, v, lc["num_points"], generator, lc["occupied_point_fraction"],
                              segs, lc["balanced_point_fraction"]).to(sem.device)
            pts.append(p)
            seg_pts.append(segs.masks[:, p])
            segments.append(segs)
        box_t = box_w = None
        if outputs.decoder.boxes is not None:  # box head: targets from the instance voxels (velocity: carried slots)
            box_t, box_w = batch_box_targets(segments, inst, self.grid, state.slot_gt, state.gt_centres,
                                             batch.get("ego_motion"))
        out, assign = decoder_losses(outputs.decoder, segments, torch.stack(pts), seg_pts, state.slot_gt,
                                     self.num_instance, lc, box_t, box_w)
        slot_gt, centres = assigned_slots(assign, segments, state.slot_gt,
                                          None if box_t is None else [t[:, :3] for t in box_t])
        return out, slot_gt, centres

    def dense_losses(self, outputs: ModelOutputs, batch: dict, sem_index, valid) -> dict:
        """The weighted per-voxel and per-pixel losses: Gaussian semantics, the optional heads, depth.

        ``sem_index``: (B, X, Y, Z) model class indices; ``valid``: :meth:`region`.
        """
        lc, out = self.cfg["loss"], {}
        cw = None
        if lc["thing_weight"] != 1.0:  # thing voxels weighted up in the dense losses
            cw = torch.where(self.labels.index_is_thing, float(lc["thing_weight"]), 1.0)
        out["loss_gauss_sem"] = lc["gaussian_semantic_weight"] * gaussian_semantic_loss(
            outputs.gauss_class_probs, outputs.gauss_occupancy, sem_index, valid, lc["free_weight"], cw)
        if outputs.voxel_sem_logits is not None:
            out["loss_voxel_sem"] = lc["voxel_semantic_weight"] * voxel_semantic_loss(
                outputs.voxel_sem_logits, sem_index, valid, lc["free_weight"], cw)
        targets = None
        if outputs.image_sem_logits is not None or lc["depth_thing_weight"] != 1.0:
            if "lidar_depth" not in batch:
                raise KeyError("model.loss.image_semantic_weight > 0 and depth_thing_weight != 1 need "
                               "batch['lidar_depth'] (LiDAR returns looked up in the voxel labels)")
            targets = pixel_class_targets(batch["lidar_depth"], sem_index, batch["intrinsics"], batch["cam_to_ego"],
                                          self.grid, self.labels.num_nonfree, self.stride)
        if outputs.image_sem_logits is not None:
            out["loss_image_sem"] = lc["image_semantic_weight"] * image_semantic_loss(
                outputs.image_sem_logits, targets, cw)
        if "lidar_depth" in batch and lc["depth_weight"] > 0:
            cell_w = None
            if lc["depth_thing_weight"] != 1.0:  # cells whose return lies on an object weighted up
                cell_w = thing_cell_weight(targets, self.labels.index_is_thing, lc["depth_thing_weight"])
            out["loss_depth"] = lc["depth_weight"] * depth_loss(outputs.depth_logits, batch["lidar_depth"],
                                                                self.cfg["lifting"], self.stride, cell_w)
        return out

    def encoder_losses(self, outputs: ModelOutputs, batch: dict, sem_index, valid, encoder) -> dict:
        """The encoder's own losses (SGE: depth splatting, FoV, consistency, accuracy), weighted."""
        lc = self.cfg["loss"]
        weights = {name: float(lc[f"{name}_weight"]) for name in ENCODER_LOSSES}
        targets = {"sem_index": sem_index, "valid": valid, "free_index": self.labels.num_nonfree}
        raw = encoder.losses(outputs.encoder_aux, batch, weights, targets)
        return {f"loss_{k}": weights[k] * v for k, v in raw.items()}


__all__ = ["Criterion", "ENCODER_LOSSES"]
