"""The 4D panoptic occupancy model (the per-frame Gaussian baseline, LaGS-style).

Interface the trainer relies on:

- :data:`DEFAULTS`: every model config key with its (paper-scale) default.
- :func:`build_model` ``(model_cfg, class_table) -> OccupancyModel``.
- ``outputs, state = model(batch, state=None)`` (``outputs``: a :class:`ModelOutputs`);
  ``losses, state = model.losses(outputs, batch, state)``;
  ``pred, state = model.predict(outputs, state)``; ``model.detach_state(state)``;
  ``model.param_groups(lr, backbone_lr, weight_decay)``.
- The Gaussian encoder is chosen by ``model_cfg["encoder"]["type"]`` and implements
  :class:`GaussianEncoder` ``(frame_inputs, state=None) -> EncoderOutput`` (:mod:`.encoders`, a registry).
"""
from __future__ import annotations

from .defaults import DEFAULTS, merge
from .encoders import ENCODERS, FrameInputs, GaussianEncoder, build_encoder
from .gaussian_head import Gaussians
from .occupancy_model import OccupancyModel
from .outputs import DecoderOutput, ModelOutputs
from .presets import CPU_TINY, PRESETS


def build_model(model_cfg: dict, class_table) -> OccupancyModel:
    """The model for ``model_cfg`` (a partial config: missing keys take their DEFAULTS; unknown keys raise)."""
    return OccupancyModel(merge(DEFAULTS, model_cfg), class_table)


__all__ = ["DEFAULTS", "CPU_TINY", "PRESETS", "build_model", "merge", "OccupancyModel", "GaussianEncoder",
           "FrameInputs", "Gaussians", "build_encoder", "ENCODERS", "ModelOutputs", "DecoderOutput"]
