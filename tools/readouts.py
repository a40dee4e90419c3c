#!/usr/bin/env python
"""Which read-out of the model sees which class: per-class IoU of the panoptic output, the fused
volume's voxel head, the splatted Gaussians and the 2D image head, on the val scenes.

    python tools/readouts.py configs/cpu_tiny.yaml checkpoints/cpu_tiny.pth --every 2 --out readouts.json

A thing class the 2D head finds but every 3D read-out calls free (``thing_voxels_called_free``)
is lost in localisation, not recognition. The work is done by ``sgetaichi.training.readouts``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from sgetaichi import cli, provenance


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", help="YAML config the checkpoint was trained with")
    p.add_argument("checkpoint", help="checkpoint file (.pth)")
    p.add_argument("overrides", nargs="*", help="key=value config overrides")
    p.add_argument("--every", type=int, default=1, help="score every N-th frame (all are streamed)")
    p.add_argument("--out", metavar="JSON", help="also write the summary here")
    p.add_argument("--rows", action="store_true",
                   help="also print each thing class's confusion row per read-out (top 5 predicted classes)")
    p.add_argument("--ti-arch", choices=("cpu", "cuda", "auto"), default="auto", help="Taichi / torch device")
    cli.add_debug_flag(p)
    args = p.parse_intermixed_args(argv)
    cli.require_at_least(args, 1, "every")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from sgetaichi.training import launch

    ctx = launch.start(args.ti_arch)
    from sgetaichi import config as config_mod
    from sgetaichi.training import Components
    from sgetaichi.training.checkpoint import check_encoder_type, load_checkpoint
    from sgetaichi.training.components import class_table_for
    from sgetaichi.training.eval_data import build_eval_dataset
    from sgetaichi.training.readouts import readout_confusions, summarise
    from sgetaichi.training.weights import load_weights

    comp = Components.default()
    cfg = config_mod.load_config(args.config, args.overrides, comp.model_defaults, comp.build_dataset)
    ckpt = load_checkpoint(args.checkpoint)
    check_encoder_type(ckpt, cfg["model"], args.checkpoint)
    launch.set_threads(cfg["train"]["num_threads"])
    dataset = build_eval_dataset(cfg, comp)
    table = class_table_for(dataset, cfg["data"])
    from sgetaichi.training.weights import for_checkpoint  # the checkpoint holds every weight

    model = comp.build_model(for_checkpoint(cfg["model"]), table).to(ctx.device)
    load_weights(model, ckpt, args.checkpoint, cfg["eval"]["use_ema"])
    conf = readout_confusions(model, dataset, comp.collate, ctx.device, args.every)
    summary = summarise(conf, model.labels, table.names)
    for name, s in summary.items():
        if name == "depth":
            per = "  ".join(f"{k}={100 * v['within_one_bin']:.0f}%/{v['mean_abs_error_m']:.1f}m"
                            for k, v in s.items())
            print(f"{'depth':11s} argmax bin within one bin / mean |error|, by LiDAR class: {per}")
            continue
        things = "-" if s["things_mIoU"] is None else f"{100 * s['things_mIoU']:.1f}"
        stuff = "-" if s["stuff_mIoU"] is None else f"{100 * s['stuff_mIoU']:.1f}"
        per = "  ".join(f"{k}={100 * v:.1f}" for k, v in s["per_class_IoU"].items())
        print(f"{name:11s} things {things:>5s}  stuff {stuff:>5s}  | {per}")
        if "thing_voxels_called_free" in s:
            free = "  ".join(f"{k}={100 * v:.0f}%" for k, v in s["thing_voxels_called_free"].items())
            print(f"{'':11s} thing voxels called free: {free}")
        if args.rows:
            for cls, row in s["thing_rows"].items():
                print(f"{'':11s} {cls} -> " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in list(row.items())[:5]))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"config": args.config, "checkpoint": args.checkpoint,
                                              "overrides": args.overrides, "every": args.every, **summary,
                                              "provenance": provenance.collect(
                                                  args.config, args.overrides,
                                                  provenance.tool_command(__file__, argv))}, indent=1))
    return 0


if __name__ == "__main__":
    cli.run_main(main)
