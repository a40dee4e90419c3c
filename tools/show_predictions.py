#!/usr/bin/env python
"""Pictures of predictions against the ground truth: BEVs of semantics and instances, side by side.

    python tools/show_predictions.py --format nuscenes --root data/synthetic_tiny --split val \\
        --pred-dir work_dirs/cpu_tiny/preds --out out/pictures --every 10

One PNG per chosen sample (``<out>/<scene>_<frame>.png``): the front camera, then
GT semantics | predicted semantics | GT instances | predicted instances, each a
bird's-eye view (ego forward up, left on the left; dark grey outside mask_camera
for the semantics). Instance colours follow the ids, so a track that keeps its id
keeps its colour from picture to picture. Predictions are read in the format of
``sgetaichi.metrics.predictions`` (what ``tools/test.py --save-preds`` writes); the
picture is :func:`sgetaichi.data.visualize.comparison_picture`.
"""
from __future__ import annotations

import argparse
import os

from sgetaichi import cli


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--format", choices=["nuscenes", "waymo"], required=True)
    ap.add_argument("--root", required=True, help="dataset root")
    ap.add_argument("--split", default="val")
    ap.add_argument("--pred-dir", required=True, help="folder of <scene>/<sample_token>.npz predictions")
    ap.add_argument("--out", required=True, help="folder for the PNGs")
    ap.add_argument("--every", type=int, default=10, help="one picture every N frames of each scene")
    ap.add_argument("--max-pictures", type=int, default=8)
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--info-file", default=None)
    cli.add_debug_flag(ap)
    args = ap.parse_args(argv)
    if args.every < 1:
        ap.error("--every must be >= 1")

    import numpy as np

    from sgetaichi.data import build_dataset
    from sgetaichi.data.visualize import class_legend, comparison_picture, write_png
    from sgetaichi.metrics.predictions import load_prediction, prediction_path

    if not os.path.isdir(args.pred_dir):
        raise cli.CommandError(f"prediction folder {args.pred_dir} does not exist")
    ds = build_dataset(args.format, args.root, args.split, version=args.version, info_file=args.info_file)
    written = []
    for i, frame in enumerate(ds.frames):
        if len(written) >= args.max_pictures:
            break
        if frame.frame_index % args.every:
            continue
        pred_sem, pred_inst = load_prediction(prediction_path(args.pred_dir, frame.scene, frame.token))
        item = ds[i]
        title = f"{item['scene']} frame {item['frame_index']}  token {item['sample_token'][:8]}"
        pic = comparison_picture(item, pred_sem, pred_inst, ds.table, title)
        pic = np.concatenate([pic, class_legend(ds.table, pic.shape[1])], 0)
        written.append(write_png(os.path.join(args.out, f"{item['scene']}_{item['frame_index']:03d}.png"), pic))
        print(f"wrote {written[-1]}", flush=True)
    if not written:
        raise cli.CommandError(f"no frame of {args.root} [{args.split}] matched --every {args.every}")
    return 0


if __name__ == "__main__":
    cli.run_main(main)
