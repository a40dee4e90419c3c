"""The Gaussian encoders: the swappable stage that turns a frame's 3D features into Gaussians.

One interface (:mod:`.base`), two encoders chosen by ``model.encoder.type`` from
:data:`REGISTRY`: ``per_frame`` (LaGS: fresh queries every frame, :mod:`.per_frame`)
and ``streaming`` (SGE: a persistent fixed-budget state, :mod:`.streaming`). The base
knows no encoder; this module is the only place that names them.
"""
from __future__ import annotations

from .base import EncoderOutput, FrameInputs, GaussianEncoder, QueryStream
from .per_frame import PerFrameGaussianEncoder, fine_source_channels
from .streaming import StreamingAux, StreamingGaussianEncoder, StreamState

#: ``model.encoder.type`` -> the encoder class (one constructor signature, see :func:`build_encoder`)
REGISTRY: dict = {"per_frame": PerFrameGaussianEncoder, "streaming": StreamingGaussianEncoder}
ENCODERS = tuple(REGISTRY)


def build_encoder(cfg: dict, coarse_ch: int, fine_ch: int, num_classes: int, embed_dim: int, grid,
                  dynamic_classes=()) -> GaussianEncoder:
    """The encoder of ``model.encoder.type``.

    ``coarse_ch`` / ``fine_ch``: channels of the volumes the coarse and fine queries are sampled
    from; ``num_classes``: the non-free classes; ``embed_dim``: the splatted embedding width;
    ``dynamic_classes``: model class indices whose confidence decays faster (streaming only).
    """
    kind = cfg["type"]
    if kind not in REGISTRY:
        raise ValueError(f"model.encoder.type must be one of {ENCODERS}, got {kind!r}")
    return REGISTRY[kind](cfg, coarse_ch, fine_ch, num_classes, embed_dim, grid, dynamic_classes)


__all__ = ["REGISTRY", "ENCODERS", "build_encoder", "FrameInputs", "EncoderOutput", "GaussianEncoder", "QueryStream",
           "PerFrameGaussianEncoder", "StreamingGaussianEncoder", "StreamState", "StreamingAux",
           "fine_source_channels"]
