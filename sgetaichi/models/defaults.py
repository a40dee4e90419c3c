"""Every model config key with its default: the paper-scale (LaGS, Occ3D-nuScenes) sizes.

Configs are data: a config file overrides some of these keys; the config loader
rejects keys that are not here. ``presets.CPU_TINY`` holds the overrides for the
CPU scale. The LaGS decoder / fusion / tracker / loss options (sigmoid classes and
focal losses, box head, per-layer matching, sliding-window attention, track score
thresholds, the fine queries' source level, the decoded point-transformer layer) default to
the earlier behaviour that ``checkpoints/cpu_tiny.pth`` was trained and scored with;
``configs/_base_/lags_model.yaml`` sets the LaGS values for the paper-scale configs.
"""
from __future__ import annotations

import copy

DEFAULTS = {
    # voxel grid in the ego frame: [x0, y0, z0, x1, y1, z1] metres and voxel size
    "grid": {"pc_range": [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], "voxel_size": 0.4},
    # images arrive RGB in [0, 1]; normalised with these (ImageNet) statistics
    "image": {"mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]},
    # "vovnet99" | "resnet50" | "resnet_tiny"; pretrained: a local checkpoint path or None;
    # widths: stage widths of resnet_tiny only
    "backbone": {"type": "vovnet99", "pretrained": None, "widths": [16, 32, 64, 128], "frozen_bn": False},
    # a file of the image part (backbone, neck, lifting.head, image_sem_head) trained on the images
    # alone by tools/pretrain_image.py; loaded after model.backbone.pretrained; None = off
    "image_pretrained": None,
    # True: the pre-trained image part is not trained further (backbone, neck, the depth branch and the
    # 2D head keep their weights and BatchNorm statistics; the context projection still learns)
    "freeze_image": False,
    "neck": {"channels": 256, "stride": 16},
    # depth_layers: residual blocks in the depth branch (1 = one 3x3 layer shared with the context);
    # oracle_depth: a diagnostic that lifts each cell with a LiDAR return at that return's depth bin
    # (train and test; it reads batch["lidar_depth"], so it is no camera-only model)
    "lifting": {"depth_bins": 92, "depth_min": 1.0, "depth_max": 45.0, "context_channels": 256, "mid_channels": 256,
                "depth_layers": 1, "oracle_depth": False},
    "pyramid": {"blocks": [1, 2, 4], "channels": [32, 64, 96], "strides": [1, 2, 2], "out_channels": 256},
    "encoder": {
        "type": "per_frame",
        "dim": 256,
        "seed": 0,            # training draws: seeded from this and the call count
        "eval_seed": 12345,   # evaluation draws: fixed
        "sampling_backend": "taichi",  # engine.state.sample_new backend: "taichi" | "torch"
        "coarse": {"num_queries": 512, "scale_range": [1.0, 3.0]},
        # source_level: the volume the fine queries are sampled from: null = the UNet's full-resolution
        # output (the earlier behaviour), i = pyramid stage i's output (0 = L0, the finest; LaGS: 0)
        "fine": {"num_queries": 8192, "scale_range": [0.1, 1.5], "source_level": None},
        # the streams decoded into Gaussians and splatted: ["coarse", "fine"] (LaGS, the earlier
        # behaviour) or ["fine"] (the authors' SGE configs: the coarse queries still run through the
        # point transformer beside the fine ones, but are not decoded, splatted or rendered)
        "decode_streams": ["coarse", "fine"],
        # attention: "blocks" (consecutive windows of `window` serialised tokens) | "sliding"
        # (each token sees |i - j| <= window / 2, LaGS); decode_layer: the layer whose output the
        # Gaussian heads read (-1 = the last, the earlier behaviour; LaGS: -2; later layers are not run)
        "point_transformer": {"layers": 4, "dim": 256, "heads": 8, "window": 1024, "curve": "hilbert",
                              "curve_depth": 8, "deform_points": 8, "deform_radius_m": 2.0, "ffn_ratio": 4.0,
                              "attention": "blocks", "decode_layer": -1},
        # SGE (type "streaming"): the fine stream persists in K = fine.num_queries slots
        "streaming": {
            "num_new": 2048,          # M: at least this many fresh queries per frame (<= K - M carried)
            "emc": "feature_aware",   # ego-motion compensation: "none" | "geometric" | "feature_aware"
            # survivors: "multinomial" M(r) | "opacity" M(alpha) | "topk" top-k(r) | "multinomial_acc" M(r_acc)
            "policy": "multinomial",
            "lam": 0.8, "lam_dist": 20.0, "lam_dyn": 0.9,   # confidence gain, its range (m), dynamic decay
            "tau_rho": 0.01, "tau_alpha": 0.01,             # eligibility thresholds
            "region": None,            # survivors' box [x0, y0, z0, x1, y1, z1] m; None: grid + region_margin
            "region_margin": [1.0, 1.0],  # [xy, z] m: Occ3D's V_p = [-41, -41, -2, 41, 41, 6.4]
            "beta": 0.0,               # density-aware sampling ||f|| exp(-beta d) (the paper tries 2 and 5)
            "state_backend": "taichi",  # engine.state backend: "taichi" | "torch"
            # a LayerNorm on each carried feature before it re-enters the point transformer (not in
            # the paper: the carried feature is the transformer's residual stream, whose norm grows
            # with every frame a slot survives; docs/sge.md, "Carried features"). False: as before.
            "carry_norm": False,
        },
    },
    "splat": {"mode": "probabilistic", "scale_multiplier": 3.0, "min_radius": 1, "backend": "taichi",
              "embed_dim": 256},
    # volume: the decoder and the voxel head read the splatted Gaussians beside this frame's dense UNet
    # volume (True: LaGS, the earlier behaviour) or the splatted Gaussians alone (False: SGE's overview,
    # the Gaussians "converted into a dense 3D feature volume ... which serves as input to the decoder")
    "fusion": {"channels": 256, "mid_channels": 64, "volume": True},
    # box_head: a 10-d box per instance query and layer, box-driven reference points (mask_decoder.py);
    # class_prior: initial class probability of a sigmoid (focal) class head, null = default init;
    # streams: "joint" (one self-attention over all queries) | "separate" (per stream + cross-attention
    # to the other stream); keypoint_attention: cross-attention to the coarse Gaussians (LaGS: separate, on)
    "decoder": {"layers": 4, "dim": 256, "heads": 8, "instance_queries": 500, "semantic_queries": 100,
                "deform_points": 8, "deform_radius_m": 2.0, "ffn_ratio": 4.0, "box_head": False,
                "class_prior": None, "streams": "joint", "keypoint_attention": False},
    # stuff_label: "owner" (the owning query's class) or "sum" (semantic inference, see panoptic.py);
    # class_activation: "softmax" | "sigmoid"; overlap_threshold: 0 = off (LaGS: sigmoid, 0.2, 0.5, on);
    # semantics: "queries" (classes and occupancy from the queries' masks, LaGS) | "voxel_head" (from the
    # per-voxel head of loss.voxel_semantic_weight; the instance queries give the thing voxels' ids)
    "panoptic": {"score_threshold": 0.3, "mask_threshold": 0.5, "stuff_label": "owner",
                 "class_activation": "softmax", "overlap_threshold": 0.0, "semantics": "queries"},
    # a track starts above new_score, is seen above record_score, is written out above
    # output_score and ends after more than max_missed unseen frames (tracker.py); the
    # zeros keep the plain detected-or-not life cycle (LaGS: 0.4 / 0.4 / 0.2, 7)
    "tracker": {"max_missed": 3, "new_score": 0.0, "record_score": 0.0, "output_score": 0.0},
    "loss": {
        # decoder set losses (set_losses.py); the weights are the instance queries' and, where
        # semantic.* is null, the semantic queries' too (LaGS: instance class 2 / mask BCE 100
        # with positives x8 / Dice 5, semantic 2 / 5 / 5, box 0.25, class_loss focal)
        "class_weight": 2.0, "mask_weight": 5.0, "dice_weight": 5.0, "no_object_weight": 0.1,
        "class_loss": "ce", "focal_alpha": 0.25, "focal_gamma": 2.0,  # "ce" (softmax) | "focal" (sigmoid)
        "mask_pos_weight": 1.0,  # BCE weight of the positive points of instance masks
        # weight of a matched thing segment in the class, mask and Dice terms (1 = unweighted, as LaGS)
        "decoder_thing_weight": 1.0,
        "box_weight": 0.25,      # box L1 (only with model.decoder.box_head)
        "semantic": {"class_weight": None, "mask_weight": None, "dice_weight": None},
        # matching costs; class_cost "prob" (-softmax) | "focal"; box: L1 cost weight (0 = off);
        # per_layer: match every decoder layer on its own predictions (else the last layer's
        # assignment supervises all) (LaGS: focal 2 / mask 1 / Dice 1 / box 0.25, per layer)
        "matcher": {"class": 2.0, "mask": 5.0, "dice": 5.0, "class_cost": "prob", "box": 0.0, "per_layer": False},
        "num_points": 12544, "occupied_point_fraction": 0.5,
        # of the occupied points, the share drawn segment-balanced (an ablation, off: over-sampled
        # positives make every mask too wide; docs/results_levers.md, "Earlier single changes")
        "balanced_point_fraction": 0.0,
        "gaussian_semantic_weight": 10.0, "free_weight": 0.25,
        # weight of thing-class voxels in the dense losses (gauss_sem, voxel_sem); 1 = unweighted, as LaGS
        "thing_weight": 1.0,
        # an auxiliary 2D class loss on the neck features, targets = LiDAR returns looked up in the
        # voxel labels (image_semantics.py); 0 = off, as LaGS
        "image_semantic_weight": 0.0,
        "depth_weight": 1.0,
        # weight, in the depth loss, of the cells whose LiDAR return lies in a thing voxel (1 = unweighted)
        "depth_thing_weight": 1.0,
        # an auxiliary per-voxel cross-entropy on the fused volume (a 1x1x1 head; free
        # weighted by free_weight): 0 = off, as LaGS
        "voxel_semantic_weight": 0.0,
        "use_camera_mask": True,  # count only voxels the dataset's mask_camera marks visible
        # the voxels the dense and decoder losses count (loss_region.py): "camera" (this frame's
        # mask_camera, or every voxel with use_camera_mask false: the earlier behaviour) | "observed"
        # (the union of the clip's camera masks up to this frame, warm-up frames included, each moved
        # into this frame's ego frame) | "all" (every voxel). Evaluation always scores eval.mask.
        "region": "camera",
        # the streaming encoder's own losses (the per-frame encoder has none): depth splatting
        # against LiDAR (trains opacity to mean visibility), FoV, consistency (an ablation),
        # the accuracy head of the M(r_acc) policy
        "depth_splat_weight": 1.0, "fov_weight": 0.1, "consistency_weight": 0.0, "accuracy_weight": 1.0,
        "seed": 0,
    },
}


def merge(defaults: dict, overrides: dict, path: str = "model") -> dict:
    """A deep copy of ``defaults`` with ``overrides`` applied; unknown keys raise ``KeyError``."""
    out = copy.deepcopy(defaults)
    for k, v in (overrides or {}).items():
        if k not in out:
            raise KeyError(f"unknown config key {path}.{k}; known: {sorted(out)}")
        if isinstance(out[k], dict):
            if not isinstance(v, dict):
                raise TypeError(f"config key {path}.{k} must be a mapping, got {type(v).__name__}")
            out[k] = merge(out[k], v, f"{path}.{k}")
        else:
            out[k] = copy.deepcopy(v)
    return out
