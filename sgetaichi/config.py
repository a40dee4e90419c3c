"""Experiment configs: YAML files with ``_base_`` inheritance, command-line overrides, validation.

A config has four sections:

- ``model``: passed to ``sgetaichi.models.build_model``; its keys are those of
  ``sgetaichi.models.DEFAULTS`` (nested).
- ``data``: passed as keyword arguments to ``sgetaichi.data.build_dataset``; its
  keys are that function's parameters. ``data.train`` and ``data.val`` hold
  per-split overrides of the same keys (e.g. ``split: val``).
- ``train`` / ``eval``: the loops' settings, :data:`TRAIN_DEFAULTS` and
  :data:`EVAL_DEFAULTS` below.

``_base_`` (a path or a list of paths, relative to the file that names them) is
loaded first and the file's own keys are merged on top, dicts key by key, every
other value (lists included) replaced whole. So an ablation is a small file::

    _base_: lags_nusc_r50.yaml
    train: {single: {epochs: 12}}

Overrides ``a.b.c=value`` are applied last; the value is parsed as YAML
(``1e-4`` is a float, ``[1, 2]`` a list, ``null`` None). Any key that the
defaults do not know is an error that names its full path (``train.optimizer.lrr``).

Values are type-checked against the defaults: a key whose default is a bool takes
only ``true`` / ``false``; an int default only integers (a bool is not one); a
float default any number (stored as a float); a string default a string; a list
default a list of the same item type. A key whose default is null takes anything,
unless :data:`RULES` declares its type. :data:`RULES` adds what a type cannot
say: null allowed, ranges (counts >= 1, rates > 0, ...), choices, list lengths.
Every violation is a ConfigError naming the key and what it must be.
The rules that tie model keys together (a streaming encoder's fine source at stride 1, the
voxel head that ``panoptic.semantics: voxel_head`` reads, ...) are
:mod:`sgetaichi.models.config_rules`, checked once when the model is built.
"""
from __future__ import annotations

import copy
import fnmatch
import inspect
import math
import re
from dataclasses import dataclass
from pathlib import Path

import yaml

from sgetaichi.errors import ConfigError


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-4`` as a float (YAML 1.1 wants ``1.0e-4``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                  |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                  |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                  |[-+]?\.(?:inf|Inf|INF)
                  |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def _yaml(text: str):
    return yaml.load(text, Loader=_Loader)

SECTIONS = ("model", "data", "train", "eval")
BASE_KEY = "_base_"
SPLIT_KEYS = ("train", "val")   # per-split override blocks inside ``data``

#: Settings of the training loop (see sgetaichi.training.trainer).
TRAIN_DEFAULTS: dict = {
    "seed": 0,
    "batch_size": 1,            # per rank
    "num_workers": 0,
    "num_threads": None,        # torch CPU threads (train and test tools); None: torch's default
    # "keep": glibc keeps freed memory for the next tensor instead of unmapping it (a faster
    # step, the peak memory held; launch.configure_allocator); "system": glibc's defaults
    "allocator": "keep",
    "optimizer": {"lr": 2e-4, "backbone_lr": 2e-5, "weight_decay": 0.01, "betas": [0.9, 0.999]},
    "schedule": {
        "warmup_iters": 500,        # linear warm-up from warmup_ratio * lr to lr
        "warmup_ratio": 1.0e-3,
        "min_lr_ratio": 1.0e-3,     # cosine decays to min_lr_ratio * lr at the stage's last iteration
    },
    "grad_clip": 35.0,          # max global L2 norm; null disables
    "amp": "auto",              # "auto" (bf16 autocast on CUDA, none on CPU), "bf16", "none"
    # start_iter: for the first start_iter optimiser steps the EMA copies the weights, then averages
    # (0: from the first step, the earlier behaviour; LaGS: 3000)
    "ema": {"enabled": False, "decay": 0.9998, "warmup": True, "start_iter": 0},
    "find_unused_parameters": True,   # DDP: some queries/heads go unused on some frames
    # A step whose loss or gradients are non-finite: "stop" the run with an error naming the
    # step and the first bad parameter, or "skip" it (no update); too many skips in a row stop.
    "nonfinite": {"action": "stop", "max_consecutive_skips": 10},
    # Stage "single": per-frame pre-training with 3D augmentation.
    "single": {
        "enabled": True,
        "epochs": 24,
        "max_iters": None,      # if set, replaces epochs * iterations per epoch
        # W frames before the supervised one, run through model.warmup under no_grad (state only)
        "warmup_frames": 0,
        # image_rescale: [lo, hi] or null (off): every camera's image resized by one factor per sample,
        # uniform in [lo, hi], of its stored size, then cropped to data.image_size (image_rescale.py)
        "augment": {"flip_prob": 0.5, "max_rotation_deg": 5.0, "image_rescale": None},
    },
    # Stage "multi": clips of consecutive frames; state carried, gradients detached between frames.
    "multi": {
        "enabled": True,
        "epochs": 6,
        "max_iters": None,
        "clip_len": 3,          # the supervised frames S of a clip (f3p5: clip_len 3, warmup_frames 5)
        "warmup_frames": 0,     # W frames before them (model.warmup, no_grad); a clip loads W + S frames
        "lr_scale": 1.0,        # multiplies optimizer.lr and backbone_lr for this stage
        # one draw per clip, the same on all its frames; off by default (as LaGS' tracking stage)
        "augment": {"flip_prob": 0.0, "max_rotation_deg": 0.0, "image_rescale": None},
    },
    "log_interval": 10,
    "checkpoint_interval": 500,   # iterations; each stage's end is always saved
    "keep_checkpoints": 3,
    "tensorboard": True,
    "progress": True,
    "eval_at_end": False,         # run the evaluation after the last stage (rank-sharded)
}

#: Settings of the evaluation loop (see sgetaichi.training.evaluate).
EVAL_DEFAULTS: dict = {
    "protocol": "lags",         # metrics protocol, see sgetaichi.metrics
    "mask": "camera",           # voxels scored: "camera" (mask_camera), "lidar", "none"
    "use_ema": True,            # evaluate the EMA weights when the checkpoint has them
    "max_scenes": None,         # evaluate only the first N validation scenes
    "per_scene": False,
    "progress": True,
    # also score the hidden voxels (seen by the cameras in an earlier frame, not now; see
    # sgetaichi/metrics/hidden.py): only meaningful where labels are complete behind occluders,
    # i.e. the synthetic world (docs/data.md); tools/test.py --hidden sets it
    "hidden": False,
    # load a checkpoint whose weights include modules this config does not build (a test-time
    # ablation that switches one off, e.g. model.encoder.streaming.emc=geometric on a
    # feature-aware EMC checkpoint): those weights are ignored and the results list them
    # ("dropped_weights"); weights the model needs and the checkpoint lacks stay an error
    "drop_unused_weights": False,
}


# ConfigError's home is sgetaichi.errors (imported at the top); `sgetaichi.config.ConfigError` stays valid.


# ------------------------------------------------------------------- value rules
@dataclass(frozen=True)
class Rule:
    """What a config value must be, beyond (or instead of) its default's type.

    kind: "bool" | "int" | "float" | "str" | "list" (None: the default's type).
    item: the kind of a list's items (None: the default's items' type).
    nullable: null is allowed although the default is not null.
    min / above / max: ``min <= v``, ``above < v``, ``v <= max`` (for a list: every item).
    choices: the allowed values (for a list: of every item). length: a list's length.
    min_length: a list's least length. unique: a list's items are distinct.
    """

    kind: str | None = None
    item: str | None = None
    nullable: bool = False
    min: float | None = None
    above: float | None = None
    max: float | None = None
    choices: tuple | None = None
    length: int | None = None
    min_length: int | None = None
    unique: bool = False


COUNT = Rule(kind="int", min=1)             # a positive count
COUNT0 = Rule(kind="int", min=0)            # a count that may be 0
RATE = Rule(kind="float", above=0)          # a positive rate / size
WEIGHT = Rule(kind="float", min=0)          # a non-negative weight / ratio
FRACTION = Rule(kind="float", min=0, max=1)

#: Rules by key path (``fnmatch`` patterns over the dotted path; data.train / data.val
#: keys use the rules of ``data.<key>``). The first matching pattern applies.
RULES: dict = {
    # train
    "train.seed": COUNT0,
    "train.batch_size": COUNT,
    "train.num_workers": COUNT0,
    "train.num_threads": Rule(kind="int", min=1, nullable=True),
    "train.optimizer.lr": RATE,
    "train.optimizer.backbone_lr": WEIGHT,     # 0 freezes the backbone's updates
    "train.optimizer.weight_decay": WEIGHT,
    "train.optimizer.betas": Rule(kind="list", item="float", min=0, max=0.999999, length=2),
    "train.schedule.warmup_iters": COUNT0,
    "train.schedule.warmup_ratio": Rule(kind="float", above=0, max=1),
    "train.schedule.min_lr_ratio": FRACTION,
    "train.grad_clip": Rule(kind="float", above=0, nullable=True),
    "train.amp": Rule(kind="str", choices=("auto", "bf16", "none")),
    "train.allocator": Rule(kind="str", choices=("keep", "system")),
    "train.ema.decay": FRACTION,
    "train.ema.start_iter": COUNT0,
    "train.nonfinite.action": Rule(kind="str", choices=("stop", "skip")),
    "train.nonfinite.max_consecutive_skips": COUNT0,
    "train.*.epochs": COUNT,
    "train.*.max_iters": Rule(kind="int", min=1, nullable=True),
    "train.*.clip_len": COUNT,
    "train.*.warmup_frames": COUNT0,
    "train.*.lr_scale": RATE,
    "train.*.augment.flip_prob": FRACTION,
    "train.*.augment.max_rotation_deg": Rule(kind="float", min=0, max=180),
    "train.*.augment.image_rescale": Rule(kind="list", item="float", above=0, length=2, nullable=True),
    "train.log_interval": COUNT,
    "train.checkpoint_interval": COUNT,
    "train.keep_checkpoints": COUNT0,          # 0 keeps all
    # eval
    "eval.mask": Rule(kind="str", choices=("camera", "lidar", "none")),
    "eval.max_scenes": Rule(kind="int", min=1, nullable=True),
    "eval.protocol": Rule(kind="str"),
    # data (build_dataset's parameters)
    "data.format": Rule(kind="str"),
    "data.root": Rule(kind="str"),
    "data.split": Rule(kind="str"),
    "data.image_size": Rule(kind="list", item="int", min=1, length=2, nullable=True),
    "data.clip_len": Rule(kind="int", min=1, nullable=True),
    "data.clip_stride": COUNT,
    "data.info_file": Rule(kind="str", nullable=True),
    "data.instances_root": Rule(kind="str", nullable=True),
    "data.min_depth": WEIGHT,
    "data.max_depth": Rule(kind="float", above=0, nullable=True),
    # model (the geometry and the counts a typo would break far from the config)
    "model.grid.pc_range": Rule(kind="list", item="float", length=6),
    "model.grid.voxel_size": RATE,
    "model.image.mean": Rule(kind="list", item="float", length=3),
    "model.image.std": Rule(kind="list", item="float", above=0, length=3),
    "model.backbone.pretrained": Rule(kind="str", nullable=True),
    "model.image_pretrained": Rule(kind="str", nullable=True),
    "model.*.num_queries": COUNT,
    "model.*.scale_range": Rule(kind="list", item="float", above=0, length=2),
    "model.encoder.dim": COUNT,
    "model.*.point_transformer.layers": COUNT,
    "model.*.point_transformer.decode_layer": Rule(kind="int"),
    "model.encoder.fine.source_level": Rule(kind="int", min=0, nullable=True),
    # the fine stream is always decoded (the model says so at build time); coarse optional
    "model.encoder.decode_streams": Rule(kind="list", item="str", choices=("coarse", "fine"), min_length=1,
                                         unique=True),
    "model.fusion.volume": Rule(kind="bool"),
    "model.encoder.streaming.carry_norm": Rule(kind="bool"),
    "model.*.heads": COUNT,
    "model.decoder.layers": COUNT,
    "model.decoder.instance_queries": COUNT,
    "model.lifting.depth_bins": COUNT,
    "model.lifting.depth_min": RATE,
    "model.lifting.depth_max": RATE,
    "model.loss.num_points": COUNT,
    "model.loss.region": Rule(kind="str", choices=("camera", "observed", "all")),
    "model.loss.*weight": WEIGHT,
    "model.loss.*_fraction": FRACTION,
}

_KIND_NAMES = {"bool": "true or false", "int": "an integer", "float": "a number", "str": "a string",
               "list": "a list"}


def _kind_of(value) -> str | None:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "str"
    if isinstance(value, (list, tuple)):
        return "list"
    return None


def rule_for(path: str) -> Rule | None:
    """The :data:`RULES` entry of a dotted key path (``data.val.x`` looks up ``data.x``)."""
    parts = path.split(".")
    if len(parts) > 2 and parts[0] == "data" and parts[1] in SPLIT_KEYS:
        path = ".".join(["data", *parts[2:]])
    for pattern, rule in RULES.items():
        if fnmatch.fnmatchcase(path, pattern):
            return rule
    return None


def _describe(kind: str, rule: Rule, item: str | None) -> str:
    if kind == "list":
        n = f"{rule.length} " if rule.length else ""
        text = f"a list of {n}{_describe(item, Rule(), None).split(' ', 1)[1]}s" if item else "a list"
    else:
        text = _KIND_NAMES[kind]
    bounds = [f">= {rule.min:g}" if rule.min is not None else None,
              f"> {rule.above:g}" if rule.above is not None else None,
              f"<= {rule.max:g}" if rule.max is not None else None]
    bounds = [b for b in bounds if b]
    if bounds:
        text += (" (each " if kind == "list" else " ") + " and ".join(bounds) + (")" if kind == "list" else "")
    if rule.choices:
        one_of = "one of " + ", ".join(repr(c) for c in rule.choices)
        if kind == "list":
            n = f"{rule.min_length} or more " if rule.min_length else ""
            text = f"a list of {n}{'distinct ' if rule.unique else ''}items, each {one_of}"
        else:
            text = one_of
    if rule.nullable:
        text += " or null"
    return text


def _scalar_ok(kind: str, v) -> bool:
    if kind == "bool":
        return isinstance(v, bool)
    if kind == "int":
        return isinstance(v, int) and not isinstance(v, bool)
    if kind == "float":
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if kind == "str":
        return isinstance(v, str)
    return True


def _in_range(rule: Rule, v) -> bool:
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return True
    return ((rule.min is None or v >= rule.min) and (rule.above is None or v > rule.above)
            and (rule.max is None or v <= rule.max))


def check_value(path: str, value, default):
    """``value`` checked against ``default``'s type and :func:`rule_for` ``path``; returns it (floats as float)."""
    rule = rule_for(path)
    kind = (rule.kind if rule and rule.kind else None) or (_kind_of(default) if default is not None else None)
    if kind is None:   # a null default without a rule: anything goes
        return value
    rule = rule or Rule()
    item = rule.item
    if kind == "list" and item is None and isinstance(default, (list, tuple)) and default:
        kinds = {_kind_of(x) for x in default}
        item = "float" if kinds <= {"int", "float"} and "float" in kinds else (kinds.pop() if len(kinds) == 1 else None)
    if value is None:
        if default is None or rule.nullable:
            return None
        raise ConfigError(f"config key {path!r} must be {_describe(kind, rule, item)}, got null")
    bad = False
    if kind == "list":
        bad = not isinstance(value, (list, tuple)) or (rule.length is not None and len(value) != rule.length)
        bad = bad or (item is not None and not all(_scalar_ok(item, x) and _in_range(rule, x) for x in value))
        bad = bad or (rule.choices is not None and not all(x in rule.choices for x in value))
        bad = bad or (rule.min_length is not None and len(value) < rule.min_length)
        bad = bad or (rule.unique and len(set(map(repr, value))) != len(value))
    else:
        bad = not _scalar_ok(kind, value) or not _in_range(rule, value)
        bad = bad or (rule.choices is not None and value not in rule.choices)
    if bad:
        got = f"the string {value!r}" if isinstance(value, str) and kind != "str" else repr(value)
        raise ConfigError(f"config key {path!r} must be {_describe(kind, rule, item)}, got {got}")
    if kind == "float":
        return float(value)
    if kind == "list" and item == "float":
        return [float(x) for x in value]
    return copy.deepcopy(value)


# --------------------------------------------------------------------- loading
def _read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = _yaml(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {path} is not valid YAML: {e}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping at the top, got {type(data).__name__}")
    return data


def merge(base: dict, override: dict) -> dict:
    """A new dict: ``override`` merged into ``base`` (dicts recursively, other values replaced)."""
    out = copy.deepcopy(base)
    for k, v in override.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_file(path, _chain: tuple = ()) -> dict:
    """The raw config of ``path`` with its ``_base_`` files merged underneath (not validated)."""
    path = Path(path).resolve()
    if path in _chain:
        cycle = " -> ".join(str(p) for p in (*_chain, path))
        raise ConfigError(f"_base_ cycle: {cycle}")
    data = _read_yaml(path)
    bases = data.pop(BASE_KEY, [])
    if isinstance(bases, str):
        bases = [bases]
    if not isinstance(bases, list) or not all(isinstance(b, str) for b in bases):
        raise ConfigError(f"{path}: {BASE_KEY} must be a path or a list of paths, got {bases!r}")
    merged: dict = {}
    for b in bases:
        merged = merge(merged, load_file(path.parent / b, (*_chain, path)))
    return merge(merged, data)


def parse_override(text: str) -> tuple[list[str], object]:
    """``"train.optimizer.lr=1e-4"`` -> (["train", "optimizer", "lr"], 1e-4)."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {text!r} is not of the form section.key=value")
    try:
        parsed = _yaml(value) if value.strip() else None
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: value is not valid YAML: {e}") from None
    return key.split("."), parsed


def apply_overrides(cfg: dict, overrides) -> dict:
    """A new config with each ``key=value`` of ``overrides`` set (intermediate dicts created)."""
    out = copy.deepcopy(cfg)
    for text in overrides:
        path, value = parse_override(text)
        node = out
        for i, part in enumerate(path[:-1]):
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            elif not isinstance(nxt, dict):
                raise ConfigError(f"override {text!r}: {'.'.join(path[:i + 1])} is not a section")
            node = nxt
        node[path[-1]] = value
    return out


# ------------------------------------------------------------------ validation
def data_schema(build_dataset) -> dict:
    """Defaults of ``build_dataset``'s keyword parameters (a required one defaults to None)."""
    schema = {}
    for name, p in inspect.signature(build_dataset).parameters.items():
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        schema[name] = None if p.default is inspect.Parameter.empty else p.default
    return schema


def _fill(defaults: dict, given: dict, path: str) -> dict:
    """``given`` checked against ``defaults`` and merged over them; unknown keys raise."""
    if not isinstance(given, dict):
        raise ConfigError(f"{path} must be a mapping, got {given!r}")
    out = copy.deepcopy(defaults)
    for k, v in given.items():
        full = f"{path}.{k}" if path else str(k)
        if k not in defaults:
            known = ", ".join(sorted(map(str, defaults))) or "(none)"
            raise ConfigError(f"unknown config key {full!r}; known keys at {path or 'top level'}: {known}")
        d = defaults[k]
        if isinstance(d, dict) and d:
            out[k] = _fill(d, v if v is not None else {}, full)
        else:
            out[k] = check_value(full, v, d)
    return out


def validate(cfg: dict, model_defaults: dict, build_dataset) -> dict:
    """The complete config: every section filled with its defaults; unknown keys raise ConfigError."""
    unknown = [k for k in cfg if k not in SECTIONS]
    if unknown:
        raise ConfigError(f"unknown config key {unknown[0]!r}; sections are {', '.join(SECTIONS)}")
    dschema = data_schema(build_dataset)
    clash = [k for k in SPLIT_KEYS if k in dschema]
    if clash:  # pragma: no cover - depends on the data package
        raise ConfigError(f"build_dataset has parameters {clash} that clash with data.train / data.val")
    data_in = dict(cfg.get("data") or {})
    splits = {s: data_in.pop(s, None) or {} for s in SPLIT_KEYS}
    data = _fill(dschema, data_in, "data")
    sig = inspect.signature(build_dataset).parameters
    for name, p in sig.items():
        if p.default is inspect.Parameter.empty and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD) \
                and name != "split" and data.get(name) is None:
            raise ConfigError(f"data.{name} is required (a parameter of build_dataset without default)")
    for s in SPLIT_KEYS:
        data[s] = _fill(dschema, splits[s], f"data.{s}")
        data[s] = {k: v for k, v in data[s].items() if k in splits[s]}  # only what was given
    return {
        "model": _fill(model_defaults, cfg.get("model") or {}, "model"),
        "data": data,
        "train": _fill(TRAIN_DEFAULTS, cfg.get("train") or {}, "train"),
        "eval": _fill(EVAL_DEFAULTS, cfg.get("eval") or {}, "eval"),
    }


def data_kwargs(cfg: dict, split: str) -> dict:
    """Keyword arguments for ``build_dataset`` for one split ("train" or "val")."""
    if split not in SPLIT_KEYS:
        raise ValueError(f"split must be one of {SPLIT_KEYS}, got {split!r}")
    data = cfg["data"]
    kwargs = {k: v for k, v in data.items() if k not in SPLIT_KEYS}
    if kwargs.get("split") is None:
        kwargs["split"] = split
    kwargs.update(data[split])
    return kwargs


def load_config(path, overrides=(), model_defaults: dict | None = None, build_dataset=None) -> dict:
    """Load ``path`` (with its bases), apply ``overrides``, validate and fill defaults.

    ``model_defaults`` / ``build_dataset`` default to ``sgetaichi.models.DEFAULTS``
    and ``sgetaichi.data.build_dataset`` (tests pass doubles).
    """
    if model_defaults is None:
        from sgetaichi.models import DEFAULTS as model_defaults
    if build_dataset is None:
        from sgetaichi.data import build_dataset
    raw = apply_overrides(load_file(path), overrides)
    try:
        return validate(raw, model_defaults, build_dataset)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def dump(cfg: dict) -> str:
    """YAML text of a (validated) config."""
    return yaml.safe_dump(cfg, sort_keys=False, default_flow_style=None)
