"""The model config's cross-key rules: what no single key's type can say, each checked once.

:func:`check_model_config` runs when the model is built (``OccupancyModel.__init__``), before
any part exists; the parts then trust the config and check nothing of it again. The per-key
types and ranges of a config file are :data:`sgetaichi.config.RULES` (checked when the file is
loaded); the rules here tie keys together, or read the sizes of another section. Every
message names the key and what it must be.
"""
from __future__ import annotations

import math

from .encoders.per_frame import DECODE_STREAMS
from .loss_region import check_region
from .motion_compensation import EMC_MODES
from .panoptic import SEMANTICS


def check_model_config(cfg: dict) -> None:
    """Raise ValueError naming the key where a rule of the (merged) model config ``cfg`` fails."""
    if cfg["neck"]["stride"] not in (8, 16):
        raise ValueError(f"model.neck.stride must be 8 or 16 (the neck fuses the backbone maps from that "
                         f"stride to 32), got {cfg['neck']['stride']!r}")
    check_encoder_config(cfg["encoder"], cfg["pyramid"])
    lc = cfg["loss"]
    check_region(lc["region"])
    if lc["region"] == "observed" and not lc["use_camera_mask"]:
        raise ValueError("model.loss.region = observed is a union of camera masks, but model.loss.use_camera_mask "
                         "= false counts every voxel: set model.loss.region = all instead")
    semantics = cfg["panoptic"]["semantics"]
    if semantics not in SEMANTICS:
        raise ValueError(f"model.panoptic.semantics must be one of {SEMANTICS}, got {semantics!r}")
    if semantics == "voxel_head" and lc["voxel_semantic_weight"] <= 0:
        raise ValueError("model.panoptic.semantics = voxel_head reads the per-voxel head, which exists only with "
                         "model.loss.voxel_semantic_weight > 0")
    if cfg.get("freeze_image") and not lc["image_semantic_weight"] > 0:
        raise ValueError("model.freeze_image needs the 2D class head of the pre-trained image part: "
                         "set model.loss.image_semantic_weight > 0")


def check_encoder_config(ec: dict, pyramid: dict) -> None:
    """The ``model.encoder`` rules (``pyramid``: the ``model.pyramid`` section the fine source indexes)."""
    if ec["point_transformer"]["dim"] != ec["dim"]:
        raise ValueError("model.encoder.point_transformer.dim must equal model.encoder.dim")
    level, chans = ec["fine"].get("source_level"), list(pyramid["channels"])
    if level is not None and (isinstance(level, bool) or not isinstance(level, int) or not 0 <= level < len(chans)):
        raise ValueError(f"model.encoder.fine.source_level must be null (the UNet's full-resolution volume) or "
                         f"a pyramid level 0..{len(chans) - 1} (0 = L0, the finest), got {level!r}")
    # the streaming encoder's slots live on the grid's voxels: its fine source must be at stride 1
    stride = 1 if level is None else math.prod(pyramid["strides"][:level + 1])
    if ec["type"] == "streaming" and stride != 1:
        raise ValueError(f"model.encoder.fine.source_level = {level} is a pyramid level at stride {stride}; the "
                         "streaming encoder samples its slots on the grid's voxels and needs a stride-1 source "
                         "(null, or a level at stride 1)")
    given = list(ec.get("decode_streams", DECODE_STREAMS))
    if "fine" not in given or len(set(given)) != len(given) or not set(given) <= set(DECODE_STREAMS):
        raise ValueError("model.encoder.decode_streams must be [coarse, fine] or [fine] (the fine stream is "
                         f"always decoded: it is the one the streaming encoder carries), got {given!r}")
    if ec["type"] == "streaming":
        check_streaming_config(ec["streaming"], int(ec["fine"]["num_queries"]))


def check_streaming_config(s: dict, k: int) -> None:
    """The ``model.encoder.streaming`` rules (``k``: the fine budget K); the state constants
    (lam, tau, policy, beta) are checked by ``engine.state.StateConfig`` when the encoder is built."""
    m = int(s["num_new"])
    if not 0 < m <= k:
        raise ValueError(f"model.encoder.streaming.num_new (M = {m}) must lie in 1..K where "
                         f"K = model.encoder.fine.num_queries = {k}")
    if s["emc"] not in EMC_MODES:
        raise ValueError(f"model.encoder.streaming.emc must be one of {EMC_MODES}, got {s['emc']!r}")
    region, margin = s["region"], s["region_margin"]
    if region is None:
        if len(margin) != 2 or not all(float(v) >= 0 for v in margin):
            raise ValueError(f"model.encoder.streaming.region_margin must be [xy, z] metres >= 0, got {margin!r}")
    else:
        box = [float(v) for v in region]
        if len(box) != 6 or not all(box[i] < box[i + 3] for i in range(3)):
            raise ValueError(f"model.encoder.streaming.region must be [x0, y0, z0, x1, y1, z1] with x0 < x1, "
                             f"y0 < y1, z0 < z1 (metres), got {region!r}")


__all__ = ["check_model_config", "check_encoder_config", "check_streaming_config"]
