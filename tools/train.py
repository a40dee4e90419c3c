#!/usr/bin/env python
"""Train a model from a config: the single-frame stage, then the multi-frame (tracking) stage.

    python tools/train.py configs/cpu_tiny.yaml --ti-arch cpu
    python tools/train.py configs/cpu_tiny.yaml --work-dir work_dirs/run1 train.single.max_iters=100
    python tools/train.py configs/cpu_tiny.yaml --work-dir work_dirs/run1 --resume
    python tools/train.py configs/cpu_tiny.yaml --work-dir work_dirs/run1 --resume work_dirs/run1/checkpoints/iter_0000100.pth
    torchrun --nproc_per_node=8 tools/train.py configs/lags_nusc_r50.yaml --ti-arch cuda

Writes ``WORK_DIR/checkpoints/iter_*.pth`` (full training state, atomic),
``WORK_DIR/model_final.pth`` (weights + config), ``log.csv``, ``tensorboard/``
and the resolved ``config.yaml``. ``--resume`` continues exactly from the newest
intact checkpoint in the work dir (a truncated or damaged newer one is passed
over, with a message); ``--resume PATH`` from that checkpoint file.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", help="YAML config (see configs/)")
    p.add_argument("overrides", nargs="*", help="key=value config overrides, e.g. train.optimizer.lr=1e-4")
    p.add_argument("--ti-arch", choices=("cpu", "cuda", "auto"), default="auto", help="Taichi / torch device")
    p.add_argument("--work-dir", help="output folder (default work_dirs/<config name>)")
    p.add_argument("--resume", nargs="?", const=True, default=False, metavar="PATH",
                   help="continue from the newest intact checkpoint in the work dir, or from the file PATH")
    p.add_argument("--seed", type=int, help="overrides train.seed")
    args = p.parse_intermixed_args(argv)
    if isinstance(args.resume, str) and "=" in args.resume and not Path(args.resume).exists():
        # `--resume key=value`: the override was taken for the optional PATH.
        args.overrides.insert(0, args.resume)
        args.resume = True
    return args


def main(argv=None, components=None) -> int:
    args = parse_args(argv)
    from sgetaichi.training import launch

    ctx = launch.start(args.ti_arch)
    from sgetaichi.config import ConfigError, load_config
    from sgetaichi.training import Components, Trainer
    from sgetaichi.training import distributed as dist_mod
    from sgetaichi.training.checkpoint import CheckpointError, NonFiniteError

    components = components or Components.default()
    overrides = list(args.overrides) + ([f"train.seed={args.seed}"] if args.seed is not None else [])
    try:
        cfg = load_config(args.config, overrides, components.model_defaults, components.build_dataset)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    work_dir = Path(args.work_dir or Path("work_dirs") / Path(args.config).stem)
    try:
        trainer = Trainer(cfg, work_dir, components, ctx, resume=args.resume)
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if ctx.is_main and args.resume:
        print(f"resuming from {trainer.resumed_from} (after global step {trainer.position['global_step']})")
    if trainer.complete:
        trainer.run()   # nothing to train; writes model_final.pth if a kill left it out
        if ctx.is_main:
            print(f"the run in {work_dir} is complete: all {trainer.position['global_step']} iterations of its stages "
                  f"are trained (weights: {work_dir / 'model_final.pth'}); nothing to resume. To train longer, start "
                  "a new run in another --work-dir with a larger train.single.max_iters / train.multi.max_iters "
                  "(or epochs): the learning-rate schedule of this one has ended.")
        dist_mod.cleanup(ctx)
        return 0
    t0 = time.perf_counter()
    try:
        history = trainer.run()
    except NonFiniteError as e:
        print(f"error: {e}", file=sys.stderr)
        dist_mod.cleanup(ctx)
        return 2
    elapsed = time.perf_counter() - t0
    if ctx.is_main:
        per_it = elapsed / len(history) if history else float("nan")
        print(f"trained {len(history)} iterations in {elapsed:.1f} s ({per_it:.3f} s/iteration, "
              f"data loading and checkpoints included); weights: {work_dir / 'model_final.pth'}")
    dist_mod.cleanup(ctx)
    return 0


if __name__ == "__main__":
    sys.exit(main())
