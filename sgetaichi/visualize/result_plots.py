"""Plots of training and evaluation results: learning curves from log.csv, per-class IoU bars.

:func:`learning_curves` draws the total loss (and, where logged, chosen terms) of one or
more training runs against the iteration, smoothed by a running mean; :func:`class_bars`
draws each run's per-class IoU (x100) side by side, visible voxels and, where the results
hold them, hidden voxels. Both read the files the tools write (``<work_dir>/log.csv``,
``tools/test.py``'s results JSON) and save one PNG.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np


def read_log(path) -> dict:
    """{column: float array} of a training ``log.csv`` (the ``stage`` column as strings)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such training log")
    with path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: the log has no rows")
    out = {}
    for key in rows[0]:
        vals = [r[key] for r in rows]
        out[key] = np.array(vals) if key == "stage" else np.array([float(v) if v not in ("", None) else np.nan
                                                                   for v in vals])
    return out


def running_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last ``window`` values at each point (fewer at the start); NaNs are skipped."""
    x = np.asarray(x, dtype=np.float64)
    ok = np.isfinite(x)
    c = np.cumsum(np.where(ok, x, 0.0))
    n = np.cumsum(ok)
    lo = np.maximum(np.arange(len(x)) - window, -1)
    sums = c - np.where(lo >= 0, c[np.maximum(lo, 0)], 0.0)
    counts = n - np.where(lo >= 0, n[np.maximum(lo, 0)], 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / counts, np.nan)


def _save(fig, out) -> str:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return str(out)


def learning_curves(runs: dict, out, terms=("loss",), window: int = 20) -> str:
    """One panel per loss term, one line per run ({name: log.csv path}); returns the PNG path."""
    import matplotlib.pyplot as plt

    logs = {name: read_log(p) for name, p in runs.items()}
    fig, axes = plt.subplots(1, len(terms), figsize=(5.0 * len(terms), 3.6), squeeze=False)
    for ax, term in zip(axes[0], terms):
        for name, log in logs.items():
            if term not in log:
                continue
            ax.plot(log["global_step"], running_mean(log[term], window), label=name, lw=1.2)
            switch = np.nonzero(log["stage"] != log["stage"][0])[0]
            if switch.size:
                ax.axvline(log["global_step"][switch[0]], color="0.7", lw=0.8, ls="--")
        ax.set_xlabel("iteration (dashed: the clip stage starts)")
        ax.set_ylabel(term)
        ax.set_title(f"{term}, running mean of {window} logged values", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, out)


def class_rows(results: dict, key: str = "per_class_IoU") -> dict:
    """{class name: IoU x100} of a results JSON, classes without ground truth (None) left out."""
    if key not in results:
        raise KeyError(f"the results have no {key!r} (keys: {sorted(results)[:8]} ...)")
    return {n: 100.0 * v for n, v in zip(results["class_names"], results[key]) if v is not None}


def class_bars(runs: dict, out, hidden: bool = True) -> str:
    """Per-class IoU bars of several results JSONs ({name: path}); a second panel for hidden voxels."""
    import matplotlib.pyplot as plt

    res = {name: json.loads(Path(p).read_text()) for name, p in runs.items()}
    panels = [("per_class_IoU", "visible voxels (mask_camera)")]
    if hidden and all("per_class_IoU_hidden" in r for r in res.values()):
        panels.append(("per_class_IoU_hidden", "hidden voxels (seen earlier, not now)"))
    fig, axes = plt.subplots(len(panels), 1, figsize=(11.0, 3.2 * len(panels)), squeeze=False)
    for ax, (key, title) in zip(axes[:, 0], panels):
        rows = {name: class_rows(r, key) for name, r in res.items()}
        names = [c for c in next(iter(res.values()))["class_names"] if any(c in r for r in rows.values())]
        x = np.arange(len(names))
        w = 0.8 / max(len(rows), 1)
        for i, (run, r) in enumerate(rows.items()):
            ax.bar(x + (i - (len(rows) - 1) / 2) * w, [r.get(c, 0.0) for c in names], w, label=run)
        ax.set_xticks(x, names, rotation=35, ha="right", fontsize=8)
        ax.set_ylabel("IoU x100")
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, out)


__all__ = ["class_bars", "class_rows", "learning_curves", "read_log", "running_mean"]
