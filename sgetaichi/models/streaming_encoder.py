"""Shim: SGE's streaming encoder moved to :mod:`sgetaichi.models.encoders.streaming`.

Kept so that older imports (``sgetaichi.models.streaming_encoder.StreamState``, ...) still work;
new code imports from :mod:`sgetaichi.models.encoders`. Nothing is defined here. The pruning box
is :func:`engine.state.pruning_region`.
"""
from __future__ import annotations

from .encoders.streaming import StreamingAux, StreamingGaussianEncoder, StreamState, warp_volume

__all__ = ["StreamingGaussianEncoder", "StreamState", "StreamingAux", "warp_volume"]
