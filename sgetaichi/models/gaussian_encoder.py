"""Gaussian encoders: the swappable stage that turns this frame's 3D features into Gaussians.

The interface every encoder implements::

    out = encoder(frame: FrameInputs, state=None)       # -> EncoderOutput
    losses = encoder.losses(out.aux, batch, weights, targets)  # -> {name: unweighted scalar}
    state = encoder.observe(state, occupancy)             # after the splat (default: unchanged)

``out.gaussians`` is a :class:`Gaussians` (B, K, ...) of the decoded streams
(``model.encoder.decode_streams``: coarse then fine, or fine alone), ``out.query_feats``
the (B, K, D) refined query features in the same order, ``out.state`` what the encoder
carries to the next frame (None for the per-frame encoder; a state with ``detach()`` and
``reset(mask)`` otherwise), ``out.aux`` whatever its own losses need, ``out.keypoints``
the coarse stream as the decoder's keypoints. Two encoders:
``per_frame`` (LaGS: fresh queries every frame) and ``streaming`` (SGE,
:mod:`.streaming_encoder`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from .gaussian_head import Gaussians, GaussianHead
from .point_transformer import ImageContext, PointTransformer
from .position_encoding import denormalise_points
from .query_sampling import feature_priority, gather_voxels, sample_voxels, thin_priority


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
    aux: dict = field(default_factory=dict)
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

    def losses(self, aux: dict, batch: dict, weights: dict, targets: dict | None = None) -> dict:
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


def fine_source_channels(encoder_cfg: dict, pyramid_cfg: dict) -> int:
    """Channels of the volume the fine queries are sampled from (``model.encoder.fine.source_level``):
    the UNet output's ``out_channels`` (null) or pyramid stage i's ``channels[i]``."""
    level = encoder_cfg["fine"].get("source_level")
    chans = list(pyramid_cfg["channels"])
    if level is None:
        return int(pyramid_cfg["out_channels"])
    if isinstance(level, bool) or not isinstance(level, int) or not 0 <= level < len(chans):
        raise ValueError(f"model.encoder.fine.source_level must be null (the UNet's full-resolution volume) or "
                         f"a pyramid level 0..{len(chans) - 1} (0 = L0, the finest), got {level!r}")
    return int(chans[level])


DECODE_STREAMS = ("coarse", "fine")


def decode_streams(cfg: dict) -> tuple:
    """``model.encoder.decode_streams`` checked: ("coarse", "fine") or ("fine",) (always in that order)."""
    given = list(cfg.get("decode_streams", DECODE_STREAMS))
    if "fine" not in given or len(set(given)) != len(given) or not set(given) <= set(DECODE_STREAMS):
        raise ValueError("model.encoder.decode_streams must be [coarse, fine] or [fine] (the fine stream is "
                         f"always decoded: it is the one the streaming encoder carries), got {given!r}")
    return tuple(s for s in DECODE_STREAMS if s in given)


class PerFrameGaussianEncoder(GaussianEncoder):
    """LaGS-style encoder: fresh coarse and fine queries every frame, refined by the point transformer.

    The coarse queries come from the coarsest pyramid level; the fine ones from the volume
    ``model.encoder.fine.source_level`` names (:meth:`fine_volume`). ``decode_streams``
    names the streams decoded into Gaussians; without "coarse" the coarse queries still
    take part in the point transformer (they inform the fine ones) but have no head, so
    nothing of them is splatted.
    """

    def __init__(self, cfg: dict, coarse_ch: int, fine_ch: int, num_classes: int, embed_dim: int, grid):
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
        seed = self.seed * 1_000_003 + int(self.calls) if self.training else self.eval_seed
        if self.training:
            self.calls += 1
        return torch.Generator(device=device).manual_seed(seed)

    def fine_volume(self, frame_inputs: FrameInputs) -> torch.Tensor:
        """(B, C, X_l, Y_l, Z_l): the UNet volume (``source_level`` null) or pyramid level ``source_level``."""
        if self.fine_level is None:
            return frame_inputs.volume
        levels = frame_inputs.levels
        if not 0 <= self.fine_level < len(levels):
            raise ValueError(f"model.encoder.fine.source_level = {self.fine_level}, but the pyramid has "
                             f"{len(levels)} levels (0..{len(levels) - 1})")
        return levels[self.fine_level]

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
        return EncoderOutput(gaussians, feats, None, {}, keypoints)


ENCODERS = ("per_frame", "streaming")


def build_encoder(cfg: dict, coarse_ch: int, fine_ch: int, num_classes: int, embed_dim: int, grid,
                  dynamic_classes=()) -> GaussianEncoder:
    """The encoder of ``model.encoder.type``; ``dynamic_classes`` are model class indices (streaming)."""
    kind = cfg["type"]
    if kind == "per_frame":
        return PerFrameGaussianEncoder(cfg, coarse_ch, fine_ch, num_classes, embed_dim, grid)
    if kind == "streaming":
        from .streaming_encoder import StreamingGaussianEncoder

        return StreamingGaussianEncoder(cfg, coarse_ch, fine_ch, num_classes, embed_dim, grid, dynamic_classes)
    raise ValueError(f"model.encoder.type must be one of {ENCODERS}, got {kind!r}")
