"""What happens to SGE's carried slots frame after frame: their features and centres by age.

:func:`slot_age_stats` reads the :class:`~.scene_run.FrameRecord` list of one scene run
(the streaming encoder's slots with their persistent ``slot_id``) and splits the carried
slots of every frame by their age, the frames since the slot was first sampled:

- ``feat_norm``: the mean L2 norm of the refined query features;
- ``feat_change``: the median of ||f_t - f_{t-1}|| / ||f_{t-1}||, how much one frame
  (feature-aware EMC and the point transformer) rewrites a carried feature;
- ``drift_m``: the median distance in metres between a slot's decoded centre and its
  previous decoded centre moved into this frame by the ego motion (ego_to_global_t^-1
  ego_to_global_{t-1}): where the head moves a slot that its motion alone would keep.

Age 0 is the frame's fresh slots (their norm only). The figures say where the carried
state is kept, rewritten or moved; `tools/make_figures.py` draws the same runs.
"""
from __future__ import annotations

import numpy as np

#: Age bins (frames since the slot was first sampled), inclusive bounds; None = no upper bound.
AGE_BINS = ((0, 0), (1, 1), (2, 2), (3, 5), (6, 10), (11, None))


def _bin_name(lo: int, hi) -> str:
    if hi is None:
        return f"{lo}+"
    return str(lo) if lo == hi else f"{lo}-{hi}"


def slot_age_stats(records) -> dict:
    """Per age bin {"slots", "feat_norm", "feat_change", "drift_m"} over all frames of ``records``.

    ``records``: FrameRecords of one scene in time order whose ``gaussians`` carry ``slot_id``
    (int (K,)), ``feats`` (K, D) and ``means`` (K, 3) ego metres, with ``ego_to_global`` (4, 4).
    A bin with no slot has count 0 and NaN figures; age 0 has no change or drift.
    """
    if not records:
        raise ValueError("slot_age_stats needs at least one frame")
    if records[0].gaussians.slot_id is None:
        raise ValueError("the records carry no slot ids: run a streaming (SGE) model")
    first_seen: dict = {}
    rows = {_bin_name(lo, hi): {"norm": [], "change": [], "drift": []} for lo, hi in AGE_BINS}
    prev = None
    for t, rec in enumerate(records):
        g = rec.gaussians
        ids = np.asarray(g.slot_id)
        feats = np.asarray(g.feats, dtype=np.float64)
        means = np.asarray(g.means, dtype=np.float64)
        norms = np.linalg.norm(feats, axis=1)
        for sid in ids:
            first_seen.setdefault(int(sid), t)
        ages = np.array([t - first_seen[int(s)] for s in ids])
        change = np.full(len(ids), np.nan)
        drift = np.full(len(ids), np.nan)
        if prev is not None:
            p_ids, p_feats, p_means, p_pose = prev
            where = {int(s): k for k, s in enumerate(p_ids)}
            motion = np.linalg.inv(rec.ego_to_global) @ p_pose
            for k, sid in enumerate(ids):
                j = where.get(int(sid))
                if j is None or ages[k] == 0:
                    continue
                change[k] = np.linalg.norm(feats[k] - p_feats[j]) / max(np.linalg.norm(p_feats[j]), 1e-12)
                moved = motion[:3, :3] @ p_means[j] + motion[:3, 3]
                drift[k] = np.linalg.norm(means[k] - moved)
        for lo, hi in AGE_BINS:
            sel = (ages >= lo) & (ages <= (hi if hi is not None else np.inf))
            r = rows[_bin_name(lo, hi)]
            r["norm"].append(norms[sel])
            r["change"].append(change[sel])
            r["drift"].append(drift[sel])
        prev = (ids, feats, means, np.asarray(rec.ego_to_global, dtype=np.float64))
    out = {}
    for name, r in rows.items():
        norm, change, drift = (np.concatenate(r[k]) for k in ("norm", "change", "drift"))
        change, drift = change[np.isfinite(change)], drift[np.isfinite(drift)]
        out[name] = {"slots": int(norm.size),
                     "feat_norm": float(norm.mean()) if norm.size else float("nan"),
                     "feat_change": float(np.median(change)) if change.size else float("nan"),
                     "drift_m": float(np.median(drift)) if drift.size else float("nan")}
    return out


def format_age_stats(stats: dict) -> str:
    """The table of :func:`slot_age_stats`."""
    lines = [f"{'age (frames)':<14}{'slots':>8}{'feat norm':>11}{'change/frame':>14}{'drift (m)':>11}"]
    for name, r in stats.items():
        lines.append(f"{name:<14}{r['slots']:>8}{r['feat_norm']:>11.1f}{r['feat_change']:>14.3f}{r['drift_m']:>11.2f}")
    return "\n".join(lines)


__all__ = ["AGE_BINS", "format_age_stats", "slot_age_stats"]
