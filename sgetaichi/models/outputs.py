"""The typed outputs that cross the model's boundary: the decoder's and the whole frame's.

``outputs, state = model(batch, state)`` returns a :class:`ModelOutputs`; its ``decoder``
is the :class:`DecoderOutput` of the mask decoder. Both are read by the criterion
(training), the post-processor (inference) and the read-outs, streaming and
visualisation tools. Shapes: B samples, Q = Q_i + Q_s instance then semantic queries,
L decoder layers, K decoded Gaussians, C the non-free classes, (X, Y, Z) the grid.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .gaussian_head import Gaussians


@dataclass
class DecoderOutput:
    """The mask decoder's predictions for one frame.

    class_logits: list per layer of (B, Q, C + 1) (the last column: no object);
    mask_embed: list per layer of (B, Q, D) mask embeddings;
    mask_feats: (B, D, X, Y, Z) the per-voxel mask features (a mask = embed . feats);
    query_out: (B, Q_i, D) the last layer's instance queries (carried into the next frame);
    reference: (B, Q, 3) in [0, 1], the reference points the first layer started from;
    boxes: with the box head, list per layer of (B, Q_i, 10) [cx, cy, cz (m, ego), log dx,
        log dy, log dz (log m), sin yaw, cos yaw, vx, vy (m per frame)]; None without it.
    """

    class_logits: list
    mask_embed: list
    mask_feats: torch.Tensor
    query_out: torch.Tensor | None = None
    reference: torch.Tensor | None = None
    boxes: list | None = None


@dataclass
class ModelOutputs:
    """One frame's outputs of :class:`~sgetaichi.models.OccupancyModel` (B samples).

    decoder: the :class:`DecoderOutput`;
    gaussians: the encoder's decoded :class:`Gaussians` (B, K, ...), coarse then fine;
    query_feats: (B, K, D) their refined query features;
    gauss_class_probs: (B, C, X, Y, Z) splatted class probabilities; gauss_occupancy: (B, X, Y, Z);
    encoder_aux: the encoder's own record for its losses (``EncoderOutput.aux``), or None;
    depth_logits: (B, N, bins, h, w) the lifting's depth logits per camera cell;
    image_feats: (B, N, C_n, h, w) the neck features;
    voxel_sem_logits: (B, C + 1, X, Y, Z) the per-voxel head (``model.loss.voxel_semantic_weight``
        > 0), else None;
    image_sem_logits: (B, N, C, h, w) the 2D class head, in training while it learns, else None.
    """

    decoder: DecoderOutput
    gaussians: Gaussians
    query_feats: torch.Tensor
    gauss_class_probs: torch.Tensor
    gauss_occupancy: torch.Tensor
    encoder_aux: object
    depth_logits: torch.Tensor
    image_feats: torch.Tensor
    voxel_sem_logits: torch.Tensor | None = None
    image_sem_logits: torch.Tensor | None = None


__all__ = ["DecoderOutput", "ModelOutputs"]
