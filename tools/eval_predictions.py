#!/usr/bin/env python
"""Score a folder of saved predictions against an Occ3D ground-truth split.

Predictions: one npz per sample at ``<pred_dir>/<scene_name>/<sample_token>.npz``
(keys semantics, instances; see :mod:`sgetaichi.metrics.predictions`). The samples
scored are the split's (or ``--order``'s); a split that does not exist is an error
listing those there are, and a ground-truth sample without a prediction file is an
error (nothing is skipped silently). The work is done by
:func:`sgetaichi.metrics.offline.evaluate_predictions`.

    python tools/eval_predictions.py --format occ3d_nuscenes --root data/occ3d \\
        --split val --pred-dir work/preds --out results.json [--per-scene] [--hidden]

``--hidden`` adds the hidden-voxel figures (voxels the cameras saw in an earlier frame of the
scene but not now: mIoU_hidden, IoU_hidden, mIoU_hidden_by_age; docs/data.md), with the ego
poses and grid of ``annotations.json`` (occ3d_nuscenes only). Score them on the synthetic
world alone: its labels are complete behind occluders, real Occ3D labels there are not.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from sgetaichi import cli, provenance
from sgetaichi.metrics import PROTOCOLS, format_hidden, format_per_scene, format_table
from sgetaichi.metrics.report import scene_sort_key
from sgetaichi.metrics.gt_files import FORMATS, MASKS
from sgetaichi.metrics.offline import evaluate_predictions


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--format", required=True, choices=FORMATS, help="ground-truth layout")
    p.add_argument("--root", required=True, help="dataset root (holds gts/ for nuScenes, <split>/ for Waymo)")
    p.add_argument("--split", default=None, help="split name: the Waymo folder, or annotations.json's "
                                                 "<split>_split list for nuScenes")
    p.add_argument("--pred-dir", required=True, help="folder of <scene>/<sample_token>.npz predictions")
    p.add_argument("--protocol", default="lags", choices=PROTOCOLS)
    p.add_argument("--mask", default="camera", choices=MASKS, help="valid-voxel mask")
    p.add_argument("--order", default=None, help="json: list of scenes, or scene -> list of sample tokens "
                                                 "(instead of a split)")
    p.add_argument("--class-table", default=None, help="class table name (default: the format's)")
    p.add_argument("--per-scene", action="store_true", help="also print/write a per-scene breakdown")
    p.add_argument("--hidden", action="store_true", help="also score hidden voxels (seen earlier, not now); "
                                                          "needs annotations.json's ego poses")
    p.add_argument("--out", default=None, help="write the results as json here")
    cli.add_debug_flag(p)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    results = evaluate_predictions(args.format, args.root, args.pred_dir, args.split, args.protocol, args.mask,
                                   args.order, args.class_table, args.per_scene, args.hidden)
    if args.per_scene:   # listed by scene name (natural order), not in the order they were scored
        results["per_scene"] = sorted(results["per_scene"], key=lambda r: scene_sort_key(r["scene"]))
    print(format_table(results, title=f"{args.format} {args.split or ''} ({args.mask} mask)"))
    if args.hidden:
        print(format_hidden(results))
    if args.per_scene:
        print()
        print(format_per_scene(results, sort_by="scene"))
    print(f"\nscored {results['num_frames']} frames in {time.perf_counter() - t0:.1f} s")
    unscored = results["config"]["unscored_prediction_scenes"]
    if unscored:
        print(f"note: {len(unscored)} prediction scene folder(s) are not in the selected ground truth and "
              f"were not scored: {unscored[:5]}{' ...' if len(unscored) > 5 else ''}")
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        results = provenance.stamp(results, argv=provenance.tool_command(__file__, argv))
        out.write_text(json.dumps(results, indent=2, default=str))
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    cli.run_main(main)
