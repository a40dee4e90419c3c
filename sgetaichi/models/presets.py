"""Overrides of ``DEFAULTS`` for named scales (copy into configs/*.yaml as the model section).

CPU_TINY trains on 2 CPU cores: images ~384x168 (features at stride 8), a 100x100x8 grid at 0.8 m,
64-channel features, 128 coarse + 1024 fine queries (the fine ones decoded into Gaussians),
2 point-transformer layers, 2 decoder layers with 48 instance queries; the losses over the
clip's observed voxels.
"""
from __future__ import annotations

CPU_TINY = {
    "grid": {"pc_range": [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], "voxel_size": 0.8},
    "backbone": {"type": "resnet_tiny", "widths": [16, 32, 64, 128]},
    "neck": {"channels": 64, "stride": 8},
    "lifting": {"depth_bins": 32, "depth_min": 1.0, "depth_max": 45.0, "context_channels": 32, "mid_channels": 64},
    "pyramid": {"blocks": [1, 1, 1], "channels": [16, 32, 48], "strides": [1, 2, 2], "out_channels": 48},
    "encoder": {
        "dim": 64,
        "coarse": {"num_queries": 128},
        "fine": {"num_queries": 1024},
        "point_transformer": {"layers": 2, "dim": 64, "heads": 4, "window": 256, "deform_points": 4, "ffn_ratio": 2.0},
        # the fine stream alone is decoded (the authors' SGE configs): the coarse one, fresh each
        # frame, would be a second path around SGE's carried state
        "decode_streams": ["fine"],
    },
    "splat": {"embed_dim": 32},
    "fusion": {"channels": 64, "mid_channels": 16},
    "decoder": {"layers": 2, "dim": 64, "heads": 4, "instance_queries": 48, "semantic_queries": 16,
                "deform_points": 4, "ffn_ratio": 2.0},
    # region "observed": the dense and decoder losses count the voxels some frame of the clip saw
    # (moved by the ego poses), which rewards what the carried state remembers (docs/results_state.md)
    "loss": {"num_points": 4096, "voxel_semantic_weight": 5.0, "thing_weight": 5.0, "image_semantic_weight": 1.0,
             "region": "observed"},
    "panoptic": {"semantics": "voxel_head"},
}

PRESETS = {"cpu_tiny": CPU_TINY}
