"""Text tables of the metrics in the layout of the paper's Table (values x 100)."""
from __future__ import annotations

_MAIN = (("STQ", "STQ"), ("AQ", "AQ"), ("STQ_1", "STQ1"), ("AQ_1", "AQ1"),
         ("mIoU", "mIoU"), ("mIoU_things", "things"), ("mIoU_stuff", "stuff"), ("IoU", "IoU"))


def _pct(v) -> str:
    return "   -  " if v is None else f"{100.0 * v:6.2f}"


def format_table(results: dict, title: str | None = None) -> str:
    """The main row (STQ, AQ, STQ_1, AQ_1, mIoU all / things / stuff, IoU) and per-class IoU.

    ``results`` is the dict of :meth:`PanopticTrackingMetrics.compute`. Classes
    without ground-truth voxels print "-" (they are not in the means).
    """
    lines = []
    if title:
        lines.append(title)
    lines.append(" | ".join(f"{h:>6}" for _, h in _MAIN))
    lines.append(" | ".join(_pct(results[k]) for k, _ in _MAIN))
    names = results.get("class_names") or [str(i) for i in range(len(results["per_class_IoU"]))]
    lines.append("")
    lines.append("per-class IoU")
    width = max(len(n) for n in names)
    free = results.get("free_class")
    for c, (name, v) in enumerate(zip(names, results["per_class_IoU"])):
        note = "  (not in the means)" if c == free else ""
        lines.append(f"  {name:<{width}}  {_pct(v)}{note}")
    lines.append("")
    lines.append(f"protocol {results.get('protocol')}, {results.get('num_scenes')} scenes, "
                 f"{results.get('num_frames')} frames, {results.get('num_gt_tracks')} gt tracks")
    return "\n".join(lines)


def format_per_scene(results: dict, sort_by: str = "AQ") -> str:
    """One line per scene (worst ``sort_by`` first), from ``compute()`` with ``per_scene=True``."""
    rows = results.get("per_scene")
    if rows is None:
        raise ValueError("results hold no per-scene breakdown; create the metrics with per_scene=True")
    rows = sorted(rows, key=lambda r: r[sort_by])
    width = max([len(str(r["scene"])) for r in rows] + [5])
    lines = [f"{'scene':<{width}}  frames  tracks     STQ      AQ    STQ1     AQ1    mIoU"]
    for r in rows:
        lines.append(f"{str(r['scene']):<{width}}  {r['frames']:6d}  {r['num_gt_tracks']:6d}  "
                     f"{_pct(r['STQ'])}  {_pct(r['AQ'])}  {_pct(r['STQ_1'])}  {_pct(r['AQ_1'])}  "
                     f"{_pct(r['mIoU'])}")
    return "\n".join(lines)
