#!/usr/bin/env python
"""Two groups of seeds' results, figure by figure: mean (range) of each, difference, Welch's t.

    python tools/compare_seeds.py --a docs/runs/state/pf_R_s{0,1,2}.results.json \\
        --b docs/runs/state/sge_R_s{0,1,2}.results.json --label-a per-frame --label-b SGE \\
        --per-class --json out/sge_vs_pf.json

Reads the ``results.json`` files that ``tools/test.py`` writes (one per training seed) and
prints a markdown table: for each figure (x100) both sides' mean and range, B - A, Welch's t,
its degrees of freedom and the two-sided p. ``--per-class`` adds each class's IoU, and its
hidden-voxel IoU where the results have it, so that a mean cannot hide a class that fails.
The computation is ``sgetaichi.metrics.seed_stats``.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from sgetaichi import cli


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--a", nargs="+", required=True, metavar="JSON", help="side A's results files (one per seed)")
    p.add_argument("--b", nargs="+", required=True, metavar="JSON", help="side B's results files")
    p.add_argument("--label-a", default="A", help="side A's name in the table")
    p.add_argument("--label-b", default="B", help="side B's name in the table")
    p.add_argument("--figures", nargs="+", help="figures to compare (dotted paths or per_class_IoU:CLASS; "
                   "default: the visible and hidden figures of docs/results_state.md)")
    p.add_argument("--per-class", action="store_true", help="also every class's IoU (and hidden IoU)")
    p.add_argument("--json", help="also write the rows here")
    cli.add_debug_flag(p)
    return p.parse_args(argv)


def load(paths) -> list[dict]:
    out = []
    for path in paths:
        try:
            out.append(json.loads(Path(path).read_text()))
        except FileNotFoundError:
            raise cli.CommandError(f"results file not found: {path}") from None
        except json.JSONDecodeError as exc:
            raise cli.CommandError(f"{path} is not a results JSON ({exc})") from None
    return out


def per_class_figures(results: list[dict]) -> list[str]:
    """``per_class_IoU:C`` for every non-free class that every file scores (a class with no
    ground truth in the split has a null IoU), and the same of the hidden IoU where present."""
    names = results[0].get("class_names", [])
    free = results[0].get("free_class")
    figs = []
    for key in ("per_class_IoU", "per_class_IoU_hidden"):
        if all(key in r for r in results):
            figs += [f"{key}:{c}" for i, c in enumerate(names)
                     if i != free and all(r[key][i] is not None for r in results)]
    return figs


def _digits(name: str) -> int:
    return 2 if name.split(".")[0].startswith("AQ") else 1     # AQ is below 1 at CPU scale


def _cell(mean, spread, n, d):
    return f"{mean:.{d}f}" if n == 1 else f"{mean:.{d}f} ({spread:.{d}f})"


def format_rows(rows, label_a, label_b) -> str:
    lines = [f"| figure | {label_a}: mean (range) | {label_b}: mean (range) | {label_b} - {label_a} | Welch's t | df | p |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        t = "-" if math.isnan(r["t"]) else f"{r['t']:.2f}"
        df = "-" if math.isnan(r["df"]) else f"{r['df']:.1f}"
        p = "-" if math.isnan(r["p"]) else f"{r['p']:.3f}"
        d = _digits(r["figure"])
        lines.append(f"| {r['figure']} | {_cell(r['mean_a'], r['range_a'], r['n_a'], d)} | "
                     f"{_cell(r['mean_b'], r['range_b'], r['n_b'], d)} | {r['diff']:+.{d}f} | {t} | {df} | {p} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    from sgetaichi.metrics.seed_stats import DEFAULT_FIGURES, compare_groups

    group_a, group_b = load(args.a), load(args.b)
    figures = list(args.figures or DEFAULT_FIGURES)
    if args.per_class:
        figures += per_class_figures(group_a + group_b)
    try:
        rows = compare_groups(group_a, group_b, figures)
    except KeyError as exc:
        raise cli.CommandError(str(exc.args[0])) from None
    print(format_rows(rows, args.label_a, args.label_b))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"a": {"label": args.label_a, "files": args.a},
                                               "b": {"label": args.label_b, "files": args.b},
                                               "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    cli.run_main(main)
