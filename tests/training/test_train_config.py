"""Config loading: _base_ inheritance, key=value overrides, validation against the defaults."""
import textwrap

import pytest

from sgetaichi.config import ConfigError, data_kwargs, load_config

import training_double as d


def write(path, text):
    path.write_text(textwrap.dedent(text))
    return path


def load(path, *overrides):
    return load_config(path, overrides, model_defaults=d.DEFAULTS, build_dataset=d.build_dataset)


@pytest.fixture
def base_dir(tmp_path):
    (tmp_path / "_base_").mkdir()
    write(tmp_path / "_base_" / "data.yaml", """
        data: {format: nuscenes, root: data/x, image_size: [32, 16], val: {num_scenes: 1}}
    """)
    write(tmp_path / "_base_" / "schedule.yaml", """
        train:
          optimizer: {lr: 1.0e-3}
          single: {epochs: 3, augment: {flip_prob: 0.0}}
          multi: {clip_len: 4}
    """)
    write(tmp_path / "exp.yaml", """
        _base_: [_base_/data.yaml, _base_/schedule.yaml]
        model: {hidden: 3, memory: {decay: 0.9}}
        train: {single: {epochs: 5}}
    """)
    write(tmp_path / "ablation.yaml", """
        _base_: exp.yaml
        data: {image_size: [64, 32]}
        train: {multi: {enabled: false}}
    """)
    return tmp_path


def test_inheritance_merges_dicts_and_replaces_values(base_dir):
    cfg = load(base_dir / "ablation.yaml")
    assert cfg["data"]["image_size"] == [64, 32]               # list replaced whole
    assert cfg["data"]["root"] == "data/x"                      # from two levels up
    assert cfg["train"]["optimizer"]["lr"] == 1e-3             # base value
    assert cfg["train"]["optimizer"]["backbone_lr"] == 2e-5    # default filled in
    assert cfg["train"]["single"]["epochs"] == 5               # child overrides base
    assert cfg["train"]["single"]["augment"] == {"flip_prob": 0.0, "max_rotation_deg": 5.0}
    assert cfg["train"]["multi"]["clip_len"] == 4 and cfg["train"]["multi"]["enabled"] is False
    assert cfg["model"] == {"hidden": 3, "dropout": 0.1, "memory": {"decay": 0.9}}
    assert cfg["eval"]["mask"] == "camera"


def test_overrides_are_typed_by_yaml(base_dir):
    cfg = load(base_dir / "exp.yaml", "train.optimizer.lr=1e-4", "data.image_size=[8, 4]",
               "train.single.max_iters=7", "train.ema.enabled=true", "train.grad_clip=null",
               "model.memory.decay=0.25", "data.val.num_scenes=2")
    assert cfg["train"]["optimizer"]["lr"] == 1e-4 and isinstance(cfg["train"]["optimizer"]["lr"], float)
    assert cfg["data"]["image_size"] == [8, 4]
    assert cfg["train"]["single"]["max_iters"] == 7
    assert cfg["train"]["ema"]["enabled"] is True
    assert cfg["train"]["grad_clip"] is None
    assert cfg["model"]["memory"]["decay"] == 0.25
    assert data_kwargs(cfg, "val")["num_scenes"] == 2


def test_data_kwargs_per_split(base_dir):
    cfg = load(base_dir / "exp.yaml")
    train, val = data_kwargs(cfg, "train"), data_kwargs(cfg, "val")
    assert train["split"] == "train" and val["split"] == "val"
    assert train["num_scenes"] == 3 and val["num_scenes"] == 1
    assert train["root"] == val["root"] == "data/x"
    d.build_dataset(**val)   # every key is a parameter of build_dataset


@pytest.mark.parametrize("override, path", [
    ("train.optimizer.lrr=1", "train.optimizer.lrr"),
    ("train.single.augment.flip=1", "train.single.augment.flip"),
    ("model.memory.decayy=1", "model.memory.decayy"),
    ("model.hiden=2", "model.hiden"),
    ("data.imagesize=1", "data.imagesize"),
    ("data.val.roott=1", "data.val.roott"),
    ("eval.maks=lidar", "eval.maks"),
    ("trian.lr=1", "trian"),
])
def test_unknown_key_names_full_path(base_dir, override, path):
    with pytest.raises(ConfigError, match=f"unknown config key '{path}'"):
        load(base_dir / "exp.yaml", override)


def test_unknown_key_in_file_names_file_and_path(base_dir):
    bad = write(base_dir / "bad.yaml", """
        _base_: exp.yaml
        train: {schedule: {warmup: 3}}
    """)
    with pytest.raises(ConfigError) as e:
        load(bad)
    assert "bad.yaml" in str(e.value) and "'train.schedule.warmup'" in str(e.value)


def test_malformed_inputs_raise_clear_errors(base_dir):
    with pytest.raises(ConfigError, match="not found: .*nope.yaml"):
        load(base_dir / "nope.yaml")
    bad_yaml = write(base_dir / "broken.yaml", "train: {single: [\n")
    with pytest.raises(ConfigError, match="broken.yaml is not valid YAML"):
        load(bad_yaml)
    with pytest.raises(ConfigError, match="section.key=value"):
        load(base_dir / "exp.yaml", "train.lr")
    with pytest.raises(ConfigError, match="'train.optimizer.lr' must be a number"):
        load(base_dir / "exp.yaml", "train.optimizer.lr=fast")
    with pytest.raises(ConfigError, match="data.root is required"):
        load(write(base_dir / "noroot.yaml", "data: {format: nuscenes}\n"))
    write(base_dir / "a.yaml", "_base_: b.yaml\n")
    write(base_dir / "b.yaml", "_base_: a.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load(base_dir / "a.yaml")
