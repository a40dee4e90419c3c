"""Text tables of the metrics in the layout of the paper's Table (values x 100)."""
from __future__ import annotations

import re

_MAIN = (("STQ", "STQ"), ("AQ", "AQ"), ("STQ_1", "STQ1"), ("AQ_1", "AQ1"),
         ("mIoU", "mIoU"), ("mIoU_things", "things"), ("mIoU_stuff", "stuff"), ("IoU", "IoU"))


def _pct(v) -> str:
    return "   -  " if v is None else f"{100.0 * v:6.2f}"


def format_table(results: dict, title: str | None = None) -> str:
    """The main row (STQ, AQ, STQ_1, AQ_1, mIoU all / things / stuff, IoU) and a per-class table.

    ``results`` is the dict of :meth:`PanopticTrackingMetrics.compute`. The per-class
    table gives every class's IoU and, for thing classes, the AQ over that class's gt
    tracks and their number, so that one sees which objects are tracked. Classes
    without ground-truth voxels (or tracks) print "-" (they are not in the means).
    """
    lines = []
    if title:
        lines.append(title)
    lines.append(" | ".join(f"{h:>6}" for _, h in _MAIN))
    lines.append(" | ".join(_pct(results[k]) for k, _ in _MAIN))
    names = results.get("class_names") or [str(i) for i in range(len(results["per_class_IoU"]))]
    things = set(results.get("thing_classes") or [])
    aq = results.get("per_class_AQ") or [None] * len(names)
    tracks = results.get("per_class_num_gt_tracks") or [0] * len(names)
    width = max(len(n) for n in names + ["class"])
    free = results.get("free_class")
    lines.append("")
    lines.append(f"  {'class':<{width}}     IoU      AQ  gt tracks")
    rows = [c for c in range(len(names)) if c in things] + [c for c in range(len(names)) if c not in things]
    for c in rows:
        v = results["per_class_IoU"][c]
        if c in things:
            tail = f"  {_pct(aq[c])}  {tracks[c]:9d}"
        else:
            tail = "  (not in the means)" if c == free else ""
        lines.append(f"  {names[c]:<{width}}  {_pct(v)}{tail}")
    lines.append("")
    lines.append(f"protocol {results.get('protocol')}, {results.get('num_scenes')} scenes, "
                 f"{results.get('num_frames')} frames, {results.get('num_gt_tracks')} gt tracks; things "
                 f"first (AQ per thing class over its gt tracks), then stuff")
    return "\n".join(lines)


def scene_sort_key(name) -> list:
    """Natural order of scene names: ``scene-2`` before ``scene-10``, ``val-0001`` before ``val-0002``."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(name))]


def format_per_scene(results: dict, sort_by: str = "AQ") -> str:
    """One line per scene, from ``compute()`` with ``per_scene=True``: worst ``sort_by`` first,
    or ``sort_by="scene"`` in the scenes' natural name order (:func:`scene_sort_key`)."""
    rows = results.get("per_scene")
    if rows is None:
        raise ValueError("results hold no per-scene breakdown; create the metrics with per_scene=True")
    if sort_by == "scene":
        rows = sorted(rows, key=lambda r: scene_sort_key(r["scene"]))
    else:
        rows = sorted(rows, key=lambda r: r[sort_by])
    width = max([len(str(r["scene"])) for r in rows] + [5])
    lines = [f"{'scene':<{width}}  frames  tracks     STQ      AQ    STQ1     AQ1    mIoU"]
    for r in rows:
        lines.append(f"{str(r['scene']):<{width}}  {r['frames']:6d}  {r['num_gt_tracks']:6d}  "
                     f"{_pct(r['STQ'])}  {_pct(r['AQ'])}  {_pct(r['STQ_1'])}  {_pct(r['AQ_1'])}  "
                     f"{_pct(r['mIoU'])}")
    return "\n".join(lines)


def format_hidden(results: dict) -> str:
    """The hidden-voxel figures of ``compute()`` with ``hidden=True`` (values x 100), one line in all
    and one per age bin (frames since the voxel was last visible)."""
    if "mIoU_hidden" not in results:
        raise ValueError("results hold no hidden-voxel figures; create the metrics with hidden=True")
    lines = [f"hidden voxels (seen earlier, not now): mIoU {_pct(results['mIoU_hidden']).strip()}, "
             f"IoU {_pct(results['IoU_hidden']).strip()}, {results['num_hidden_voxels']} voxels"]
    for label, row in results["mIoU_hidden_by_age"].items():
        lines.append(f"  last seen {label:>3} frames ago: mIoU {_pct(row['mIoU'])}, IoU {_pct(row['IoU'])}, "
                     f"{row['num_voxels']} voxels")
    return "\n".join(lines)
