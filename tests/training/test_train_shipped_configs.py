"""Every shipped config validates against the real model defaults and build_dataset's signature."""
from pathlib import Path

import pytest

from sgetaichi.config import data_kwargs, load_config
from sgetaichi.classes import get_table
from sgetaichi.models import CPU_TINY, DEFAULTS, build_model, merge

REPO = Path(__file__).resolve().parents[2]
CONFIGS = sorted((REPO / "configs").glob("*.yaml"))


def test_configs_exist():
    names = {p.name for p in CONFIGS}
    assert {"cpu_tiny.yaml", "lags_nusc_r50.yaml", "lags_nusc_vov99.yaml", "lags_waymo_r50.yaml"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_config_validates(path):
    cfg = load_config(path)
    assert data_kwargs(cfg, "val")["split"] == "val" and data_kwargs(cfg, "train")["split"] == "train"
    assert cfg["train"]["optimizer"]["weight_decay"] == 0.01 and cfg["train"]["grad_clip"] == 35.0


def test_paper_scale_configs_follow_lags():
    for name, backbone, size, fmt in [("lags_nusc_vov99", "vovnet99", [320, 800], "nuscenes"),
                                      ("lags_nusc_r50", "resnet50", [320, 800], "nuscenes"),
                                      ("lags_waymo_r50", "resnet50", [256, 704], "waymo")]:
        cfg = load_config(CONFIGS[0].parent / f"{name}.yaml")
        assert cfg["model"]["backbone"]["type"] == backbone and cfg["data"]["image_size"] == size
        assert cfg["data"]["format"] == fmt
        opt = cfg["train"]["optimizer"]
        assert (opt["lr"], opt["backbone_lr"]) == (2e-4, 2e-5)
        assert cfg["model"]["encoder"]["fine"]["num_queries"] == 8192


def test_cpu_tiny_is_the_model_preset():
    """The preset is the architecture; the config adds the pre-trained image part, which ships."""
    cfg = load_config(CONFIGS[0].parent / "cpu_tiny.yaml")
    assert {**cfg["model"], "image_pretrained": None} == merge(DEFAULTS, CPU_TINY)
    init = REPO / cfg["model"]["image_pretrained"]
    assert init.is_file(), f"{init} is not in the repository"
    from sgetaichi.models.image_pretrained import load_image_part

    load_image_part(build_model(CPU_TINY, get_table("occ3d_nuscenes")), init)   # it fits the preset
