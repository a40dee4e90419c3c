"""Score a folder of saved predictions against an Occ3D ground-truth split.

Predictions: one npz per sample at ``<pred_dir>/<scene_name>/<sample_token>.npz``
(keys semantics, instances; see :mod:`sgetaichi.metrics.predictions`). Ground
truth and frame order: see :mod:`sgetaichi.metrics.gt_files`. A ground-truth
sample without a prediction file is an error (nothing is skipped silently).

    python tools/eval_predictions.py --format occ3d_nuscenes --root data/occ3d \\
        --split val --pred-dir work/preds --out results.json [--per-scene]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sgetaichi.classes import get_table  # noqa: E402
from sgetaichi.metrics import (PROTOCOLS, PanopticTrackingMetrics, format_per_scene,  # noqa: E402
                               format_table, load_prediction, prediction_path)
from sgetaichi.metrics.gt_files import FORMATS, MASKS, list_samples, read_sample  # noqa: E402

_DEFAULT_TABLE = {"occ3d_nuscenes": "occ3d_nuscenes", "occ3d_waymo": "occ3d_waymo"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--format", required=True, choices=FORMATS, help="ground-truth layout")
    p.add_argument("--root", required=True, help="dataset root (holds gts/ for nuScenes, <split>/ for Waymo)")
    p.add_argument("--split", default=None, help="split name: the Waymo folder, or annotations.json's "
                                                 "<split>_split list for nuScenes")
    p.add_argument("--pred-dir", required=True, help="folder of <scene>/<sample_token>.npz predictions")
    p.add_argument("--protocol", default="lags", choices=PROTOCOLS)
    p.add_argument("--mask", default="camera", choices=MASKS, help="valid-voxel mask")
    p.add_argument("--order", default=None, help="json: list of scenes, or scene -> list of sample tokens")
    p.add_argument("--class-table", default=None, help="class table name (default: the format's)")
    p.add_argument("--per-scene", action="store_true", help="also print/write a per-scene breakdown")
    p.add_argument("--out", default=None, help="write the results as json here")
    return p


def evaluate(fmt: str, root, pred_dir, split=None, protocol="lags", mask="camera", order=None,
             class_table=None, per_scene=False) -> dict:
    """Stream every ground-truth sample and its prediction through the metrics; the results dict."""
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise FileNotFoundError(f"prediction folder {pred_dir} does not exist")
    table = get_table(class_table or _DEFAULT_TABLE[fmt])
    pred_scenes = sorted(p.name for p in pred_dir.iterdir() if p.is_dir())
    samples = list_samples(fmt, root, split, order, scenes=pred_scenes)
    if not samples:
        raise ValueError(f"no ground-truth samples selected (format {fmt}, root {root}, split {split})")
    metrics = PanopticTrackingMetrics(table.num_classes, table.thing_classes, table.free_class,
                                      table.ignore_index, protocol=protocol, class_names=table.names,
                                      per_scene=per_scene)
    for s in samples:
        gt = read_sample(fmt, s, mask)
        path = prediction_path(pred_dir, s.scene, s.token)
        sem, inst = load_prediction(path)
        if sem.shape != gt.semantics.shape:
            raise ValueError(f"prediction file {path} has shape {sem.shape}, ground truth {gt.semantics.shape}")
        try:
            metrics.update(s.scene, sem, inst, gt.semantics, gt.instances, gt.valid)
        except (ValueError, TypeError) as e:
            raise ValueError(f"sample {s.scene}/{s.token} ({path}): {e}") from e
    results = metrics.compute()
    unscored = sorted(set(pred_scenes) - {s.scene for s in samples})
    results["config"] = {"format": fmt, "root": str(root), "split": split, "pred_dir": str(pred_dir),
                         "protocol": protocol, "mask": mask, "class_table": table.name,
                         "unscored_prediction_scenes": unscored}
    return results


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    results = evaluate(args.format, args.root, args.pred_dir, args.split, args.protocol, args.mask,
                       args.order, args.class_table, args.per_scene)
    print(format_table(results, title=f"{args.format} {args.split or ''} ({args.mask} mask)"))
    if args.per_scene:
        print()
        print(format_per_scene(results))
    print(f"\nscored {results['num_frames']} frames in {time.perf_counter() - t0:.1f} s")
    unscored = results["config"]["unscored_prediction_scenes"]
    if unscored:
        print(f"note: {len(unscored)} prediction scene folder(s) are not in the selected ground truth and "
              f"were not scored: {unscored[:5]}{' ...' if len(unscored) > 5 else ''}")
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=2, default=str))
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
