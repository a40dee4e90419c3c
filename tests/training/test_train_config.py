"""Config loading: _base_ inheritance, key=value overrides, validation against the defaults."""
import re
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
    assert cfg["train"]["single"]["augment"] == {"flip_prob": 0.0, "max_rotation_deg": 5.0, "image_rescale": None}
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


# ------------------------------------------------------------- value type checks
from sgetaichi.config import check_value  # noqa: E402


@pytest.mark.parametrize("override, key, must", [
    ("train.batch_size=1.5", "train.batch_size", "an integer >= 1, got 1.5"),
    ("train.batch_size=0", "train.batch_size", "an integer >= 1, got 0"),
    ("train.batch_size=true", "train.batch_size", "an integer >= 1, got True"),
    ("train.single.max_iters=-5", "train.single.max_iters", "an integer >= 1 or null, got -5"),
    ("train.multi.max_iters=2.5", "train.multi.max_iters", "an integer >= 1 or null, got 2.5"),
    ("train.optimizer.lr=-1", "train.optimizer.lr", "a number > 0, got -1"),
    ("train.optimizer.lr=.nan", "train.optimizer.lr", "a number > 0, got nan"),
    ("train.single.enabled=\"false\"", "train.single.enabled", "true or false, got the string 'false'"),
    ("train.ema.enabled=1", "train.ema.enabled", "true or false, got 1"),
    ("train.num_threads=0", "train.num_threads", "an integer >= 1 or null, got 0"),
    ("train.num_threads=two", "train.num_threads", "an integer >= 1 or null, got the string 'two'"),
    ("train.grad_clip=0", "train.grad_clip", "a number > 0 or null, got 0"),
    ("train.amp=fp16", "train.amp", "one of 'auto', 'bf16', 'none', got 'fp16'"),
    ("train.optimizer.betas=[0.9]", "train.optimizer.betas", "a list of 2 numbers"),
    ("train.single.augment.flip_prob=2", "train.single.augment.flip_prob", "a number >= 0 and <= 1, got 2"),
    ("train.multi.clip_len=0", "train.multi.clip_len", "an integer >= 1, got 0"),
    ("train.keep_checkpoints=-1", "train.keep_checkpoints", "an integer >= 0, got -1"),
    ("train.nonfinite.action=ignore", "train.nonfinite.action", "one of 'stop', 'skip'"),
    ("eval.max_scenes=0", "eval.max_scenes", "an integer >= 1 or null, got 0"),
    ("eval.mask=all", "eval.mask", "one of 'camera', 'lidar', 'none'"),
    ("model.hidden=[6]", "model.hidden", "an integer, got [6]"),
    ("data.val.num_scenes=1.5", "data.val.num_scenes", "an integer, got 1.5"),
    ("data.image_size=[32]", "data.image_size", "a list of 2 integers (each >= 1) or null, got [32]"),
    ("data.root=3", "data.root", "a string, got 3"),
])
def test_wrong_value_types_name_the_key_and_what_it_must_be(base_dir, override, key, must):
    with pytest.raises(ConfigError, match=re.escape(f"config key '{key}' must be {must}")):
        load(base_dir / "exp.yaml", override)


def test_wrong_value_in_a_file_names_the_file_and_key(base_dir):
    bad = write(base_dir / "bad_bool.yaml", """
        _base_: exp.yaml
        train: {multi: {enabled: "false"}}
    """)
    with pytest.raises(ConfigError, match=r"bad_bool.yaml: config key 'train.multi.enabled' must be true or false"):
        load(bad)


def test_model_grid_voxel_size_must_be_a_number(base_dir):
    from sgetaichi.models import DEFAULTS

    path = write(base_dir / "grid.yaml", """
        _base_: _base_/data.yaml
        model: {grid: {voxel_size: [0.8]}}
    """)
    with pytest.raises(ConfigError, match=r"'model.grid.voxel_size' must be a number > 0, got \[0.8\]"):
        load_config(path, (), model_defaults=DEFAULTS, build_dataset=d.build_dataset)
    with pytest.raises(ConfigError, match=r"'model.grid.pc_range' must be a list of 6 numbers"):
        load_config(base_dir / "_base_" / "data.yaml", ("model.grid.pc_range=[0, 0, 0]",), model_defaults=DEFAULTS,
                    build_dataset=d.build_dataset)
    with pytest.raises(ConfigError, match=r"'model.backbone.pretrained' must be a string or null, got 3"):
        load_config(base_dir / "_base_" / "data.yaml", ("model.backbone.pretrained=3",), model_defaults=DEFAULTS,
                    build_dataset=d.build_dataset)


def test_accepted_values_keep_their_meaning(base_dir):
    cfg = load(base_dir / "exp.yaml", "train.optimizer.lr=1", "train.grad_clip=null", "train.num_threads=2",
               "train.single.max_iters=null", "train.optimizer.betas=[0, 0.5]", "data.image_size=null")
    assert cfg["train"]["optimizer"]["lr"] == 1.0 and isinstance(cfg["train"]["optimizer"]["lr"], float)
    assert cfg["train"]["grad_clip"] is None and cfg["train"]["num_threads"] == 2
    assert cfg["train"]["optimizer"]["betas"] == [0.0, 0.5]
    assert all(isinstance(b, float) for b in cfg["train"]["optimizer"]["betas"])
    assert cfg["data"]["image_size"] is None


def test_null_default_without_a_rule_takes_anything():
    assert check_value("model.some_new_key", {"a": 1}, None) == {"a": 1}
    assert check_value("model.some_new_key", "x", None) == "x"
    with pytest.raises(ConfigError, match="'train.num_threads' must be an integer >= 1 or null"):
        check_value("train.num_threads", 1.5, None)   # null default, but a declared type


SGE_TINY = __import__("pathlib").Path(__file__).resolve().parents[2] / "configs" / "cpu_tiny_sge.yaml"


@pytest.mark.parametrize("override, value", [
    ("model.fusion.volume=false", False), ("model.loss.region=camera", "camera"), ("model.loss.region=all", "all"),
    ("model.encoder.decode_streams=[coarse, fine]", ["coarse", "fine"]), ("train.single.warmup_frames=7", 7),
    ("train.multi.warmup_frames=5", 5), ("train.multi.clip_len=3", 3)])
def test_the_sge_ablation_keys_take_their_values(override, value):
    cfg = load_config(SGE_TINY, [override])
    node = cfg
    for part in override.split("=")[0].split("."):
        node = node[part]
    assert node == value


def test_the_sge_ablation_keys_default_to_the_earlier_behaviour_and_the_cpu_configs_set_recipe_r():
    from sgetaichi.config import TRAIN_DEFAULTS
    from sgetaichi.models import DEFAULTS

    assert DEFAULTS["fusion"]["volume"] is True and DEFAULTS["loss"]["region"] == "camera"
    assert DEFAULTS["encoder"]["decode_streams"] == ["coarse", "fine"]
    assert TRAIN_DEFAULTS["single"]["warmup_frames"] == 0 and TRAIN_DEFAULTS["multi"]["warmup_frames"] == 0
    # configs/cpu_tiny*.yaml: recipe R of docs/results_state.md, the same for both encoders
    for path in (SGE_TINY, SGE_TINY.parent / "cpu_tiny.yaml"):
        cfg = load_config(path)
        m, t = cfg["model"], cfg["train"]
        assert m["fusion"]["volume"] is True and m["loss"]["region"] == "observed", path
        assert m["encoder"]["decode_streams"] == ["fine"] and t["single"]["warmup_frames"] == 2, path
        assert (t["single"]["max_iters"], t["multi"]["max_iters"], t["multi"]["clip_len"],
                t["multi"]["warmup_frames"]) == (1100, 80, 2, 2), path


@pytest.mark.parametrize("override, message", [
    ("model.fusion.volume=maybe", r"'model.fusion.volume' must be true or false, got the string 'maybe'"),
    ("model.fusion.volume=1", r"'model.fusion.volume' must be true or false"),
    ("model.loss.region=seen", r"'model.loss.region' must be one of 'camera', 'observed', 'all', got 'seen'"),
    ("model.encoder.decode_streams=[medium]", r"'model.encoder.decode_streams' must be a list of 1 or more distinct "
                                              r"items, each one of 'coarse', 'fine'"),
    ("model.encoder.decode_streams=[fine, fine]", r"'model.encoder.decode_streams' must be a list"),
    ("model.encoder.decode_streams=[]", r"'model.encoder.decode_streams' must be a list"),
    ("model.encoder.decode_streams=fine", r"'model.encoder.decode_streams' must be a list"),
    ("train.single.warmup_frames=-1", r"'train.single.warmup_frames' must be an integer >= 0"),
    ("train.multi.warmup_frames=2.5", r"'train.multi.warmup_frames' must be an integer >= 0"),
])
def test_bad_sge_ablation_values_name_their_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(SGE_TINY, [override])
