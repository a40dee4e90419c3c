"""Two groups of training seeds, compared figure by figure: means, ranges and Welch's t.

A claim such as "SGE beats the per-frame model on hidden voxels" rests on a few training
seeds of each side. This module turns the ``results.json`` files that ``tools/test.py``
writes into the numbers such a claim needs: each side's mean and range (max - min), the
difference of the means, and Welch's unequal-variance t with its Welch-Satterthwaite
degrees of freedom and two-sided p (Welch 1947). With 3 seeds a side, t says how far the
difference stands outside the seeds' own spread; it is a screen, not proof.

Figures are read from a results dict by a dotted path (``"mIoU"``,
``"mIoU_hidden_by_age.1-2.mIoU"``) or as ``"per_class_IoU:car"`` (the entry of a per-class
list named by ``class_names``). Values are x100, as every table of the docs shows them.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
from scipy import stats

__all__ = ["figure", "welch", "compare_groups", "DEFAULT_FIGURES"]

# the figures of docs/results_state.md, in its column order
DEFAULT_FIGURES = ("mIoU", "mIoU_things", "IoU", "STQ", "AQ", "mIoU_hidden", "IoU_hidden",
                   "mIoU_hidden_by_age.1-2.mIoU", "mIoU_hidden_by_age.3-5.mIoU", "mIoU_hidden_by_age.6+.mIoU")


def figure(results: Mapping, name: str) -> float:
    """One figure of a results dict, x100. ``name`` is a dotted path or ``LIST:CLASS``.

    Raises ``KeyError`` naming the figure when the results do not hold it (an older
    results file without the hidden-voxel figures, a class the table does not name).
    """
    if ":" in name:
        list_key, cls = name.split(":", 1)
        names = list(results.get("class_names", ()))
        if list_key not in results or cls not in names:
            raise KeyError(f"figure {name!r}: the results have no {list_key!r} entry for class {cls!r}")
        value = results[list_key][names.index(cls)]
    else:
        value = results
        for part in name.split("."):
            if not isinstance(value, Mapping) or part not in value:
                raise KeyError(f"figure {name!r}: the results have no {part!r}")
            value = value[part]
    if value is None:
        raise KeyError(f"figure {name!r} is null in the results")
    return 100.0 * float(value)


def welch(a: Sequence[float], b: Sequence[float]) -> dict:
    """Welch's t for mean(b) - mean(a).

    Returns ``mean_a``, ``mean_b``, ``range_a``, ``range_b``, ``diff`` (b - a), ``t``, ``df``
    and the two-sided ``p``. ``t``, ``df`` and ``p`` are NaN when either side has fewer than
    2 values or both sides have no spread (t is undefined there); ``t`` is +-inf with p = 0
    when only the spreads are zero but the means differ.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size == 0 or b.size == 0:
        raise ValueError(f"welch: both groups need values (got {a.size} and {b.size})")
    out = {"mean_a": float(a.mean()), "mean_b": float(b.mean()), "range_a": float(np.ptp(a)),
           "range_b": float(np.ptp(b)), "n_a": int(a.size), "n_b": int(b.size)}
    out["diff"] = out["mean_b"] - out["mean_a"]
    nan = {"t": math.nan, "df": math.nan, "p": math.nan}
    if a.size < 2 or b.size < 2:
        return {**out, **nan}
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    se2 = va + vb
    if se2 == 0.0:
        if out["diff"] == 0.0:
            return {**out, **nan}
        return {**out, "t": math.copysign(math.inf, out["diff"]), "df": math.nan, "p": 0.0}
    t = out["diff"] / math.sqrt(se2)
    df = se2 ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    return {**out, "t": float(t), "df": float(df), "p": float(2.0 * stats.t.sf(abs(t), df))}


def compare_groups(group_a: Sequence[Mapping], group_b: Sequence[Mapping],
                   figures: Sequence[str] = DEFAULT_FIGURES) -> list[dict]:
    """One :func:`welch` row per figure (``figure`` names it; ``a`` / ``b`` hold the values)."""
    rows = []
    for name in figures:
        a = [figure(r, name) for r in group_a]
        b = [figure(r, name) for r in group_b]
        rows.append({"figure": name, "a": a, "b": b, **welch(a, b)})
    return rows
