"""Reading backbone checkpoints from a local file (no downloads)."""
from __future__ import annotations

import os

import torch


def read_state_file(path, what: str, weights_only: bool = True, wrappers=("state_dict",)) -> dict:
    """The dict stored in the torch file at ``path``, unwrapped from the first of ``wrappers`` it has.

    ``what`` names the file in the errors (e.g. ``"model.image_pretrained"``).
    ``weights_only=False`` is for public checkpoints that pickle more than tensors.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file cannot be read as a torch checkpoint, or holds no dict.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what}: file not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=weights_only)
    except Exception as exc:  # pickle, zip and torch errors alike
        raise ValueError(f"{what}: {path} could not be read: {exc}") from exc
    if isinstance(obj, dict):
        for key in wrappers:
            if key in obj and isinstance(obj[key], dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict):
        raise ValueError(f"{what}: {path} holds a {type(obj).__name__}, not a state dict")
    return obj


def load_state_dict_file(path, prefixes=()) -> dict:
    """A flat ``{name: tensor}`` from a torch checkpoint at ``path``.

    Accepts plain state dicts and the common wrappers (``{"state_dict": ...}``,
    ``{"model": ...}``); strips any of ``prefixes`` from the names.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file cannot be read as a torch checkpoint.
    """
    obj = read_state_file(path, "backbone checkpoint", weights_only=False,
                          wrappers=("state_dict", "model", "model_state"))
    out = {}
    for k, v in obj.items():
        if not hasattr(v, "shape"):
            continue
        for p in prefixes:
            if k.startswith(p):
                k = k[len(p):]
        out[k] = torch.as_tensor(v)
    return out


# prefixes under which public checkpoints keep a backbone: torchvision (none), DataParallel,
# detectron2 / DD3D ("backbone.bottom_up."), torchvision detection ("backbone.body."),
# mmdetection3d / PETR-family remaps ("img_backbone."), mmdetection ("backbone.")
KNOWN_PREFIXES = ("", "module.", "backbone.bottom_up.", "module.backbone.bottom_up.", "backbone.body.",
                  "img_backbone.", "module.img_backbone.", "backbone.", "module.backbone.")


def _optional(name: str) -> bool:
    # FrozenBatchNorm2d checkpoints (detectron2, DD3D) carry no batch counter
    return name.endswith("num_batches_tracked")


def match_backbone_state(own: dict, state: dict, kind: str, source: str = "checkpoint", ignore=()):
    """The entries of a checkpoint's flat ``state`` that are the backbone whose own state dict is ``own``.

    The backbone's keys are looked for under each of :data:`KNOWN_PREFIXES`; the prefix
    under which most of ``own``'s keys exist is taken, and every key under it that is
    not the backbone's (except those starting with one of ``ignore``, e.g. a classifier)
    is unexpected. Keys elsewhere in the file (FPN, heads) are left alone.

    Returns:
        ({own name: tensor} to load, sorted names left unset (BatchNorm batch counters only)).
    Raises:
        ValueError naming ``source``: no backbone keys found, keys missing or unexpected
        (listed), or shapes that differ.
    """
    counts = {p: sum((p + k) in state for k in own) for p in KNOWN_PREFIXES}
    prefix = max(KNOWN_PREFIXES, key=lambda p: counts[p])  # ties: the earlier (shorter) prefix
    if counts[prefix] == 0:
        sample = sorted(state)[:5]
        raise ValueError(f"{source}: no {kind} keys found under any of the prefixes {list(KNOWN_PREFIXES)}; "
                         f"the file has {len(state)} tensors, e.g. {sample}")
    under = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    others = tuple(p for p in KNOWN_PREFIXES if p)
    missing = sorted(k for k in own if k not in under and not _optional(k))
    unexpected = sorted(k for k in under if k not in own and not k.startswith(tuple(ignore))
                        and not (prefix == "" and k.startswith(others)))
    wrong = sorted(f"{k}: file {tuple(under[k].shape)} vs model {tuple(own[k].shape)}"
                   for k in own if k in under and tuple(under[k].shape) != tuple(own[k].shape))
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys {missing[:10]}{' ...' if len(missing) > 10 else ''}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys {unexpected[:10]}{' ...' if len(unexpected) > 10 else ''}")
        if wrong:
            parts.append(f"{len(wrong)} shape mismatches {wrong[:5]}{' ...' if len(wrong) > 5 else ''}")
        raise ValueError(f"{source}: does not fit a {kind} (keys under prefix {prefix!r}): " + "; ".join(parts))
    return {k: under[k] for k in own if k in under}, sorted(k for k in own if k not in under)


def load_backbone_state(module, path, kind: str, ignore=()) -> list[str]:
    """Load the backbone weights of the checkpoint file at ``path`` into ``module``
    (see :func:`match_backbone_state`); returns the keys left unset (batch counters)."""
    selected, unset = match_backbone_state(module.state_dict(), load_state_dict_file(path), kind, str(path), ignore)
    module.load_state_dict(selected, strict=False)
    return unset
