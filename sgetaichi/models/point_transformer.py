"""Two-stream point transformer over Gaussian queries (coarse and fine), with image cross-attention.

Per layer: the coarse stream does full self-attention, cross-attention to the image
tokens and an FFN; the fine stream does window self-attention over its serialised
order (``attention``: "blocks", consecutive windows of ``window`` tokens, or
"sliding", a band |i - j| <= window / 2 around every token as LaGS), deformable image cross-attention (features sampled at the
projections of learned points around each query) and an FFN; then both streams,
serialised jointly with level embeddings, exchange information by window attention,
followed by an FFN per stream.
"""
from __future__ import annotations

import torch
from torch import nn

from .attention import FFN, DeformableSampler, MultiHeadAttention, sliding_window_attention, window_attention
from .camera_geometry import sample_across_cameras
from .position_encoding import PositionEncoder3D, denormalise_points
from .serialization import serialize


WINDOW_ATTENTION = {"blocks": window_attention, "sliding": sliding_window_attention}


class ImageContext:
    """What the query layers need from the images of one frame.

    tokens, pos: (B, T, D) flattened image features and their 3D position encoding;
    feats: (B, N, D, h, w) maps for deformable sampling; intrinsics (B, N, 3, 3),
    cam_to_ego (B, N, 4, 4), image_hw (H, W).
    """

    def __init__(self, tokens, pos, feats, intrinsics, cam_to_ego, image_hw):
        self.tokens, self.pos, self.feats = tokens, pos, feats
        self.intrinsics, self.cam_to_ego, self.image_hw = intrinsics, cam_to_ego, image_hw


class PointTransformerLayer(nn.Module):
    def __init__(self, cfg: dict, grid):
        super().__init__()
        d, h = cfg["dim"], cfg["heads"]
        self.window, self.curve, self.depth, self.grid = cfg["window"], cfg["curve"], cfg["curve_depth"], grid
        kind = cfg.get("attention", "blocks")
        if kind not in WINDOW_ATTENTION:
            raise ValueError(f"model.encoder.point_transformer.attention must be one of {sorted(WINDOW_ATTENTION)}, "
                             f"got {kind!r}")
        self.window_attention = WINDOW_ATTENTION[kind]
        self.norms = nn.ModuleDict({k: nn.LayerNorm(d) for k in
                                    ("c_self", "c_cross", "c_ffn", "f_self", "f_cross", "f_ffn", "x_attn", "x_ffn_c", "x_ffn_f")})
        self.c_self, self.c_cross = MultiHeadAttention(d, h), MultiHeadAttention(d, h)
        self.f_self, self.x_attn = MultiHeadAttention(d, h), MultiHeadAttention(d, h)
        self.f_cross = DeformableSampler(d, cfg["deform_points"], cfg["deform_radius_m"])
        self.c_ffn, self.f_ffn = FFN(d, cfg["ffn_ratio"]), FFN(d, cfg["ffn_ratio"])
        self.x_ffn_c, self.x_ffn_f = FFN(d, cfg["ffn_ratio"]), FFN(d, cfg["ffn_ratio"])
        self.level_embed = nn.Embedding(2, d)

    def forward(self, coarse, fine, c_pos, f_pos, c_xyz, f_xyz, f_order, joint_order, img: ImageContext):
        n = self.norms
        # coarse stream
        y = n["c_self"](coarse) + c_pos
        coarse = coarse + self.c_self(y, y, n["c_self"](coarse))
        coarse = coarse + self.c_cross(n["c_cross"](coarse) + c_pos, img.tokens + img.pos, img.tokens)
        coarse = coarse + self.c_ffn(n["c_ffn"](coarse))
        # fine stream
        fine = fine + self.window_attention(self.f_self, n["f_self"](fine), f_order, self.window, pos=f_pos)
        q = n["f_cross"](fine)
        pts = self.f_cross.points(q, f_xyz)  # (B, K, P, 3) metres
        b, k, p, _ = pts.shape
        samples = sample_across_cameras(img.feats, pts.reshape(b, k * p, 3), img.intrinsics, img.cam_to_ego,
                                        img.image_hw).reshape(b, k, p, -1)
        fine = fine + self.f_cross.combine(samples, q)
        fine = fine + self.f_ffn(n["f_ffn"](fine))
        # cross-stream exchange
        kc = coarse.shape[1]
        joint = torch.cat([coarse + self.level_embed.weight[0], fine + self.level_embed.weight[1]], dim=1)
        joint_pos = torch.cat([c_pos, f_pos], dim=1)
        joint = joint + self.window_attention(self.x_attn, n["x_attn"](joint), joint_order, self.window, pos=joint_pos)
        coarse, fine = joint[:, :kc] - self.level_embed.weight[0], joint[:, kc:] - self.level_embed.weight[1]
        coarse = coarse + self.x_ffn_c(n["x_ffn_c"](coarse))
        fine = fine + self.x_ffn_f(n["x_ffn_f"](fine))
        return coarse, fine


def decode_index(layers: int, decode_layer: int) -> int:
    """The 0-based index of ``decode_layer`` (a Python index, -1 = the last) among ``layers`` layers."""
    n, d = int(layers), decode_layer
    if isinstance(d, bool) or not isinstance(d, int) or not -n <= d < n:
        raise ValueError(f"model.encoder.point_transformer.decode_layer must index one of the {n} layers "
                         f"(an integer in {-n}..{n - 1}; -1 = the last), got {d!r}")
    return d % n


class PointTransformer(nn.Module):
    """``forward(coarse (B, Kc, D), fine (B, Kf, D), c01 (B, Kc, 3), f01 (B, Kf, 3), img) -> (coarse, fine)``.

    ``c01``/``f01`` are query coordinates normalised to [0, 1] over the grid. The output is
    that of layer ``decode_layer`` (default -1, the last; LaGS decodes -2, the second to
    last). The layers after it are built, so that the parameters follow ``layers`` whatever
    is decoded, but they are not run (their output would feed nothing) and are frozen
    (``requires_grad`` False), so that the optimiser, DDP and the finite-gradient checks
    skip them.
    """

    def __init__(self, cfg: dict, grid):
        super().__init__()
        self.cfg, self.grid = cfg, grid
        self.pos = PositionEncoder3D(cfg["dim"])
        self.layers = nn.ModuleList([PointTransformerLayer(cfg, grid) for _ in range(cfg["layers"])])
        self.decode_index = decode_index(cfg["layers"], cfg.get("decode_layer", -1))
        for layer in self.layers[self.decode_index + 1:]:
            layer.requires_grad_(False)

    def forward(self, coarse, fine, c01, f01, img: ImageContext):
        curve, depth = self.cfg["curve"], self.cfg["curve_depth"]
        f_order = serialize(f01, curve, depth)
        joint_order = serialize(torch.cat([c01, f01], dim=1), curve, depth)
        c_pos, f_pos = self.pos(c01), self.pos(f01)
        c_xyz, f_xyz = denormalise_points(c01, self.grid), denormalise_points(f01, self.grid)
        for layer in self.layers[: self.decode_index + 1]:
            coarse, fine = layer(coarse, fine, c_pos, f_pos, c_xyz, f_xyz, f_order, joint_order, img)
        return coarse, fine
