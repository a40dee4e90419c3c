#!/usr/bin/env python
"""Stream a split's frames through a model, one JSON line per frame, with the state carried.

    python tools/stream.py configs/cpu_tiny_sge.yaml checkpoints/cpu_tiny_sge.pth --root data/synthetic_tiny \\
        --split val --out out/stream
    python tools/stream.py CONFIG none --root data/synthetic_test --split val --frames 10000 --loop --out DIR \\
        model.grid.pc_range=[-16,-16,-1,16,16,5.4]       # random weights: a memory / soak run
    python tools/stream.py ... --resume                  # continue a killed run from its last line

Writes ``DIR/stream.jsonl`` (scene, scene_frame, frame, n_slots, n_kept, n_fresh,
mean_confidence, rss_mb, ms, finite per frame; see ``sgetaichi.streaming``) and
``DIR/summary.json`` (memory growth from 100 frames into each process's run, or from the
middle of a shorter run, to its last frame: ``sgetaichi.streaming.memory_summary``;
constant slot count, all finite; ``run`` counts the resumes; the run's provenance).
``--save-preds`` also writes ``DIR/preds/<scene>/<sample_token>.npz``. CHECKPOINT
``none`` streams a randomly initialised model (``--seed``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from sgetaichi import cli, provenance


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", help="YAML config of the model")
    p.add_argument("checkpoint", help="checkpoint file (.pth), or 'none' for random weights")
    p.add_argument("overrides", nargs="*", help="key=value config overrides")
    p.add_argument("--root", help="dataset root (default: the config's data.root)")
    p.add_argument("--split", default="val", help="split to stream (default val)")
    p.add_argument("--frames", type=int, help="stop after this many frames in all")
    p.add_argument("--loop", action="store_true", help="stream the split again and again (with --frames)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--resume", action="store_true", help="continue DIR/stream.jsonl from its last complete line")
    p.add_argument("--save-preds", action="store_true", help="write DIR/preds/<scene>/<token>.npz")
    p.add_argument("--seed", type=int, default=0, help="initialisation seed for CHECKPOINT none")
    p.add_argument("--no-trim", action="store_true",
                   help="do not return the C heap's free pages to the OS at scene starts (to measure what it saves)")
    p.add_argument("--ti-arch", choices=("cpu", "cuda", "auto"), default="auto", help="Taichi / torch device")
    cli.add_debug_flag(p)
    args = p.parse_intermixed_args(argv)
    cli.require_at_least(args, 1, "frames")
    if args.loop and args.frames is None:
        raise cli.CommandError("--loop needs --frames (how many frames in all)")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from sgetaichi.training import launch

    ctx = launch.start(args.ti_arch)
    import torch

    from sgetaichi import config as config_mod
    from sgetaichi import streaming
    from sgetaichi.metrics import prediction_path, save_prediction
    from sgetaichi.training import Components
    from sgetaichi.training.checkpoint import check_encoder_type, load_checkpoint
    from sgetaichi.training.components import class_table_for
    from sgetaichi.training.eval_data import build_eval_dataset
    from sgetaichi.training.weights import load_weights

    comp = Components.default()
    out = Path(args.out)
    try:
        log = streaming.JsonlLog(out / "stream.jsonl", resume=args.resume)
    except FileExistsError as e:
        raise cli.CommandError(str(e)) from None
    overrides = list(args.overrides) + ([f"data.root={args.root}"] if args.root else [])
    cfg = config_mod.load_config(args.config, overrides, comp.model_defaults, comp.build_dataset)
    cfg["data"].setdefault("val", {})["split"] = args.split
    launch.set_threads(cfg["train"]["num_threads"])
    dataset = build_eval_dataset(cfg, comp)      # checks model.grid against the data's grid
    table = class_table_for(dataset, cfg["data"])
    torch.manual_seed(args.seed)
    from sgetaichi.training.weights import for_checkpoint  # the checkpoint holds every weight

    model = comp.build_model(for_checkpoint(cfg["model"]), table).to(ctx.device)
    if args.checkpoint != "none":
        ckpt = load_checkpoint(args.checkpoint)
        check_encoder_type(ckpt, cfg["model"], args.checkpoint)
        load_weights(model, ckpt, args.checkpoint, cfg["eval"]["use_ema"])
    start = log.count
    run = 1 + max((int(r.get("run", 0)) for r in streaming.read_log(log.path)), default=-1) if start else 0
    cli.on_failure(lambda: f"stream.py: {log.count} frames in {log.path} (continue with --resume)")
    def save_one(item, pred):
        token = str(item.get("sample_token", f"{int(item['frame_index']):06d}"))
        save_prediction(prediction_path(out / "preds", str(item["scene"]), token),
                        pred["semantics"][0].cpu().numpy(), pred["instances"][0].cpu().numpy())
    save = save_one if args.save_preds else None
    if start:
        print(f"stream.py: resuming after frame {start - 1} ({log.path})")
    total = args.frames
    with log:
        for rec in streaming.stream(model, dataset, comp.collate, ctx.device, frames=total, loop=args.loop,
                                    start=start, on_prediction=save, trim_memory=not args.no_trim):
            log.write({**rec, "run": run})
            if rec["frame"] % 100 == 0 or (total is not None and rec["frame"] == total - 1):
                print(f"frame {rec['frame']}{'/' + str(total) if total else ''}  {rec['scene']}  "
                      f"kept {rec['n_kept']} fresh {rec['n_fresh']}  rss {rec['rss_mb']:.0f} MiB  "
                      f"{rec['ms']:.0f} ms", flush=True)
    records = streaming.read_log(out / "stream.jsonl")
    summary = streaming.memory_summary(records)
    print(json.dumps(summary))
    summary["provenance"] = provenance.collect(args.config, overrides, provenance.tool_command(__file__, argv))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    cli.run_main(main)
