"""Loading a checkpoint's weights into a model for evaluation."""
from __future__ import annotations

import copy

from .checkpoint import CheckpointError


def load_weights(model, ckpt: dict, path, use_ema: bool = True, drop_unused: bool = False) -> str:
    """Load the EMA weights (when asked for and present) or the raw ones into ``model``.

    Args:
        model: the ``torch.nn.Module`` built from the checkpoint's config.
        ckpt: a dict of :func:`sgetaichi.training.checkpoint.load_checkpoint`
            (``model`` state dict, optional ``ema`` with its ``module`` state dict).
        path: the checkpoint's file, named in errors.
        use_ema: prefer the EMA weights.
        drop_unused: ignore the checkpoint's weights of modules the model does not build
            (a test-time ablation that switches a module off, e.g.
            ``model.encoder.streaming.emc=geometric`` on a feature-aware EMC checkpoint;
            :func:`unused_weights` names them). A weight the model needs and the checkpoint
            lacks is an error all the same.

    Returns:
        "ema" or "model": which weights were loaded.

    Raises:
        CheckpointError: the checkpoint holds no weights, or they do not fit the model.
    """
    which, state = _state(ckpt, path, use_ema)
    if drop_unused:
        own = model.state_dict()
        state = {k: v for k, v in state.items() if k in own}
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as e:      # a tensor of the wrong shape
        raise CheckpointError(f"checkpoint {path} does not fit the model of the config: "
                              f"{' '.join(str(e).split())[:400]}") from None
    if missing or unexpected:
        raise CheckpointError(f"checkpoint {path} does not fit the model of the config: "
                              f"missing {list(missing)[:5]}, unexpected {list(unexpected)[:5]}")
    return which


def _state(ckpt: dict, path, use_ema: bool) -> tuple[str, dict]:
    ema = ckpt.get("ema")
    if use_ema and ema:
        which, state = "ema", ema.get("module") if isinstance(ema, dict) else None
    else:
        which, state = "model", ckpt.get("model")
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} holds no {which} weights")
    return which, state


def unused_weights(model, ckpt: dict, path, use_ema: bool = True) -> list[str]:
    """The checkpoint's weight names (of the weights :func:`load_weights` would take) that
    ``model`` has no parameter or buffer for, sorted."""
    own = model.state_dict()
    return sorted(k for k in _state(ckpt, path, use_ema)[1] if k not in own)


def for_checkpoint(model_cfg: dict) -> dict:
    """``model_cfg`` without its initialisation files (``backbone.pretrained``, ``image_pretrained``):
    for a model whose weights a checkpoint is about to replace, so that evaluating a checkpoint
    never needs the files it was initialised from."""
    out = copy.deepcopy(model_cfg)
    if "image_pretrained" in out:
        out["image_pretrained"] = None
    if isinstance(out.get("backbone"), dict) and "pretrained" in out["backbone"]:
        out["backbone"]["pretrained"] = None
    return out
