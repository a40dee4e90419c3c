#!/usr/bin/env python
"""Pre-train a config's image part (backbone, neck, depth / context head, 2D class head) on the
training split's images alone, against LiDAR depth and LiDAR-projected voxel classes.

    python tools/pretrain_image.py configs/cpu_tiny.yaml --iters 1500 --out checkpoints/cpu_tiny_image.pth
    python tools/train.py configs/cpu_tiny.yaml model.image_pretrained=checkpoints/cpu_tiny_image.pth

The file holds the image part's weights under the model's own names; ``model.image_pretrained``
loads it when the model is built. ``--resume`` continues from ``OUT.state.pth`` (written every
``--save-every`` iterations). Afterwards the depth (argmax bin within one bin of LiDAR) and
2D class IoU on the val split, per class, go to ``OUT.readouts.json``. The work is done by ``sgetaichi.training.image_pretrain``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sgetaichi import cli, provenance


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", help="YAML config whose model (and data.train split) to use")
    p.add_argument("overrides", nargs="*", help="key=value config overrides")
    p.add_argument("--out", required=True, help="where to write the image part (.pth)")
    p.add_argument("--iters", type=int, default=1500, help="iterations (default 1500)")
    p.add_argument("--batch-size", type=int, default=2, help="frames per iteration (default 2)")
    p.add_argument("--lr", type=float, default=2e-3, help="AdamW peak rate, cosine to 1%% (default 2e-3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-every", type=int, default=100, help="resumable state every N iterations")
    p.add_argument("--resume", action="store_true", help="continue from OUT.state.pth if it exists")
    p.add_argument("--val-every", type=int, default=4,
                   help="then score depth and 2D classes on every N-th val frame into OUT.readouts.json (0 = skip)")
    p.add_argument("--ti-arch", choices=("cpu", "cuda", "auto"), default="auto", help="Taichi / torch device")
    cli.add_debug_flag(p)
    args = p.parse_intermixed_args(argv)
    cli.require_at_least(args, 0, "val_every")
    cli.require_at_least(args, 1, "iters", "batch_size", "save_every")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from sgetaichi.training import launch

    ctx = launch.start(args.ti_arch)
    from sgetaichi import config as config_mod
    from sgetaichi.training import Components
    from sgetaichi.training.image_pretrain import pretrain_image

    comp = Components.default()
    cfg = config_mod.load_config(args.config, args.overrides, comp.model_defaults, comp.build_dataset)
    launch.set_threads(cfg["train"]["num_threads"])
    launch.seed_everything(args.seed)

    def progress(it, total, vals):
        if it % 20 == 0 or it == total:
            print(f"image pre-training {it}/{total}: loss {vals['loss']:.3f} (depth {vals['depth']:.3f}, "
                  f"2D classes {vals['image_sem']:.3f})", file=sys.stderr, flush=True)

    summary = pretrain_image(cfg, comp, args.out, args.iters, args.batch_size, args.lr, args.seed, ctx.device,
                             args.resume, args.save_every, progress)
    print(json.dumps({"out": args.out, **summary}))
    if args.val_every:
        from sgetaichi.training.components import class_table_for
        from sgetaichi.training.eval_data import build_eval_dataset
        from sgetaichi.training.readouts import image_part_confusions, summarise

        dataset = build_eval_dataset(cfg, comp)
        table = class_table_for(dataset, cfg["data"])
        model = comp.build_model({**cfg["model"], "image_pretrained": args.out}, table).to(ctx.device)
        res = summarise(image_part_confusions(model, dataset, comp.collate, ctx.device, args.val_every),
                        model.labels, table.names)
        depth = "  ".join(f"{k}={100 * v['within_one_bin']:.0f}%" for k, v in res["depth"].items())
        iou = "  ".join(f"{k}={100 * v:.1f}" for k, v in res["image"]["per_class_IoU"].items())
        print(f"val depth within one bin: {depth}\nval 2D class IoU: {iou}")
        path = Path(args.out).with_name(Path(args.out).name + ".readouts.json")
        path.write_text(json.dumps({"config": args.config, "overrides": args.overrides, "iters": args.iters,
                                    "seed": args.seed, "every": args.val_every, **summary, **res,
                                    "provenance": provenance.collect(args.config, args.overrides,
                                                                     provenance.tool_command(__file__, argv))},
                                   indent=1))
    return 0


if __name__ == "__main__":
    cli.run_main(main)
