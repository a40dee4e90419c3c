"""Per thing class: how big and how visible its objects are, and what a prediction makes of them.

A diagnostic for classes that score zero: does the ground truth hold them at all, how many
voxels does one instance cover at the grid's resolution, how many of those the cameras see
(``mask_camera``), and, given predictions, which classes the model puts on those visible
voxels (a confusion row: free / the true class / each other class), whether each instance
gets at least one voxel of its class, and, given the model's per-voxel class probabilities,
how much probability the true class and free receive there.

``ObjectStats`` streams frames (any order; instances are keyed by (scene, id), so ids need
only be unique within a scene, as the Occ3D instance files are):

    stats = ObjectStats(table, voxel_size=0.8, origin=(-40, -40, -1))
    for frame in frames:
        stats.update(scene, semantics, instances, camera, pred_semantics=..., pred_instances=...,
                     probs=...)
    result = stats.compute()    # {class name: {...}} for every thing class of the table

Terms. An *occurrence* is one instance in one frame (its voxels there); a *track* is one
instance over its scene; *visible* means in the camera mask (an occurrence is visible when
at least one of its voxels is). The prediction figures count visible voxels only, as the
metrics do. ``tools/object_stats.py`` is the command line.
"""
from __future__ import annotations

from collections import defaultdict

import numpy as np

_QUANTILES = {"min": 0.0, "p10": 0.1, "median": 0.5, "p90": 0.9, "max": 1.0}
# bins of the prediction figures by visible voxels per occurrence (inclusive) and by distance (m, [lo, hi))
SIZE_BINS = ((1, 1), (2, 2), (3, 5), (6, 10), (11, 20), (21, 50), (51, None))
DISTANCE_BINS = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, 40.0), (40.0, None))


def summary(values) -> dict | None:
    """{n, mean, min, p10, median, p90, max} of a sequence of numbers; None when it is empty."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return None
    out = {"n": int(v.size), "mean": float(v.mean())}
    out.update({k: float(np.quantile(v, q)) for k, q in _QUANTILES.items()})
    return out


class ObjectStats:
    """Accumulates per-thing-class ground-truth and prediction statistics over frames.

    Args:
        table: a :class:`sgetaichi.classes.ClassTable` (its thing classes are the ones reported).
        voxel_size: metres per voxel; with ``origin`` it gives each visible occurrence's
            horizontal distance to the ego (the grid's frame origin), else distances are skipped.
        origin: (3,) metres, the corner of voxel [0, 0, 0] (the grid range's minimum).
    """

    def __init__(self, table, voxel_size: float | None = None, origin=None):
        self.table = table
        self.things = list(table.thing_classes)
        self.voxel_size = voxel_size
        self.origin = None if origin is None else np.asarray(origin, dtype=np.float64)
        n = table.num_classes
        self.frames = 0
        self.has_pred = self.has_inst = self.has_probs = False
        self._frames_with = defaultdict(int)          # class -> frames holding an instance
        self._frames_with_visible = defaultdict(int)  # class -> frames holding a visible instance
        self._occ_all = defaultdict(list)             # class -> voxels per occurrence
        self._occ_vis = defaultdict(list)             # class -> visible voxels per visible occurrence
        self._dist = defaultdict(list)                # class -> metres, ego to visible occurrence centre
        self._tracks = defaultdict(set)               # class -> {(scene, id)}
        self._tracks_vis = defaultdict(set)
        self._tracks_hit = defaultdict(set)           # visible tracks with a right-class voxel in some frame
        self._occ_hit = defaultdict(int)              # visible occurrences with a right-class voxel
        self._occ_pred = defaultdict(list)            # (visible voxels, right-class, free, distance or nan)
        self._confusion = {c: np.zeros(n, dtype=np.int64) for c in self.things}   # over visible voxels
        self._with_id = defaultdict(int)              # visible voxels holding a predicted instance id
        self._right_with_id = defaultdict(int)        # ... of the right class and holding an id
        self._p_true = defaultdict(list)              # per visible voxel
        self._p_free = defaultdict(list)
        self._nonfree_row = {c: np.zeros(n, dtype=np.int64) for c in self.things}  # best non-free class

    def update(self, scene, semantics, instances, camera, pred_semantics=None, pred_instances=None,
               probs=None) -> None:
        """Add one frame.

        Args:
            scene: the scene name (instance ids are per scene).
            semantics: (X, Y, Z) int class ids; instances: (X, Y, Z) int ids, 0 = none.
            camera: (X, Y, Z) bool, the voxels the cameras see (``mask_camera``).
            pred_semantics: (X, Y, Z) predicted class ids, or None.
            pred_instances: (X, Y, Z) predicted instance ids (0 = none), or None.
            probs: (C, X, Y, Z) float per-class probabilities in class-id order of the table
                (free included, summing to 1 per voxel), or None.
        """
        sem = np.asarray(semantics)
        inst = np.asarray(instances)
        cam = np.asarray(camera).astype(bool)
        if inst.shape != sem.shape or cam.shape != sem.shape:
            raise ValueError(f"shapes differ: semantics {sem.shape}, instances {inst.shape}, camera {cam.shape}")
        for name, a in (("pred_semantics", pred_semantics), ("pred_instances", pred_instances)):
            if a is not None and np.shape(a) != sem.shape:
                raise ValueError(f"{name} has shape {np.shape(a)}, semantics {sem.shape}")
        if probs is not None and (np.ndim(probs) != 4 or np.shape(probs)[1:] != sem.shape
                                  or np.shape(probs)[0] != self.table.num_classes):
            raise ValueError(f"probs must be ({self.table.num_classes}, *{sem.shape}), got {np.shape(probs)}")
        self.frames += 1
        self.has_pred |= pred_semantics is not None
        self.has_inst |= pred_instances is not None
        self.has_probs |= probs is not None
        free, names = self.table.free_class, self.table.names
        nonfree = np.array([c for c in range(self.table.num_classes) if c != free])
        for c in self.things:
            cls_mask = (sem == c) & (inst > 0)
            if not cls_mask.any():
                continue
            self._frames_with[c] += 1
            ids = np.unique(inst[cls_mask])
            any_visible = False
            for i in ids:
                where = cls_mask & (inst == i)
                vis = where & cam
                nv = int(vis.sum())
                dist = float("nan")
                key = (str(scene), int(i))
                self._occ_all[c].append(int(where.sum()))
                self._tracks[c].add(key)
                if nv == 0:
                    continue
                any_visible = True
                self._occ_vis[c].append(nv)
                self._tracks_vis[c].add(key)
                if self.voxel_size is not None and self.origin is not None:
                    centre = self.origin[:2] + (np.argwhere(vis)[:, :2].mean(0) + 0.5) * self.voxel_size
                    dist = float(np.hypot(*centre))
                    self._dist[c].append(dist)
                if pred_semantics is not None:
                    ps = np.asarray(pred_semantics)[vis]
                    self._confusion[c] += np.bincount(ps.astype(np.int64), minlength=self.table.num_classes)[
                        : self.table.num_classes]
                    self._occ_pred[c].append((nv, int((ps == c).sum()), int((ps == free).sum()), dist))
                    if (ps == c).any():
                        self._occ_hit[c] += 1
                        self._tracks_hit[c].add(key)
                    if pred_instances is not None:
                        pid = np.asarray(pred_instances)[vis] > 0
                        self._with_id[c] += int(pid.sum())
                        self._right_with_id[c] += int((pid & (ps == c)).sum())
                if probs is not None:
                    p = np.asarray(probs)[:, vis]          # (C, nv)
                    self._p_true[c].extend(p[c].tolist())
                    self._p_free[c].extend(p[free].tolist())
                    self._nonfree_row[c] += np.bincount(nonfree[p[nonfree].argmax(0)], minlength=len(names))
            if any_visible:
                self._frames_with_visible[c] += 1

    def compute(self) -> dict:
        """{class name: statistics} for every thing class of the table (zeros where it is absent).

        Per class: ``frames_with_instance`` / ``frames_with_visible_instance`` (of ``frames``),
        ``tracks`` / ``tracks_visible``, ``occurrences`` / ``occurrences_visible``,
        ``voxels_per_occurrence`` (all its voxels) and ``visible_voxels_per_occurrence`` (visible
        occurrences only) as :func:`summary` dicts, ``visible_voxel_fraction`` (visible / all
        voxels of the class), ``distance_m`` (visible occurrences; with a grid). With predictions:
        ``visible_voxels``, ``confusion`` ({class name: share of the visible voxels predicted as
        it}, largest first, zeros left out), ``predicted_free`` / ``predicted_true`` /
        ``predicted_other`` shares, ``occurrences_hit`` / ``tracks_hit`` (share of the visible
        occurrences / tracks with at least one visible voxel predicted as the class),
        ``by_visible_voxels`` (and with a grid ``by_distance_m``): the visible occurrences in bins of
        their visible voxel count (:data:`SIZE_BINS`) or distance (:data:`DISTANCE_BINS`), each
        {bin, occurrences, visible_voxels, predicted_true, predicted_free, occurrences_hit}; with
        predicted instances ``with_instance_id`` / ``true_class_with_instance_id`` (shares of the
        visible voxels); with probabilities ``p_true`` and ``p_free`` (:func:`summary` over the
        visible voxels), ``nonfree_argmax`` ({class name: share of the visible voxels whose most
        probable non-free class it is}, largest first) and ``nonfree_argmax_true`` (that share for
        the true class: what the class would get if occupancy were given).
        """
        names = self.table.names
        out = {}
        for c in self.things:
            all_vox = int(np.sum(self._occ_all[c]))
            vis_vox = int(np.sum(self._occ_vis[c]))
            r = {"frames": self.frames,
                 "frames_with_instance": self._frames_with[c],
                 "frames_with_visible_instance": self._frames_with_visible[c],
                 "tracks": len(self._tracks[c]),
                 "tracks_visible": len(self._tracks_vis[c]),
                 "occurrences": len(self._occ_all[c]),
                 "occurrences_visible": len(self._occ_vis[c]),
                 "voxels_per_occurrence": summary(self._occ_all[c]),
                 "visible_voxels_per_occurrence": summary(self._occ_vis[c]),
                 "visible_voxel_fraction": vis_vox / all_vox if all_vox else None}
            if self.voxel_size is not None and self.origin is not None:
                r["distance_m"] = summary(self._dist[c])
            if self.has_pred:
                row = self._confusion[c]
                tot = int(row.sum())
                r["visible_voxels"] = tot
                share = row / tot if tot else np.zeros_like(row, dtype=np.float64)
                order = np.argsort(-row, kind="stable")
                r["confusion"] = {names[k]: float(share[k]) for k in order if row[k] > 0}
                free = self.table.free_class
                r["predicted_free"] = float(share[free]) if tot else None
                r["predicted_true"] = float(share[c]) if tot else None
                r["predicted_other"] = float(1.0 - share[free] - share[c]) if tot else None
                nocc, ntr = len(self._occ_vis[c]), len(self._tracks_vis[c])
                r["occurrences_hit"] = self._occ_hit[c] / nocc if nocc else None
                r["tracks_hit"] = len(self._tracks_hit[c]) / ntr if ntr else None
                occ = np.asarray(self._occ_pred[c], dtype=np.float64).reshape(-1, 4)
                r["by_visible_voxels"] = _binned(occ, occ[:, 0], SIZE_BINS, inclusive=True)
                if self.voxel_size is not None and self.origin is not None:
                    r["by_distance_m"] = _binned(occ, occ[:, 3], DISTANCE_BINS, inclusive=False)
                if self.has_inst:
                    r["with_instance_id"] = self._with_id[c] / tot if tot else None
                    r["true_class_with_instance_id"] = self._right_with_id[c] / tot if tot else None
            if self.has_probs:
                r["p_true"] = summary(self._p_true[c])
                r["p_free"] = summary(self._p_free[c])
                row = self._nonfree_row[c]
                n = int(row.sum())
                r["nonfree_argmax_true"] = float(row[c] / n) if n else None
                r["nonfree_argmax"] = {names[k]: float(row[k] / n) for k in np.argsort(-row, kind="stable")
                                       if row[k] > 0}
            out[names[c]] = r
        return out


def _binned(occ: np.ndarray, key: np.ndarray, bins, inclusive: bool) -> list[dict]:
    """Prediction shares of the visible occurrences ``occ`` (rows: visible voxels, right-class voxels,
    free voxels, distance) grouped by ``key`` into ``bins`` ((lo, hi), hi None = open; ``inclusive``:
    lo <= key <= hi, else lo <= key < hi); empty bins are left out."""
    out = []
    for lo, hi in bins:
        sel = key >= lo
        if hi is not None:
            sel &= (key <= hi) if inclusive else (key < hi)
        if not sel.any():
            continue
        o = occ[sel]
        tot = o[:, 0].sum()
        name = f"{lo:g}+" if hi is None else (f"{lo:g}" if inclusive and lo == hi else
                                              f"{lo:g}-{hi:g}")
        out.append({"bin": name, "occurrences": int(sel.sum()), "visible_voxels": int(tot),
                    "predicted_true": float(o[:, 1].sum() / tot), "predicted_free": float(o[:, 2].sum() / tot),
                    "occurrences_hit": float((o[:, 1] > 0).mean())})
    return out


def format_object_stats(result: dict) -> str:
    """A plain-text table of :meth:`ObjectStats.compute` (one row per class)."""
    def med(s, key="median", fmt="{:.0f}"):
        return "-" if s is None else fmt.format(s[key])

    lines = [f"{'class':21s} {'frames':>11s} {'tracks':>7s} {'occ':>9s} {'vox med [min-max]':>19s} "
             f"{'vis med [min-max]':>19s} {'vis%':>5s} {'dist m':>6s}"]
    for name, r in result.items():
        a, v = r["voxels_per_occurrence"], r["visible_voxels_per_occurrence"]
        rng = lambda s: "-" if s is None else f"{s['median']:.0f} [{s['min']:.0f}-{s['max']:.0f}]"  # noqa: E731
        frac = "-" if r["visible_voxel_fraction"] is None else f"{100 * r['visible_voxel_fraction']:.0f}"
        lines.append(f"{name:21s} {r['frames_with_visible_instance']:>4d}/{r['frames_with_instance']:>3d}/"
                     f"{r['frames']:<3d}{r['tracks_visible']:>3d}/{r['tracks']:<3d} "
                     f"{r['occurrences_visible']:>4d}/{r['occurrences']:<4d} {rng(a):>19s} {rng(v):>19s} "
                     f"{frac:>5s} {med(r.get('distance_m'), fmt='{:.1f}'):>6s}")
    lines.append("frames: with a visible instance / with any / all; tracks and occ(urrences): visible / all; "
                 "vox: voxels per occurrence; vis: visible voxels per visible occurrence")
    if any("confusion" in r for r in result.values()):
        lines.append("")
        lines.append(f"{'class':21s} {'vis vox':>8s} {'free%':>6s} {'true%':>6s} {'other%':>6s} {'occ hit':>7s} "
                     f"{'trk hit':>7s} {'id%':>5s} {'p_true':>7s} {'p_free':>7s} {'nf-argmax%':>10s}  top others")
        for name, r in result.items():
            if "confusion" not in r:
                continue
            pct = lambda x: "-" if x is None else f"{100 * x:.1f}"  # noqa: E731
            others = ", ".join(f"{k} {100 * s:.1f}" for k, s in r["confusion"].items()
                               if k not in (name, "free"))[:60]
            pt, pf = r.get("p_true"), r.get("p_free")
            lines.append(f"{name:21s} {r['visible_voxels']:>8d} {pct(r['predicted_free']):>6s} "
                         f"{pct(r['predicted_true']):>6s} {pct(r['predicted_other']):>6s} "
                         f"{pct(r['occurrences_hit']):>7s} {pct(r['tracks_hit']):>7s} "
                         f"{pct(r.get('with_instance_id')):>5s} {med(pt, 'mean', '{:.3f}'):>7s} "
                         f"{med(pf, 'mean', '{:.3f}'):>7s} {pct(r.get('nonfree_argmax_true')):>10s}  {others}")
        lines.append("shares of the visible voxels; occ/trk hit: visible occurrences / tracks with >= 1 voxel of the "
                     "true class; id%: voxels holding a predicted instance id; p_true / p_free: mean probability; "
                     "nf-argmax%: voxels whose most probable non-free class is the true one")
    for key, what in (("by_visible_voxels", "visible voxels per occurrence"), ("by_distance_m", "distance (m)")):
        rows = [(name, r[key]) for name, r in result.items() if r.get(key)]
        if rows:
            lines.append("")
            lines.append(f"by {what}: bin occurrences true% / free% / hit%")
            for name, bins in rows:
                lines.append(f"  {name:21s} " + "  ".join(
                    f"{b['bin']}: {b['occurrences']} {100 * b['predicted_true']:.0f}/{100 * b['predicted_free']:.0f}/"
                    f"{100 * b['occurrences_hit']:.0f}" for b in bins))
    rows = [(name, r["nonfree_argmax"]) for name, r in result.items() if r.get("nonfree_argmax")]
    if rows:
        lines.append("")
        lines.append("most probable non-free class on the visible voxels (the class each would get were it occupied):")
        for name, row in rows:
            lines.append(f"  {name:21s} " + ", ".join(f"{k} {100 * v:.1f}" for k, v in list(row.items())[:5]))
    return "\n".join(lines)
