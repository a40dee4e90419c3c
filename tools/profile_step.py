#!/usr/bin/env python
"""Profile a config's training iteration on its real data: where the step's time goes.

    python tools/profile_step.py configs/cpu_tiny.yaml --ti-arch cpu --iters 10 --top-ops 25
    python tools/profile_step.py configs/cpu_tiny_sge.yaml --ti-arch cpu --stage multi train.num_threads=1
    python tools/profile_step.py configs/cpu_tiny.yaml --ti-arch cpu --iters 8 \
        --compare "model.fusion.channels=32"  --compare "train.num_threads=1"
    python tools/profile_step.py configs/cpu_tiny_sge.yaml --ti-arch cpu --stage eval --cpu-clock

With ``--compare OVERRIDES`` (repeatable; space-separated key=value pairs, added to the
common overrides) the config is built once more per variant and the variants take turns,
one iteration each (today's path, then each new one, and again), so every variant runs
under the same host load; the table gives medians and ratios to today's path.

Runs ``--warmup`` untimed then ``--iters`` timed iterations of the trainer's own step
(forward, losses, backward, optimiser), and prints seconds per iteration split into
data loading, each sub-module's forward, the losses, the backward pass and the
optimiser step. ``--stage eval`` times the test-time forward instead: the model and
its panoptic read-out (``predict``) in eval mode without gradients, over the val scenes
in order with the state carried, as ``tools/test.py`` runs them (metrics not computed).
``--top-ops N`` adds the N operators with the most self CPU time from
a ``torch.profiler`` pass. Nothing is saved but ``--json``. ``tools/bench_model.py``
times the model on random inputs instead, beside SGE and the paper-scale config.
The work is done by ``sgetaichi.training.step_profile``.
"""
from __future__ import annotations

import argparse
import json
import tempfile

from sgetaichi import cli


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", help="YAML config (see configs/)")
    p.add_argument("overrides", nargs="*", help="key=value config overrides, e.g. train.num_threads=1")
    p.add_argument("--stage", choices=("single", "multi", "eval"), default="single",
                   help="which stage's training step, or eval: the test-time forward and read-out over the val "
                        "scenes, the state carried (default single)")
    p.add_argument("--iters", type=int, default=10, help="timed iterations (default 10)")
    p.add_argument("--warmup", type=int, default=3, help="untimed iterations first (Taichi compiles; default 3)")
    p.add_argument("--top-ops", type=int, default=0, help="also list this many operators by self CPU time")
    p.add_argument("--op-iters", type=int, default=2, help="iterations of the profiler pass (default 2)")
    p.add_argument("--by-shape", action="store_true", help="split the operator list by input shapes (one row "
                                                          "per layer size)")
    p.add_argument("--by-kind", action="store_true", help="also sum every operator of the profiler pass by kind "
                                                         "(3D / 2D convolutions, matrix products, Taichi kernels, passes "
                                                         "over large tensors, small operators)")
    p.add_argument("--compare", action="append", default=[], metavar="OVERRIDES",
                   help="a variant to time alternately with the config as given: space-separated key=value "
                        "overrides (repeatable)")
    p.add_argument("--cpu-clock", action="store_true",
                   help="split the parts by process CPU time instead of wall time (steadier on a shared host)")
    p.add_argument("--seed", type=int, help="overrides train.seed")
    p.add_argument("--json", help="also write the result here")
    p.add_argument("--ti-arch", choices=("cpu", "cuda", "auto"), default="auto", help="Taichi / torch device")
    cli.add_debug_flag(p)
    args = p.parse_intermixed_args(argv)
    cli.require_at_least(args, 1, "iters", "op_iters")
    cli.require_at_least(args, 0, "warmup", "top_ops")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from sgetaichi.training import launch

    ctx = launch.start(args.ti_arch)
    from sgetaichi import config as config_mod
    from sgetaichi import provenance
    from sgetaichi.training import Components, Trainer
    from sgetaichi.training.step_profile import compare_steps, format_comparison, format_profile, profile_steps

    comp = Components.default()
    overrides = list(args.overrides) + ([f"train.seed={args.seed}"] if args.seed is not None else [])
    variants = {"as given": overrides}
    for extra in args.compare:
        variants[extra] = overrides + extra.split()
    with tempfile.TemporaryDirectory(prefix="profile_step_") as work:
        trainers = {}
        for i, (name, ov) in enumerate(variants.items()):
            cfg = config_mod.load_config(args.config, ov, comp.model_defaults, comp.build_dataset)
            trainers[name] = Trainer(cfg, f"{work}/{i}", comp, ctx)
        if len(trainers) == 1:
            res = profile_steps(trainers["as given"], args.stage, args.iters, args.warmup, args.top_ops,
                                args.op_iters, args.cpu_clock, args.by_shape, args.by_kind)
            text = format_profile(res)
        else:
            res = compare_steps(trainers, args.stage, args.iters, args.warmup, args.cpu_clock)
            text = format_comparison(res)
    res["config"] = args.config
    res["overrides"] = list(args.overrides)
    res["compare"] = list(args.compare)
    res["provenance"] = provenance.collect(args.config, overrides, provenance.tool_command(__file__, argv))
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    cli.run_main(main)
