"""What every Gaussian encoder shares: its inputs, its output, its interface, the query stream.

The interface every encoder implements::

    out = encoder(frame: FrameInputs, state=None)              # -> EncoderOutput
    losses = encoder.losses(out.aux, batch, weights, targets)  # -> {name: unweighted scalar}
    state = encoder.observe(state, occupancy)                  # after the splat (default: unchanged)

``out.gaussians`` is a :class:`Gaussians` (B, K, ...) of the decoded streams
(``model.encoder.decode_streams``: coarse then fine, or fine alone), ``out.query_feats``
the (B, K, D) refined query features in the same order, ``out.state`` what the encoder
carries to the next frame (None for an encoder that carries nothing; a state with
``detach()`` and ``reset(mask)`` otherwise), ``out.aux`` the typed record its own losses
read (None where it has none), ``out.keypoints`` the coarse stream as the decoder's
keypoints. This module knows no encoder: the registry (:mod:`.`) names them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from ..gaussian_head import Gaussians
from ..point_transformer import ImageContext
from ..query_sampling import feature_priority, gather_voxels, sample_voxels, thin_priority


@dataclass
class FrameInputs:
    """One frame's inputs to a Gaussian encoder (B samples).

    levels: 3D pyramid stage outputs, finest first, each (B, C_l, X_l, Y_l, Z_l);
    volume: (B, C, X, Y, Z) full-resolution UNet volume; image: the ImageContext;
    is_first: (B,) bool, a scene starts here (the encoder's state is dropped);
    ego_motion: (B, 4, 4) float64 on the volume's device, previous ego -> current ego;
    cameras: B ``engine.Cameras`` of this frame (world = the current ego frame);
    grid: the ``engine.VoxelGrid`` of ``volume``.
    """

    levels: list
    volume: torch.Tensor
    image: ImageContext
    is_first: torch.Tensor
    ego_motion: torch.Tensor
    cameras: list = field(default_factory=list)
    grid: object = None


@dataclass
class EncoderOutput:
    """What an encoder returns for one frame (see the module docstring)."""

    gaussians: Gaussians
    query_feats: torch.Tensor
    state: object = None
    #: the encoder's own record for its losses (:class:`.streaming.StreamingAux`), or None
    aux: object = None
    #: (features (B, Kc, D), points (B, Kc, 3) metres) of the coarse stream: the decoded coarse
    #: centres, or the coarse queries' sampled voxel centres where the coarse stream is not decoded
    keypoints: tuple | None = None


class GaussianEncoder(nn.Module):
    """Base class: ``forward(frame_inputs, state=None) -> EncoderOutput``."""

    def forward(self, frame_inputs: FrameInputs, state=None) -> EncoderOutput:  # pragma: no cover - interface
        raise NotImplementedError

    #: whether :meth:`observe` reads the splatted occupancy (warm-up frames then splat too)
    needs_occupancy = False
    #: whether ``out.state`` carries anything to the next frame (warm-up frames are skipped otherwise)
    carries_state = False

    def losses(self, aux, batch: dict, weights: dict, targets: dict | None = None) -> dict:
        """The encoder's own losses, unweighted, for the names whose weight is non-zero.

        ``targets``: "sem_index" (B, X, Y, Z) model class indices, "valid" (B, X, Y, Z) bool
        or None, "free_index".
        """
        return {}

    def observe(self, state, occupancy: torch.Tensor):
        """Let the state see this frame's splatted occupancy (B, X, Y, Z); default: unchanged."""
        return state


class QueryStream(nn.Module):
    """Samples one stream's queries from a volume: priority, thinning, sampling, feature MLP."""

    def __init__(self, in_ch: int, dim: int, num_queries: int, backend: str = "taichi"):
        super().__init__()
        self.num_queries, self.backend = num_queries, backend
        self.mlp = nn.Sequential(nn.Linear(in_ch, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))

    def forward(self, volume: torch.Tensor, generator: torch.Generator):
        """(B, C, X, Y, Z) -> (feats (B, K, D), coords01 (B, K, 3))."""
        prio = thin_priority(feature_priority(volume))
        shape = torch.tensor(volume.shape[-3:], dtype=volume.dtype, device=volume.device)
        feats, coords = [], []
        for b in range(volume.shape[0]):
            idx = sample_voxels(prio[b], self.num_queries, generator, self.backend)
            feats.append(gather_voxels(volume[b], idx))
            coords.append((idx.to(volume.dtype) + 0.5) / shape)
        return self.mlp(torch.stack(feats)), torch.stack(coords)


__all__ = ["FrameInputs", "EncoderOutput", "GaussianEncoder", "QueryStream"]
