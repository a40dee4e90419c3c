#!/usr/bin/env python
"""SGE's carried slots by age over one scene: feature norm, per-frame change, centre drift.

    python tools/state_stats.py configs/cpu_tiny_sge.yaml checkpoints/cpu_tiny_sge.pth \\
        --root data/synthetic_tiny --scene scene-0009 --json out/state_stats.json

Streams the scene through the model (the state carried from its first frame) and prints,
per age of the slots (frames since each was sampled): how many there were, their mean
feature norm, how much one frame changes a carried feature (median relative change) and
how far the head moves a carried slot from where its motion alone would keep it (median
drift, metres). The work is done by ``sgetaichi.visualize.state_stats``.
"""
from __future__ import annotations

import argparse
import json

from sgetaichi import cli


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", help="YAML config of the SGE model")
    p.add_argument("checkpoint", help="its checkpoint (.pth), or 'none' for random weights")
    p.add_argument("overrides", nargs="*", help="key=value config overrides")
    p.add_argument("--root", help="dataset root (default: the config's data.root)")
    p.add_argument("--split", default="val", help="split holding the scene (default val)")
    p.add_argument("--scene", help="scene name (default: the split's first scene)")
    p.add_argument("--json", help="also write the table here")
    p.add_argument("--ti-arch", choices=("cpu", "cuda", "auto"), default="auto", help="Taichi / torch device")
    cli.add_debug_flag(p)
    return p.parse_intermixed_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from sgetaichi.training import launch

    ctx = launch.start(args.ti_arch)
    from sgetaichi import provenance
    from sgetaichi.training import Components
    from sgetaichi.training.launch import set_threads
    from sgetaichi.visualize.scene_run import load_model, run_scene, scene_indices
    from sgetaichi.visualize.state_stats import format_age_stats, slot_age_stats

    comp = Components.default()
    overrides = list(args.overrides) + [f"data.val.split={args.split}"]
    loaded, dataset, _ = load_model(args.config, args.checkpoint, overrides, args.root, comp, ctx.device)
    if loaded.cfg["model"]["encoder"]["type"] != "streaming":
        raise cli.CommandError(f"{args.config} is not a streaming (SGE) model: it carries no slots")
    set_threads(loaded.cfg["train"]["num_threads"])
    name, indices = scene_indices(dataset, args.scene)
    records = run_scene(loaded.model, dataset, indices, comp.collate, ctx.device)
    stats = slot_age_stats(records)
    print(f"{args.checkpoint}, scene {name} ({len(records)} frames)")
    print(format_age_stats(stats))
    if args.json:
        res = {"scene": name, "frames": len(records), "by_age": stats,
               "provenance": provenance.collect(args.config, overrides, provenance.tool_command(__file__, argv))}
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    cli.run_main(main)
