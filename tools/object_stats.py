#!/usr/bin/env python
"""Per thing class: voxels per instance, frames and tracks, camera visibility, and what a prediction does there.

    # ground truth alone, or with saved predictions (tools/test.py --save-preds DIR)
    python tools/object_stats.py --root data/synthetic_tiny --split val [--pred-dir DIR] --json out.json
    # or stream a checkpoint (its predictions and, with a voxel head, its class probabilities)
    python tools/object_stats.py --model configs/cpu_tiny.yaml checkpoints/cpu_tiny.pth --json out.json \\
        train.num_threads=1

Visible = in ``mask_camera``; the prediction figures are over the visible voxels of each class
(a confusion row: free / the true class / the other classes), the share of instances that get at
least one voxel of their class, and with ``--model`` on a ``model.panoptic.semantics: voxel_head``
model (or any model with the per-voxel head) the head's probability of the true class and of free.
``--model`` streams the config's validation scenes (``data.val.split``; ``eval.max_scenes`` is
honoured) as ``tools/test.py`` does. The work is done by :mod:`sgetaichi.metrics.object_stats`.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sgetaichi import cli


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", help="Occ3D dataset root (holds gts/ and annotations.json)")
    p.add_argument("--split", help="split name (annotations.json's <split>_split)")
    p.add_argument("--format", default="occ3d_nuscenes", choices=("occ3d_nuscenes", "occ3d_waymo"))
    p.add_argument("--pred-dir", help="saved predictions <scene>/<sample_token>.npz to score against the split")
    p.add_argument("--model", nargs=2, metavar=("CONFIG", "CHECKPOINT"),
                   help="stream this checkpoint on the config's validation scenes instead")
    p.add_argument("overrides", nargs="*", help="key=value config overrides (with --model)")
    p.add_argument("--ti-arch", choices=("cpu", "cuda", "auto"), default="cpu", help="Taichi / torch device")
    p.add_argument("--json", metavar="OUT", help="write the statistics here")
    cli.add_debug_flag(p)
    args = p.parse_intermixed_args(argv)
    if args.model is None and (args.root is None or args.split is None):
        raise cli.CommandError("give --root and --split (ground truth, optionally --pred-dir), or --model CONFIG CKPT")
    if args.model is not None and args.pred_dir is not None:
        raise cli.CommandError("--pred-dir and --model exclude each other")
    if args.model is None and args.overrides:
        raise cli.CommandError(f"config overrides {args.overrides} need --model")
    return args


def _from_files(args):
    from sgetaichi.classes import get_table
    from sgetaichi.metrics.gt_files import grid_of, list_samples, read_sample
    from sgetaichi.metrics.object_stats import ObjectStats
    from sgetaichi.metrics.offline import DEFAULT_TABLES
    from sgetaichi.metrics.predictions import load_prediction, prediction_path

    table = get_table(DEFAULT_TABLES[args.format])
    samples = list_samples(args.format, args.root, args.split)
    grid = grid_of(args.format, args.root, "the distance figures") if args.format == "occ3d_nuscenes" else None
    stats = ObjectStats(table, *(_grid_args(grid)))
    for s in samples:
        gt = read_sample(args.format, s, "camera")
        pred = load_prediction(prediction_path(args.pred_dir, s.scene, s.token)) if args.pred_dir else (None, None)
        stats.update(s.scene, gt.semantics, gt.instances, gt.camera, pred[0], pred[1])
    return stats, {"root": args.root, "split": args.split, "format": args.format, "pred_dir": args.pred_dir}


def _grid_args(grid):
    if not grid:
        return None, None
    return float(grid["voxel_size"]), list(grid["range"])[:3]


def _from_model(args):
    import numpy as np
    import torch

    from sgetaichi.training import launch

    ctx = launch.start(args.ti_arch)
    from sgetaichi import config as config_mod
    from sgetaichi.metrics.object_stats import ObjectStats
    from sgetaichi.training import Components
    from sgetaichi.training.batch import to_device
    from sgetaichi.training.checkpoint import check_encoder_type, load_checkpoint
    from sgetaichi.training.components import class_table_for
    from sgetaichi.training.eval_data import build_eval_dataset
    from sgetaichi.training.evaluate import dataset_grid, scene_sequences
    from sgetaichi.training.weights import for_checkpoint, load_weights

    config, checkpoint = args.model
    comp = Components.default()
    cfg = config_mod.load_config(config, args.overrides, comp.model_defaults, comp.build_dataset)
    ckpt = load_checkpoint(checkpoint)
    check_encoder_type(ckpt, cfg["model"], checkpoint)
    launch.set_threads(cfg["train"]["num_threads"])
    dataset = build_eval_dataset(cfg, comp)
    table = class_table_for(dataset, cfg["data"])
    model = comp.build_model(for_checkpoint(cfg["model"]), table).to(ctx.device)
    load_weights(model, ckpt, checkpoint, cfg["eval"]["use_ema"])
    model.eval()
    stats = ObjectStats(table, *(_grid_args(dataset_grid(dataset))))
    order = model.labels.index_to_class.numpy()       # model index -> class id (free last)
    seqs = scene_sequences(dataset)[: cfg["eval"]["max_scenes"] or None]
    with torch.no_grad():
        for scene, indices in seqs:
            state = None
            for i in indices:
                item = dataset[i]
                batch = to_device(comp.collate([item]), ctx.device)
                outputs, state = model(batch, state)
                pred, state = model.predict(outputs, state)
                probs = None
                if "voxel_sem_logits" in outputs:
                    p = outputs["voxel_sem_logits"][0].float().softmax(0).cpu().numpy()
                    probs = np.zeros_like(p)
                    probs[order] = p                           # class-id order
                stats.update(scene, np.asarray(item["semantics"]), np.asarray(item["instances"]),
                             np.asarray(item["mask_camera"]).astype(bool), pred["semantics"][0].cpu().numpy(),
                             pred["instances"][0].cpu().numpy(), probs)
    return stats, {"config": config, "checkpoint": checkpoint, "overrides": list(args.overrides),
                   "split": cfg["data"]["val"]["split"], "max_scenes": cfg["eval"]["max_scenes"],
                   "torch_threads": torch.get_num_threads()}


def main(argv=None) -> int:
    args = parse_args(argv)
    from sgetaichi.metrics.object_stats import format_object_stats

    stats, source = _from_model(args) if args.model else _from_files(args)
    result = stats.compute()
    print(format_object_stats(result))
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"source": source, "command": " ".join(sys.argv), "frames": stats.frames,
                                   "classes": result}, indent=1))
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    cli.run_main(main)
