#!/usr/bin/env python
"""Learning curves and per-class IoU bars of several runs, as PNGs.

    python tools/plot_results.py --logs per-frame=checkpoints/cpu_tiny.log.csv \\
        SGE=checkpoints/cpu_tiny_sge.log.csv --curves docs/figures/learning_curves.png
    python tools/plot_results.py --results per-frame=docs/runs/hidden/shipped_perframe.results.json \\
        SGE=docs/runs/hidden/shipped_sge.results.json --bars docs/figures/per_class_iou.png

``--logs NAME=log.csv ...`` with ``--curves PNG`` draws each run's total loss (``--terms``
adds others) against the iteration; ``--results NAME=results.json ...`` with ``--bars PNG``
draws their per-class IoU, visible and (where the files hold them) hidden voxels. The work
is done by ``sgetaichi.visualize.result_plots``.
"""
from __future__ import annotations

import argparse

from sgetaichi import cli


def _pairs(items, flag):
    out = {}
    for item in items or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise cli.CommandError(f"{flag} takes NAME=PATH pairs, got {item!r}")
        out[name] = path
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--logs", nargs="+", metavar="NAME=LOG", help="training logs (log.csv)")
    p.add_argument("--curves", metavar="PNG", help="write the learning curves here")
    p.add_argument("--terms", nargs="+", default=["loss"], help="loss columns to draw (default: loss)")
    p.add_argument("--window", type=int, default=20, help="running mean over this many logged values")
    p.add_argument("--results", nargs="+", metavar="NAME=JSON", help="results files of tools/test.py")
    p.add_argument("--bars", metavar="PNG", help="write the per-class IoU bars here")
    cli.add_debug_flag(p)
    args = p.parse_args(argv)
    if not (args.curves or args.bars):
        raise cli.CommandError("nothing to draw: give --logs with --curves and/or --results with --bars")
    try:
        import matplotlib
    except ImportError:
        raise cli.CommandError("plot_results.py needs matplotlib: pip install -e '.[viz]'") from None
    matplotlib.use("Agg")
    from sgetaichi.visualize.result_plots import class_bars, learning_curves

    if args.curves:
        logs = _pairs(args.logs, "--logs")
        if not logs:
            raise cli.CommandError("--curves needs --logs NAME=log.csv ...")
        print(f"wrote {learning_curves(logs, args.curves, args.terms, args.window)}")
    if args.bars:
        results = _pairs(args.results, "--results")
        if not results:
            raise cli.CommandError("--bars needs --results NAME=results.json ...")
        print(f"wrote {class_bars(results, args.bars)}")
    return 0


if __name__ == "__main__":
    cli.run_main(main)
