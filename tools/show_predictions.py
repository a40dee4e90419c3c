#!/usr/bin/env python
"""Pictures of predictions against the ground truth: BEVs of semantics and instances, side by side.

    python tools/show_predictions.py --format nuscenes --root data/synthetic_tiny --split val \\
        --pred-dir work_dirs/cpu_tiny/preds --out out/pictures --every 10

One PNG per chosen sample (``<out>/<scene>_<frame>.png``): the front camera, then
GT semantics | predicted semantics | GT instances | predicted instances, each a
bird's-eye view (ego forward up, left on the left; dark grey outside mask_camera
for the semantics). Instance colours follow the ids, so a track that keeps its id
keeps its colour from picture to picture. Predictions are read in the format of
``sgetaichi.metrics.predictions`` (what ``tools/test.py --save-preds`` writes).
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def comparison_picture(item: dict, pred_sem, pred_inst, table, title: str = "", bev_px: int = 240):
    """(H, W, 3) uint8 RGB: front camera + GT/pred BEVs of semantics and instances."""
    import cv2
    import numpy as np

    from sgetaichi.data.visualize import _ego_marker, _label, bev_instances, bev_semantics

    sem, inst = item["semantics"].numpy(), item["instances"].numpy()
    mask = item["mask_camera"].numpy()
    views = [
        ("GT semantics", bev_semantics(sem, table.colors, table.free_class, mask)),
        ("predicted semantics", bev_semantics(pred_sem, table.colors, table.free_class, mask)),
        (f"GT instances ({len(np.unique(inst)) - 1})", bev_instances(inst, sem, table.free_class)),
        (f"predicted instances ({len(np.unique(pred_inst)) - 1})", bev_instances(pred_inst, pred_sem, table.free_class)),
    ]
    tiles = [_label(_ego_marker(cv2.resize(v, (bev_px, bev_px), interpolation=cv2.INTER_NEAREST)), name)
             for name, v in views]
    row = np.concatenate(tiles, 1)
    cam = (item["images"][0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    cam = cv2.resize(cam, (row.shape[1], round(cam.shape[0] * row.shape[1] / cam.shape[1])))
    pic = np.concatenate([_label(cam, "front camera"), row], 0)
    if title:
        bar = np.full((18, pic.shape[1], 3), 30, np.uint8)
        pic = np.concatenate([_label(bar, title), pic], 0)
    return pic


def main(argv=None) -> list[str]:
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
    args = ap.parse_args(argv)
    if args.every < 1:
        ap.error("--every must be >= 1")

    import cv2
    import numpy as np

    from sgetaichi.data import build_dataset
    from sgetaichi.data.visualize import class_legend
    from sgetaichi.metrics.predictions import load_prediction, prediction_path

    ds = build_dataset(args.format, args.root, args.split, version=args.version, info_file=args.info_file)
    os.makedirs(args.out, exist_ok=True)
    written = []
    for i, frame in enumerate(ds.frames):
        if len(written) >= args.max_pictures:
            break
        if frame.frame_index % args.every:
            continue
        path = prediction_path(args.pred_dir, frame.scene, frame.token)
        pred_sem, pred_inst = load_prediction(path)
        item = ds[i]
        title = f"{item['scene']} frame {item['frame_index']}  token {item['sample_token'][:8]}"
        pic = comparison_picture(item, pred_sem, pred_inst, ds.table, title)
        pic = np.concatenate([pic, class_legend(ds.table, pic.shape[1])], 0)
        out = os.path.join(args.out, f"{item['scene']}_{item['frame_index']:03d}.png")
        if not cv2.imwrite(out, cv2.cvtColor(pic, cv2.COLOR_RGB2BGR)):
            raise SystemExit(f"show_predictions: could not write {out}")
        written.append(out)
        print(f"wrote {out}", flush=True)
    if not written:
        raise SystemExit(f"show_predictions: no frame of {args.root} [{args.split}] matched --every {args.every}")
    return written


if __name__ == "__main__":
    main()
