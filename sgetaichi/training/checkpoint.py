"""Checkpoints: atomic writes, content hashes, finding the latest intact one, RNG capture, clear errors.

A training checkpoint is one ``torch.save`` dict::

    {"format": "sgetaichi-checkpoint", "version": 1,
     "model": state_dict, "ema": state_dict | None,
     "optimizer": ..., "scheduler": ...,
     "rng": [per-rank RNG states],          # python, numpy, torch, cuda
     "position": {"stage", "stage_index", "iteration", "epoch", "epoch_iteration",
                  "sampler_order", "global_step", "done"},
     "config": dict,
     "sha256": hex}                          # content hash, see content_hash()

It is written to a temporary file in the same directory, flushed and fsync'ed,
then moved over the final name with ``os.replace`` (atomic on POSIX), and the
directory is fsync'ed: a run killed at any moment leaves either the previous
checkpoint or the new one, never a truncated file under a checkpoint name.

A torch file does not notice flipped or zeroed bytes inside its tensor data (the
zip reader does not check CRCs), so :func:`save_checkpoint` stores a sha256 over
every tensor and array of the dict and :func:`load_checkpoint` recomputes it.
Files written before hashes existed load with a :class:`CheckpointWarning`.
:func:`save_checkpoint` also refuses a dict that holds a non-finite float tensor,
so a diverged step can never become the newest checkpoint.
"""
from __future__ import annotations

import hashlib
import os
import random
import re
import warnings
from pathlib import Path

import numpy as np
import torch

from sgetaichi.errors import CheckpointError, NonFiniteError  # their home; re-exported from here

FORMAT = "sgetaichi-checkpoint"
VERSION = 1
NAME_RE = re.compile(r"^iter_(\d+)\.pth$")
HASH_KEY = "sha256"
TEMP_RE = re.compile(r"^\..+\.tmp-\d+$")   # atomic_save's temporary names


class CheckpointWarning(UserWarning):
    """A checkpoint was loaded without verification (it carries no content hash)."""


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


def _walk_arrays(obj, path: str = ""):
    """(path, tensor or ndarray) of every array in ``obj``, dict keys in sorted order."""
    if isinstance(obj, torch.Tensor):
        yield path, obj
    elif isinstance(obj, np.ndarray):
        if obj.dtype != object:
            yield path, obj
    elif isinstance(obj, dict):
        for k in sorted(obj, key=lambda k: (type(k).__name__, repr(k))):
            if not (path == "" and k == HASH_KEY):
                yield from _walk_arrays(obj[k], f"{path}.{k}" if path else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _walk_arrays(v, f"{path}[{i}]")


def content_hash(obj) -> str:
    """sha256 hex digest over every tensor / numpy array in ``obj`` (nested dicts, lists, tuples).

    Each array contributes its path, dtype, shape and raw bytes, dict keys taken in
    sorted order, so the digest does not depend on insertion order or device; the
    top-level ``"sha256"`` entry itself is left out.
    """
    h = hashlib.sha256()
    for path, a in _walk_arrays(obj):
        if isinstance(a, torch.Tensor):
            t = a.detach().cpu().contiguous()
            head = f"{path}|{t.dtype}|{tuple(t.shape)}|"
            data = t.reshape(-1).view(torch.uint8).numpy() if t.numel() else b""
        else:
            head = f"{path}|{a.dtype.str}|{a.shape}|"
            data = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
        h.update(head.encode())
        h.update(data)
    return h.hexdigest()


def first_nonfinite(obj) -> str | None:
    """Path of the first floating tensor / array in ``obj`` that holds NaN or infinity, else None."""
    for path, a in _walk_arrays(obj):
        if isinstance(a, torch.Tensor):
            if (a.is_floating_point() or a.is_complex()) and not bool(torch.isfinite(a.detach()).all()):
                return path
        elif np.issubdtype(a.dtype, np.inexact) and not np.isfinite(a).all():
            return path
    return None


def save_checkpoint(state: dict, path) -> Path:
    """Write a checkpoint dict with its content hash (atomic); a non-finite tensor raises NonFiniteError.

    Nothing is written (and the file already at ``path`` stays) when a tensor is bad.
    """
    bad = first_nonfinite(state)
    if bad is not None:
        raise NonFiniteError(f"not writing checkpoint {path}: {bad} holds a non-finite value")
    state = {k: v for k, v in state.items() if k != HASH_KEY}
    state[HASH_KEY] = content_hash(state)
    return atomic_save(state, path)


def load_checkpoint(path, map_location="cpu") -> dict:
    """Read and verify a checkpoint; errors name the file.

    Raises CheckpointError if the file is missing, not a torch file, not a sgetaichi
    checkpoint, fails its content hash, or holds non-finite weights. A file without
    a hash (written before hashes existed) loads with a CheckpointWarning.
    """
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
    stored = ckpt.get(HASH_KEY)
    if stored is None:
        warnings.warn(f"checkpoint {path} carries no content hash (written before hashes existed): "
                      "loaded unverified", CheckpointWarning, stacklevel=2)
    else:
        actual = content_hash(ckpt)
        if actual != stored:
            raise CheckpointError(f"checkpoint {path} fails its content hash (stored sha256 {str(stored)[:16]}..., "
                                  f"its tensors give {actual[:16]}...): the file is damaged")
    bad = first_nonfinite({k: ckpt.get(k) for k in ("model", "ema")})
    if bad is not None:
        raise CheckpointError(f"checkpoint {path}: {bad} holds a non-finite value")
    return ckpt


# Files already verified by is_intact, keyed by path -> (size, mtime_ns): pruning
# then reads each checkpoint once, not at every save.
_VERIFIED: dict = {}


def check_encoder_type(ckpt: dict, model_cfg: dict, path) -> None:
    """A checkpoint's Gaussian encoder must be the config's: an SGE checkpoint does not load into a
    per-frame config, nor the reverse (a CheckpointError naming ``model.encoder.type``).

    Checkpoints without a saved config are not checked here (loading their weights still is).
    """
    saved = ((ckpt.get("config") or {}).get("model") or {}).get("encoder", {}).get("type")
    wanted = ((model_cfg or {}).get("encoder") or {}).get("type", "per_frame")
    if saved is not None and saved != wanted:
        raise CheckpointError(f"checkpoint {path} holds a model with model.encoder.type={saved!r}, but the config "
                              f"asks for {wanted!r}: use a config of that encoder, or set "
                              f"model.encoder.type={saved}")


def is_intact(path) -> bool:
    """True if :func:`load_checkpoint` accepts ``path`` (hash-less files count as intact)."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        return False
    key = (st.st_size, st.st_mtime_ns)
    if _VERIFIED.get(str(path)) == key:
        return True
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CheckpointWarning)
            load_checkpoint(path)
    except CheckpointError:
        return False
    _VERIFIED[str(path)] = key
    return True


def prune_checkpoints(work_dir, keep: int) -> list[Path]:
    """Delete the checkpoints older than the newest ``keep`` intact ones (keep <= 0 keeps all).

    A damaged checkpoint is never counted as one of the ``keep``: the last intact
    checkpoint is not deleted in favour of a bad one. Returns the deleted paths.
    """
    if keep <= 0:
        return []
    found = list_checkpoints(work_dir)
    intact, cut = 0, None
    for i in range(len(found) - 1, -1, -1):
        if is_intact(found[i]):
            intact += 1
            if intact == keep:
                cut = i
                break
    if cut is None:
        return []
    for p in found[:cut]:
        p.unlink(missing_ok=True)
        _VERIFIED.pop(str(p), None)
    return found[:cut]


def remove_stale_temp_files(work_dir) -> list[Path]:
    """Delete the temporary files an interrupted :func:`atomic_save` left in ``work_dir`` (and its checkpoints).

    Run at resume, when no other process writes into ``work_dir``. Returns what was removed.
    """
    removed = []
    for d in (Path(work_dir), checkpoint_dir(work_dir)):
        if d.is_dir():
            for p in sorted(d.iterdir()):
                if TEMP_RE.match(p.name) and p.is_file():
                    p.unlink(missing_ok=True)
                    removed.append(p)
    return removed


def find_resumable(work_dir) -> tuple[Path, dict, list[str]]:
    """The newest checkpoint of ``work_dir`` that loads and verifies: (path, checkpoint, notes).

    ``notes`` says which newer checkpoints were passed over and why. Raises
    CheckpointError when there is none, or none intact (each reason listed).
    """
    found = list_checkpoints(work_dir)
    if not found:
        raise CheckpointError(f"--resume: no checkpoint in {checkpoint_dir(work_dir)}")
    notes = []
    for path in reversed(found):
        try:
            ckpt = load_checkpoint(path)
        except CheckpointError as e:
            notes.append(f"skipping {path.name}: {e}")
            continue
        if notes:
            notes.append(f"falling back to the newest intact checkpoint, {path.name}")
        return path, ckpt, notes
    raise CheckpointError(f"--resume: no intact checkpoint in {checkpoint_dir(work_dir)}: " + "; ".join(notes))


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
