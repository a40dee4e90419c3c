#!/usr/bin/env python
"""Evaluate a checkpoint: stream every validation scene in order and print the paper-style table.

    python tools/test.py configs/cpu_tiny.yaml work_dirs/cpu_tiny/model_final.pth
    python tools/test.py CONFIG CHECKPOINT --save-preds preds/ --out results.json eval.max_scenes=1
    torchrun --nproc_per_node=8 tools/test.py CONFIG CHECKPOINT --ti-arch cuda

CHECKPOINT is a training checkpoint (``checkpoints/iter_*.pth``) or the
weights-only ``model_final.pth``; the EMA weights are used when it has them
(``eval.use_ema=false`` to take the raw ones). Scenes are sharded across ranks
and the metrics reduced. ``--save-preds`` writes ``DIR/<scene>/<sample_token>.npz``
(the format of ``tools/eval_predictions.py``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", help="YAML config the checkpoint was trained with")
    p.add_argument("checkpoint", help="checkpoint file (.pth)")
    p.add_argument("overrides", nargs="*", help="key=value config overrides, e.g. eval.max_scenes=1")
    p.add_argument("--save-preds", metavar="DIR", help="write per-sample predictions here")
    p.add_argument("--out", metavar="JSON", help="results file (default: <checkpoint>.results.json)")
    p.add_argument("--ti-arch", choices=("cpu", "cuda", "auto"), default="auto", help="Taichi / torch device")
    return p.parse_intermixed_args(argv)


def load_weights(model, ckpt: dict, path, use_ema: bool) -> str:
    """Load the EMA (if asked and present) or raw weights; a mismatch names the file."""
    ema = ckpt.get("ema")
    which, state = ("ema", ema["module"]) if use_ema and ema else ("model", ckpt["model"])
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise RuntimeError(f"checkpoint {path} does not fit the model of the config: "
                           f"missing {list(missing)[:5]}, unexpected {list(unexpected)[:5]}")
    return which


def main(argv=None, components=None) -> int:
    args = parse_args(argv)
    from sgetaichi.training import launch

    ctx = launch.start(args.ti_arch)
    from sgetaichi import config as config_mod
    from sgetaichi.metrics import format_table
    from sgetaichi.training import Components
    from sgetaichi.training import distributed as dist_mod
    from sgetaichi.training.checkpoint import CheckpointError, check_encoder_type, load_checkpoint
    from sgetaichi.training.components import class_table_for
    from sgetaichi.training.evaluate import build_metrics, evaluate
    from sgetaichi.training.launch import autocast_context, set_threads

    components = components or Components.default()
    try:
        cfg = config_mod.load_config(args.config, args.overrides, components.model_defaults,
                                     components.build_dataset)
        ckpt = load_checkpoint(args.checkpoint)
        check_encoder_type(ckpt, cfg["model"], args.checkpoint)
    except (config_mod.ConfigError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    set_threads(cfg["train"]["num_threads"])
    kwargs = config_mod.data_kwargs(cfg, "val")
    if "clip_len" in config_mod.data_schema(components.build_dataset):
        kwargs["clip_len"] = None
    dataset = components.build_dataset(**kwargs)
    table = class_table_for(dataset, cfg["data"])
    model = components.build_model(cfg["model"], table).to(ctx.device)
    try:
        which = load_weights(model, ckpt, args.checkpoint, cfg["eval"]["use_ema"])
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    results = evaluate(model, dataset, components.collate, build_metrics(table, cfg["eval"]), cfg["eval"], ctx,
                       ctx.device, lambda: autocast_context(ctx.device, cfg["train"]["amp"]), args.save_preds)
    if ctx.is_main:
        step = (ckpt.get("position") or {}).get("global_step")
        print(format_table(results, title=f"{Path(args.config).name}  {args.checkpoint}  ({which} weights, "
                                          f"step {step}, protocol {cfg['eval']['protocol']})"))
        print(f"{results['num_samples']} samples in {results['num_scenes']} scenes: "
              f"{results['samples_per_s']:.2f} samples/s (model), "
              f"{results['samples_per_s_end_to_end']:.2f} samples/s end to end, {ctx.world_size} rank(s)")
        out = Path(args.out) if args.out else Path(str(args.checkpoint) + ".results.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        results = {**results, "config": str(args.config), "checkpoint": str(args.checkpoint), "weights": which,
                   "global_step": step}
        out.write_text(json.dumps(results, indent=2, default=str))
        print(f"results: {out}")
        if args.save_preds:
            print(f"predictions: {args.save_preds}/<scene>/<sample_token>.npz")
    dist_mod.cleanup(ctx)
    return 0


if __name__ == "__main__":
    sys.exit(main())
