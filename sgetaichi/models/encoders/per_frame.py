"""The per-frame Gaussian encoder (LaGS): fresh coarse and fine queries every frame."""
from __future__ import annotations

import torch

from sgetaichi.seeding import stream_seed

from ..gaussian_head import Gaussians, GaussianHead
from ..point_transformer import PointTransformer
from ..position_encoding import denormalise_points
from .base import EncoderOutput, FrameInputs, GaussianEncoder, QueryStream


def fine_source_channels(encoder_cfg: dict, pyramid_cfg: dict) -> int:
    """Channels of the volume the fine queries are sampled from (``model.encoder.fine.source_level``,
    checked by :mod:`..config_rules`): the UNet output's ``out_channels`` (null) or pyramid stage i's
    ``channels[i]``."""
    level = encoder_cfg["fine"].get("source_level")
    return int(pyramid_cfg["out_channels"] if level is None else pyramid_cfg["channels"][level])


DECODE_STREAMS = ("coarse", "fine")


def decode_streams(cfg: dict) -> tuple:
    """``model.encoder.decode_streams`` (checked by :mod:`..config_rules`) in stream order:
    ("coarse", "fine") or ("fine",)."""
    given = list(cfg.get("decode_streams", DECODE_STREAMS))
    return tuple(s for s in DECODE_STREAMS if s in given)


class PerFrameGaussianEncoder(GaussianEncoder):
    """LaGS-style encoder: fresh coarse and fine queries every frame, refined by the point transformer.

    The coarse queries come from the coarsest pyramid level; the fine ones from the volume
    ``model.encoder.fine.source_level`` names (:meth:`fine_volume`). ``decode_streams``
    names the streams decoded into Gaussians; without "coarse" the coarse queries still
    take part in the point transformer (they inform the fine ones) but have no head, so
    nothing of them is splatted. ``dynamic_classes`` is accepted for the registry's one
    constructor signature and unused (nothing decays here).
    """

    def __init__(self, cfg: dict, coarse_ch: int, fine_ch: int, num_classes: int, embed_dim: int, grid,
                 dynamic_classes=()):
        super().__init__()
        d = cfg["dim"]
        self.fine_level = cfg["fine"].get("source_level")
        self.seed, self.eval_seed = int(cfg["seed"]), int(cfg["eval_seed"])
        # saved with the model so that a resumed run continues the same sequence of draws
        self.register_buffer("calls", torch.zeros((), dtype=torch.long))
        self.coarse = QueryStream(coarse_ch, d, cfg["coarse"]["num_queries"], cfg["sampling_backend"])
        self.fine = QueryStream(fine_ch, d, cfg["fine"]["num_queries"], cfg["sampling_backend"])
        self.transformer = PointTransformer(cfg["point_transformer"], grid)
        self.decode_streams = decode_streams(cfg)
        self.coarse_head = (GaussianHead(d, num_classes, embed_dim, cfg["coarse"]["scale_range"], grid)
                            if "coarse" in self.decode_streams else None)
        self.fine_head = GaussianHead(d, num_classes, embed_dim, cfg["fine"]["scale_range"], grid)
        self.grid = grid

    def _generator(self, device) -> torch.Generator:
        # training draws differ per call but repeat from the seed; evaluation draws are fixed
        seed = stream_seed(self.seed, self.calls) if self.training else self.eval_seed
        if self.training:
            self.calls += 1
        return torch.Generator(device=device).manual_seed(seed)

    def fine_volume(self, frame_inputs: FrameInputs) -> torch.Tensor:
        """(B, C, X_l, Y_l, Z_l): the UNet volume (``source_level`` null) or pyramid level ``source_level``."""
        if self.fine_level is None:
            return frame_inputs.volume
        return frame_inputs.levels[self.fine_level]

    def decode(self, c_feat, c01, f_feat, fine: Gaussians):
        """(Gaussians of the decoded streams, their query features, the decoder's keypoints)."""
        if self.coarse_head is None:
            return fine, f_feat, (c_feat, denormalise_points(c01, self.grid))
        coarse = self.coarse_head(c_feat, c01)
        return Gaussians.cat([coarse, fine]), torch.cat([c_feat, f_feat], dim=1), (c_feat, coarse.means)

    def forward(self, frame_inputs: FrameInputs, state=None) -> EncoderOutput:
        gen = self._generator(frame_inputs.volume.device)
        c_feat, c01 = self.coarse(frame_inputs.levels[-1], gen)
        f_feat, f01 = self.fine(self.fine_volume(frame_inputs), gen)
        c_feat, f_feat = self.transformer(c_feat, f_feat, c01, f01, frame_inputs.image)
        gaussians, feats, keypoints = self.decode(c_feat, c01, f_feat, self.fine_head(f_feat, f01))
        return EncoderOutput(gaussians, feats, None, None, keypoints)


__all__ = ["PerFrameGaussianEncoder", "fine_source_channels", "decode_streams", "DECODE_STREAMS"]
