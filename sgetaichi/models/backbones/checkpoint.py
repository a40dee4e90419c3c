"""Reading backbone checkpoints from a local file (no downloads)."""
from __future__ import annotations

import os

import torch


def load_state_dict_file(path, prefixes=()) -> dict:
    """A flat ``{name: tensor}`` from a torch checkpoint at ``path``.

    Accepts plain state dicts and the common wrappers (``{"state_dict": ...}``,
    ``{"model": ...}``); strips any of ``prefixes`` from the names.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file cannot be read as a torch checkpoint.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"backbone checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # pickle, zip and torch errors alike
        raise ValueError(f"backbone checkpoint {path} could not be read: {exc}") from exc
    if isinstance(obj, dict):
        for key in ("state_dict", "model", "model_state"):
            if key in obj and isinstance(obj[key], dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict):
        raise ValueError(f"backbone checkpoint {path} holds a {type(obj).__name__}, not a state dict")
    out = {}
    for k, v in obj.items():
        if not hasattr(v, "shape"):
            continue
        for p in prefixes:
            if k.startswith(p):
                k = k[len(p):]
        out[k] = torch.as_tensor(v)
    return out
