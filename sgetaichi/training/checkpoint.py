"""Checkpoints: atomic writes, finding the latest, RNG capture, clear errors on bad files.

A training checkpoint is one ``torch.save`` dict::

    {"format": "sgetaichi-checkpoint", "version": 1,
     "model": state_dict, "ema": state_dict | None,
     "optimizer": ..., "scheduler": ...,
     "rng": [per-rank RNG states],          # python, numpy, torch, cuda
     "position": {"stage", "stage_index", "iteration", "epoch", "epoch_iteration",
                  "sampler_order", "global_step", "done"},
     "config": dict}

It is written to a temporary file in the same directory, flushed and fsync'ed,
then moved over the final name with ``os.replace`` (atomic on POSIX), and the
directory is fsync'ed: a run killed at any moment leaves either the previous
checkpoint or the new one, never a truncated file under a checkpoint name.
"""
from __future__ import annotations

import os
import random
import re
from pathlib import Path

import numpy as np
import torch

FORMAT = "sgetaichi-checkpoint"
VERSION = 1
NAME_RE = re.compile(r"^iter_(\d+)\.pth$")


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, unreadable, or not a sgetaichi checkpoint."""


def checkpoint_dir(work_dir) -> Path:
    return Path(work_dir) / "checkpoints"


def checkpoint_name(global_step: int) -> str:
    return f"iter_{int(global_step):07d}.pth"


def atomic_save(obj, path) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (temp file + fsync + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def list_checkpoints(work_dir) -> list[Path]:
    """The training checkpoints of ``work_dir``, oldest first (temporary files are ignored)."""
    d = checkpoint_dir(work_dir)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := NAME_RE.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(work_dir) -> Path | None:
    found = list_checkpoints(work_dir)
    return found[-1] if found else None


def prune_checkpoints(work_dir, keep: int) -> None:
    """Delete all but the newest ``keep`` checkpoints (keep <= 0 keeps all)."""
    if keep <= 0:
        return
    for p in list_checkpoints(work_dir)[:-keep]:
        p.unlink(missing_ok=True)


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read a checkpoint, with an error naming the file if it is missing or not a checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        # Checkpoints hold RNG states and numpy arrays: trusted files written by this project.
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # torch raises several types for truncated / foreign files
        raise CheckpointError(f"checkpoint {path} is corrupt or not a torch file: {type(e).__name__}: {e}") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        raise CheckpointError(f"checkpoint {path} holds no 'model' state dict; not a sgetaichi checkpoint")
    if ckpt.get("format", FORMAT) != FORMAT:
        raise CheckpointError(f"checkpoint {path} has format {ckpt.get('format')!r}, expected {FORMAT!r}")
    return ckpt


# ------------------------------------------------------------------ RNG states
def module_generators(model: torch.nn.Module | None) -> dict:
    """``{"module.path:attr": torch.Generator}`` of every generator a module holds as an attribute.

    Models keep private generators (e.g. for loss point sampling) outside their
    state dict; exact resume needs their states too.
    """
    found = {}
    if model is None:
        return found
    for path, mod in model.named_modules():
        for attr, value in vars(mod).items():
            if isinstance(value, torch.Generator):
                found[f"{path}:{attr}"] = value
    return found


def rng_state(model: torch.nn.Module | None = None) -> dict:
    """This process's RNG states: python, numpy, torch CPU and CUDA, and ``model``'s own generators."""
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "generators": {k: g.get_state() for k, g in module_generators(model).items()},
    }


def set_rng_state(state: dict, model: torch.nn.Module | None = None) -> None:
    """Restore :func:`rng_state`; a generator of ``model`` missing from ``state`` is an error."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    saved = state.get("generators", {})
    for name, gen in module_generators(model).items():
        if name not in saved:
            raise CheckpointError(f"the checkpoint holds no state for the model's generator {name}")
        gen.set_state(saved[name])
