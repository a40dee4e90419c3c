"""Mask2Former-style decoder over the fused voxel volume, with instance and semantic queries.

Per layer: self-attention among all queries, cross-attention to the image tokens
(3D position encodings on both sides), deformable cross-attention into the voxel
volume (features sampled around each query's reference point), optionally
cross-attention to the decoded coarse Gaussians ("keypoints") and, with separate
streams, cross-attention of each query stream to the other (LaGS's layer), FFN. After each
layer a shared head predicts class logits (non-free classes + "no object") and
mask embeddings; masks are dot products of mask embeddings with voxel features.

With ``box_head`` on, a shared head also predicts a 10-d box per instance query and
layer (centre, log size, yaw sin / cos, velocity; see :data:`matching.BOX_DIM`). The
centre is a refinement of the query's reference point, and each layer's centre is the
next layer's reference point; a tracked query starts the next frame from its last
box moved by its velocity and the ego motion (:meth:`MaskDecoder.tracked_reference`),
so a moving object stays within reach of the deformable sampling.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .attention import FFN, DeformableSampler, MultiHeadAttention
from .matching import BOX_DIM
from .outputs import DecoderOutput
from .point_transformer import ImageContext
from .position_encoding import PositionEncoder3D, denormalise_points, normalise_points


_REF_EPS = 1e-4  # reference points are kept strictly inside (0, 1) so their logits stay finite


def sample_volume(volume: torch.Tensor, points01: torch.Tensor) -> torch.Tensor:
    """Trilinear samples of (B, C, X, Y, Z) at points (B, K, 3) in [0, 1] (zero outside): (B, K, C)."""
    # grid_sample's last grid dim is ordered (W, H, D) = (z, y, x) for a (B, C, X, Y, Z) input
    g = (points01.flip(-1) * 2 - 1).to(volume.dtype)
    out = F.grid_sample(volume, g[:, None, None], mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[:, :, 0, 0].transpose(1, 2)


def mask_logits(mask_embed: torch.Tensor, mask_feats: torch.Tensor, points: torch.Tensor | None = None) -> torch.Tensor:
    """Mask logits of queries.

    Args:
        mask_embed: (B, Q, D); mask_feats: (B, D, X, Y, Z).
        points: optional (B, P) flat voxel indices; then only those voxels are scored.
    Returns:
        (B, Q, P) or (B, Q, X * Y * Z).
    """
    f = mask_feats.flatten(2)
    if points is not None:
        f = f.gather(2, points[:, None].expand(-1, f.shape[1], -1))
    return torch.einsum("bqd,bdp->bqp", mask_embed, f)


STREAMS = ("joint", "separate")


class DecoderLayer(nn.Module):
    """One decoder layer over Q = Q_i + Q_s queries (instance first).

    ``streams``: "joint" (one self-attention over all queries) or "separate" (self-attention
    within each stream, and after the volume and keypoint steps each stream cross-attends
    to the other, as LaGS); ``keypoint_attention``: cross-attention to keypoint tokens
    (the decoded coarse Gaussians) after the volume step. Both add parameters only when on.
    """

    def __init__(self, cfg: dict, grid, num_instance: int):
        super().__init__()
        d, h = cfg["dim"], cfg["heads"]
        self.grid, self.num_instance = grid, num_instance
        self.streams = cfg.get("streams", "joint")
        if self.streams not in STREAMS:
            raise ValueError(f"model.decoder.streams must be one of {STREAMS}, got {self.streams!r}")
        self.n_self, self.n_img, self.n_vox, self.n_ffn = (nn.LayerNorm(d) for _ in range(4))
        self.self_attn, self.img_attn = MultiHeadAttention(d, h), MultiHeadAttention(d, h)
        self.vox = DeformableSampler(d, cfg["deform_points"], cfg["deform_radius_m"])
        self.ffn = FFN(d, cfg["ffn_ratio"])
        if cfg.get("keypoint_attention", False):
            self.n_kp, self.kp_attn = nn.LayerNorm(d), MultiHeadAttention(d, h)
        if self.streams == "separate":
            self.n_x, self.x_attn = nn.LayerNorm(d), MultiHeadAttention(d, h)

    def _self(self, q, pos):
        v = self.n_self(q)
        y = v + pos
        if self.streams == "joint":
            return q + self.self_attn(y, y, v)
        qi = self.num_instance
        return q + torch.cat([self.self_attn(y[:, :qi], y[:, :qi], v[:, :qi]),
                              self.self_attn(y[:, qi:], y[:, qi:], v[:, qi:])], dim=1)

    def forward(self, q, pos, ref01, vox, img: ImageContext, keypoints=None):
        """``keypoints``: (tokens (B, K, D), pos (B, K, D)) or None (needed with keypoint_attention)."""
        q = self._self(q, pos)
        q = q + self.img_attn(self.n_img(q) + pos, img.tokens + img.pos, img.tokens)
        y = self.n_vox(q)
        pts = self.vox.points(y, denormalise_points(ref01, self.grid))  # (B, Q, P, 3) metres
        b, nq, p, _ = pts.shape
        samples = sample_volume(vox, normalise_points(pts, self.grid).reshape(b, nq * p, 3)).reshape(b, nq, p, -1)
        q = q + self.vox.combine(samples, y)
        if hasattr(self, "kp_attn"):
            if keypoints is None:
                raise ValueError("model.decoder.keypoint_attention is on but the decoder got no keypoints")
            tok, kpos = keypoints
            q = q + self.kp_attn(self.n_kp(q) + pos, tok + kpos, tok)
        if hasattr(self, "x_attn"):
            qi = self.num_instance
            v = self.n_x(q)
            y = v + pos
            q = q + torch.cat([self.x_attn(y[:, :qi], y[:, qi:], v[:, qi:]),
                               self.x_attn(y[:, qi:], y[:, :qi], v[:, :qi])], dim=1)
        return q + self.ffn(self.n_ffn(q))


class MaskDecoder(nn.Module):
    """``forward(vox (B, C_v, X, Y, Z), img, instance_queries (B, Q_i, D)) -> DecoderOutput``.

    ``instance_queries`` is the content of the instance queries this frame (learned
    embeddings, with tracked slots replaced by their previous outputs). The output's
    fields (:class:`~.outputs.DecoderOutput`): ``class_logits`` and ``mask_embed`` (lists
    per layer of (B, Q, C+1) and (B, Q, D), Q = Q_i + Q_s, instance queries first),
    ``mask_feats`` (B, D, X, Y, Z), ``query_out`` (B, Q_i, D) the last layer's instance
    query outputs, ``reference`` (B, Q, 3) the first layer's reference points in [0, 1]
    and, with ``box_head``, ``boxes``: list per layer of (B, Q_i, 10) (None without it).
    """

    def __init__(self, cfg: dict, vox_ch: int, num_classes: int, grid, keypoint_ch: int | None = None):
        super().__init__()
        d = cfg["dim"]
        self.num_instance, self.num_semantic = cfg["instance_queries"], cfg["semantic_queries"]
        self.instance_embed = nn.Embedding(self.num_instance, d)
        self.semantic_embed = nn.Embedding(self.num_semantic, d)
        g = torch.Generator().manual_seed(0)
        self.ref_logits = nn.Parameter(torch.logit(torch.rand(self.num_instance + self.num_semantic, 3, generator=g)
                                                   .clamp(0.05, 0.95)))
        self.mask_proj = nn.Conv3d(vox_ch, d, 1)
        self.pos = PositionEncoder3D(d)
        self.layers = nn.ModuleList([DecoderLayer(cfg, grid, self.num_instance) for _ in range(cfg["layers"])])
        self.keypoint_proj = None
        if cfg.get("keypoint_attention", False):
            if keypoint_ch is None:
                raise ValueError("model.decoder.keypoint_attention needs the keypoint feature width")
            self.keypoint_proj = nn.Linear(keypoint_ch, d)
        self.out_norm = nn.LayerNorm(d)
        self.class_head = nn.Linear(d, num_classes + 1)
        if cfg.get("class_prior") is not None:
            # sigmoid (focal) classification starts every class at this probability (RetinaNet), so
            # the first steps are not swamped by the loss of hundreds of unmatched queries
            with torch.no_grad():
                self.class_head.bias[:-1] = math.log(cfg["class_prior"] / (1 - cfg["class_prior"]))
        self.mask_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        self.grid = grid
        # built only when enabled, so checkpoints without it load strictly
        self.box_head = None
        if cfg.get("box_head", False):
            self.box_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, BOX_DIM))
            with torch.no_grad():  # start at the reference point, 2 m cubes, yaw 0, at rest
                self.box_head[-1].weight.mul_(0.01)
                self.box_head[-1].bias.zero_()
                self.box_head[-1].bias[3:6] = math.log(2.0)
                self.box_head[-1].bias[7] = 1.0

    def initial_instance_queries(self, batch: int) -> torch.Tensor:
        return self.instance_embed.weight[None].expand(batch, -1, -1)

    def tracked_reference(self, boxes: torch.Tensor, ego_motion: torch.Tensor) -> torch.Tensor:
        """Where last frame's boxes (B, Q_i, 10) are expected now: (B, Q_i, 3) in [0, 1] (clamped).

        The centre moves by the predicted velocity (last frame's ego frame, metres per
        frame), then by ``ego_motion`` (B, 4, 4) previous ego -> current ego.
        """
        c = boxes[..., :3].detach().double()
        c = torch.cat([c[..., :2] + boxes[..., 8:10].detach().double(), c[..., 2:]], dim=-1)
        m = ego_motion.to(c.device, torch.float64)
        moved = torch.einsum("bij,bqj->bqi", m[:, :3, :3], c) + m[:, None, :3, 3]
        return normalise_points(moved, self.grid).clamp(_REF_EPS, 1 - _REF_EPS).to(boxes.dtype)

    def forward(self, vox, img: ImageContext, instance_queries, instance_reference=None, tracked=None,
                keypoints=None):
        """See the class docstring. ``instance_reference`` (B, Q_i, 3) in [0, 1] replaces the learned
        reference points of the instance slots where ``tracked`` (B, Q_i) is True; ``keypoints``:
        (features (B, K, C_k), points (B, K, 3) metres) for ``keypoint_attention``."""
        b = vox.shape[0]
        qi = self.num_instance
        feats = self.mask_proj(vox)
        q = torch.cat([instance_queries, self.semantic_embed.weight[None].expand(b, -1, -1)], dim=1)
        ref01 = torch.sigmoid(self.ref_logits)[None].expand(b, -1, -1)
        if instance_reference is not None:
            keep = tracked.to(ref01.device)[..., None] if tracked is not None else True
            inst = torch.where(keep, instance_reference.to(ref01.dtype), ref01[:, :qi])
            ref01 = torch.cat([inst, ref01[:, qi:]], dim=1)
        first_ref = ref01
        pos = self.pos(ref01)
        kp = None
        if self.keypoint_proj is not None and keypoints is not None:
            kp_feats, kp_xyz = keypoints
            kp = (self.keypoint_proj(kp_feats), self.pos(normalise_points(kp_xyz, self.grid).clamp(0, 1)))
        classes, embeds, boxes = [], [], []
        for layer in self.layers:
            q = layer(q, pos, ref01, feats, img, kp)
            y = self.out_norm(q)
            classes.append(self.class_head(y))
            embeds.append(self.mask_head(y))
            if self.box_head is not None:
                raw = self.box_head(y[:, :qi])
                c01 = torch.sigmoid(torch.logit(ref01[:, :qi].clamp(_REF_EPS, 1 - _REF_EPS)) + raw[..., :3])
                boxes.append(torch.cat([denormalise_points(c01, self.grid), raw[..., 3:]], dim=-1))
                # the next layer looks around the refined centre (no gradient through the chain, as DETR3D)
                ref01 = torch.cat([c01.detach(), ref01[:, qi:]], dim=1)
                pos = self.pos(ref01)
        return DecoderOutput(classes, embeds, feats, q[:, :qi], first_ref,
                             boxes if self.box_head is not None else None)
