"""Shim: the Gaussian encoders moved to :mod:`sgetaichi.models.encoders` (a package with a registry).

Kept so that older imports (``sgetaichi.models.gaussian_encoder.build_encoder``, ``FrameInputs``,
...) still work; new code imports from :mod:`sgetaichi.models.encoders`. Nothing is defined here.
"""
from __future__ import annotations

from .encoders import (ENCODERS, REGISTRY, EncoderOutput, FrameInputs, GaussianEncoder, PerFrameGaussianEncoder,
                       QueryStream, build_encoder, fine_source_channels)
from .encoders.per_frame import DECODE_STREAMS, decode_streams

__all__ = ["ENCODERS", "REGISTRY", "EncoderOutput", "FrameInputs", "GaussianEncoder", "PerFrameGaussianEncoder",
           "QueryStream", "build_encoder", "fine_source_channels", "DECODE_STREAMS", "decode_streams"]
