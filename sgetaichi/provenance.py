"""Where a result came from: the record every results JSON of the tools carries.

A figure nobody can re-run is a rumour. :func:`collect` gathers what a reader needs
to run a result again, and every writer of results (``tools/train.py``'s
``results.json``, ``tools/test.py``, ``tools/eval_predictions.py``, the benchmarks,
``tools/profile_step.py``, ``tools/stream.py``'s summary) stores it under the key
``"provenance"``::

    {"config": "configs/cpu_tiny.yaml", "overrides": ["train.seed=1"],
     "command": ["tools/train.py", "configs/cpu_tiny.yaml", "--seed", "1"],
     "cwd": "/home/me/sgetaichi", "commit": "8592a7e...", "dirty": false,
     "versions": {"python": "3.11.7", "torch": "2.13.0", "taichi": "1.7.4", "numpy": ...},
     "host": {"cpu_count": 2, "usable_cpus": 2, "torch_num_threads": 2, "platform": "Linux-..."},
     "time": "2026-05-09T07:35:25+00:00"}

``commit`` is ``git rev-parse HEAD`` of the checkout this package was imported from
and ``dirty`` whether tracked files differ from it; both are None outside a git
checkout or where git is not installed (never an error). Nothing here imports torch
or taichi: their versions are read from the loaded modules or the installed
distributions.
"""
from __future__ import annotations

import datetime as _dt
import importlib.metadata as _md
import os
import platform
import subprocess
import sys
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
# Taichi and its community forks (engine/_runtime.py imports the first present).
_TAICHI_DISTS = (("taichi", "taichi"), ("taichi_forge", "taichi-forge"), ("gstaichi", "gstaichi"))


def _git(*args: str, cwd: Path = _REPO) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_state(root: Path | str = _REPO) -> tuple[str | None, bool | None]:
    """``(commit, dirty)`` of the git checkout at ``root``; ``(None, None)`` where there is none."""
    root = Path(root)
    commit = _git("rev-parse", "HEAD", cwd=root)
    if not commit:
        return None, None
    status = _git("status", "--porcelain", "--untracked-files=no", cwd=root)
    return commit, (None if status is None else bool(status))


def _version(module: str, dist: str) -> str | None:
    mod = sys.modules.get(module)
    v = getattr(mod, "__version__", None)
    if v is not None:
        return ".".join(map(str, v)) if isinstance(v, tuple) else str(v)
    try:
        return _md.version(dist)
    except _md.PackageNotFoundError:
        return None


def versions() -> dict:
    """Python, torch, taichi (or the fork in use, named) and numpy versions."""
    out = {"python": platform.python_version(), "torch": _version("torch", "torch"), "taichi": None,
           "numpy": _version("numpy", "numpy")}
    loaded = sys.modules.get("taichi")     # engine/_runtime.py registers a fork under this name
    names = [(loaded.__name__, dict(_TAICHI_DISTS).get(loaded.__name__, loaded.__name__))] if loaded else []
    for module, dist in names + list(_TAICHI_DISTS):
        v = _version(module, dist)
        if v is not None:
            out["taichi"] = v if module == "taichi" else f"{dist} {v}"
            break
    return out


def host() -> dict:
    """The machine's thread counts: CPUs, the CPUs this process may use, torch's intra-op threads."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        usable = os.cpu_count()
    torch = sys.modules.get("torch")
    return {"cpu_count": os.cpu_count(), "usable_cpus": usable,
            "torch_num_threads": torch.get_num_threads() if torch is not None else None,
            "platform": platform.platform()}


def tool_command(script, argv=None) -> list[str]:
    """The command a tool ran: ``sys.argv`` when it was run as a script (``argv`` None), else
    ``tools/<script name>`` and the ``argv`` its ``main`` was given (a call from Python)."""
    if argv is None:
        return list(sys.argv)
    return [f"tools/{Path(script).name}", *map(str, argv)]


def collect(config=None, overrides=(), argv=None) -> dict:
    """The provenance record of a result (see the module docstring).

    Args:
        config: the config file the run read (a path), or None for tools without one.
        overrides: its ``key=value`` overrides, as given (seeds and roots that a flag
            set included).
        argv: the whole command (default ``sys.argv``).
    """
    commit, dirty = git_state()
    return {"config": None if config is None else str(config), "overrides": [str(o) for o in overrides],
            "command": [str(a) for a in (sys.argv if argv is None else argv)], "cwd": os.getcwd(),
            "commit": commit, "dirty": dirty, "versions": versions(), "host": host(),
            "time": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}


def stamp(results: dict, config=None, overrides=(), argv=None) -> dict:
    """``results`` with its provenance under ``"provenance"`` (a new dict; ``results`` is unchanged)."""
    return {**results, "provenance": collect(config, overrides, argv)}
