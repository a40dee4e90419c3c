"""Each paper-scale config (configs/lags_*.yaml, configs/sge_*.yaml) builds its model and runs one training
step on the CPU (SGE: after a warm-up frame, so the step carries a state).

Kept fast by shrinking only what sets the cost, not the architecture: images at 1/5 of
the configured size, a 12.8 m x 12.8 m patch of the grid (same 0.4 m voxels and height),
1024 fine Gaussians and 2048 loss points (about 12 s of one core per config); backbones, widths, the 500 + 100 decoder
queries, the box head, sliding-window attention and the LaGS losses stay as configured.
"""
import math
from pathlib import Path

import pytest
import torch

from sgetaichi.config import load_config
from sgetaichi.models import build_model

from synthetic import TABLE, cam_to_ego

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
PAPER = sorted(p.stem for p in CONFIGS.glob("lags_*.yaml"))
SGE = sorted(p.stem for p in CONFIGS.glob("sge_*.yaml"))


def test_paper_configs_carry_the_lags_settings():
    assert PAPER == ["lags_nusc_r50", "lags_nusc_vov99", "lags_waymo_r50"]
    assert SGE == ["sge_nusc_r50", "sge_nusc_vov99", "sge_waymo_r50"]
    for name in PAPER + SGE:
        m = load_config(CONFIGS / f"{name}.yaml")["model"]
        assert m["tracker"] == {"max_missed": 7, "new_score": 0.4, "record_score": 0.4, "output_score": 0.2}
        p = m["panoptic"]
        assert (p["class_activation"], p["score_threshold"], p["mask_threshold"]) == ("sigmoid", 0.2, 0.5)
        assert p["overlap_threshold"] > 0
        d = m["decoder"]
        assert (d["instance_queries"], d["semantic_queries"], d["box_head"]) == (500, 100, True)
        assert (d["streams"], d["keypoint_attention"]) == ("separate", True)
        lc = m["loss"]
        assert (lc["class_loss"], lc["class_weight"], lc["mask_weight"], lc["mask_pos_weight"], lc["dice_weight"],
                lc["box_weight"]) == ("focal", 2.0, 100.0, 8.0, 5.0, 0.25)
        assert lc["semantic"] == {"class_weight": 2.0, "mask_weight": 5.0, "dice_weight": 5.0}
        assert lc["gaussian_semantic_weight"] == 10.0 and lc["use_camera_mask"]
        assert lc["matcher"] == {"class": 2.0, "mask": 1.0, "dice": 1.0, "box": 0.25, "class_cost": "focal",
                                 "per_layer": True}
        pt = m["encoder"]["point_transformer"]
        assert (pt["attention"], pt["window"], pt["curve"]) == ("sliding", 1024, "hilbert")
        # fine queries from pyramid level L0, Gaussians decoded from the second-to-last layer
        assert (m["encoder"]["fine"]["source_level"], pt["decode_layer"], pt["layers"]) == (0, -2, 4)


def _batch(shape, h, w, n):
    sem = torch.full((1, *shape), TABLE.free_class)
    sem[..., 0] = TABLE.id_of("driveable_surface")
    inst = torch.zeros((1, *shape), dtype=torch.long)
    x, y = shape[0] // 2 + 3, shape[1] // 2
    sem[:, x:x + 4, y:y + 3, 1:4], inst[:, x:x + 4, y:y + 3, 1:4] = TABLE.id_of("car"), 1
    k = torch.tensor([[w / 2.0, 0, w / 2.0], [0, w / 2.0, h / 2.0], [0, 0, 1.0]])
    yaws = [2 * math.pi * i / n for i in range(n)]
    g = torch.Generator().manual_seed(0)
    return {"images": torch.rand(1, n, 3, h, w, generator=g), "intrinsics": k.expand(1, n, 3, 3).clone(),
            "cam_to_ego": torch.stack([cam_to_ego(a) for a in yaws]).float()[None],
            "ego_motion": torch.eye(4, dtype=torch.float64)[None], "is_first": torch.ones(1, dtype=torch.bool),
            "semantics": sem, "instances": inst, "mask_camera": torch.ones((1, *shape), dtype=torch.bool),
            "lidar_depth": torch.rand(1, n, h, w, generator=g) * 40}


def test_sge_configs_are_the_lags_configs_with_the_papers_budget_and_warm_up():
    for name in SGE:
        cfg = load_config(CONFIGS / f"{name}.yaml")
        base = load_config(CONFIGS / f"{name.replace('sge_', 'lags_')}.yaml")
        enc = cfg["model"]["encoder"]
        assert (enc["type"], enc["fine"]["num_queries"], enc["streaming"]["num_new"]) == ("streaming", 8192, 2048)
        assert enc["streaming"]["emc"] == "feature_aware" and enc["streaming"]["policy"] == "multinomial"
        assert cfg["model"]["loss"]["depth_splat_weight"] == 1.0 and cfg["model"]["loss"]["fov_weight"] == 0.1
        assert cfg["train"]["single"]["warmup_frames"] == 7                       # f1p7
        assert (cfg["train"]["multi"]["warmup_frames"], cfg["train"]["multi"]["clip_len"]) == (5, 3)   # f3p5
        # everything else is the per-frame baseline's
        for key in ("backbone", "decoder", "panoptic", "tracker", "grid", "splat", "fusion"):
            assert cfg["model"][key] == base["model"][key], key
        assert cfg["data"] == base["data"]


@pytest.mark.parametrize("name", PAPER + SGE)
def test_paper_config_trains_one_step_on_the_cpu(name):
    cfg = load_config(CONFIGS / f"{name}.yaml")
    mc = cfg["model"]
    lo, hi = mc["grid"]["pc_range"][2], mc["grid"]["pc_range"][5]
    mc["grid"]["pc_range"] = [-6.4, -6.4, lo, 6.4, 6.4, hi]
    mc["encoder"]["fine"]["num_queries"] = 1024
    mc["encoder"]["streaming"]["num_new"] = 256   # K / 4, as 2048 / 8192
    mc["loss"]["num_points"] = 2048
    torch.manual_seed(0)
    model = build_model(mc, TABLE)
    model.train()
    h, w = (s // 5 // 32 * 32 for s in cfg["data"]["image_size"])
    n = 5 if cfg["data"]["format"] == "waymo" else 6
    batch = _batch(model.grid.shape, h, w, n)
    state = None
    if mc["encoder"]["type"] == "streaming":
        state = model.warmup(batch)
        batch["is_first"] = torch.zeros(1, dtype=torch.bool)
    out, state = model(batch, state)
    sge = state.encoder is not None
    if sge:
        assert state.encoder.stats[0]["kept"] > 0
    losses, state = model.losses(out, batch, state)
    assert {"loss_cls", "loss_mask", "loss_dice", "loss_box", "loss_gauss_sem", "loss_depth"} <= set(losses)
    assert sge == ("loss_depth_splat" in losses and "loss_fov" in losses)
    assert all(bool(torch.isfinite(v)) for v in losses.values())
    losses["loss"].backward()
    unused = [k for k, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert unused == []
    assert all(bool(torch.isfinite(p.grad).all()) for p in model.parameters() if p.grad is not None)
    # inference on this frame's outputs: sigmoid fusion with the overlap filter, then the tracker
    pred, state = model.predict(out, state)
    assert pred["semantics"].shape == pred["instances"].shape == (1, *model.grid.shape)
    assert state.boxes.shape == (1, 500, 10)
