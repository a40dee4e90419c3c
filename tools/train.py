#!/usr/bin/env python
"""Train a model from a config: the single-frame stage, then the multi-frame (tracking) stage.

    python tools/train.py configs/cpu_tiny.yaml --ti-arch cpu
    python tools/train.py configs/cpu_tiny.yaml --work-dir work_dirs/run1 train.single.max_iters=100
    python tools/train.py configs/cpu_tiny.yaml --work-dir work_dirs/run1 --resume
    torchrun --nproc_per_node=8 tools/train.py configs/lags_nusc_r50.yaml --ti-arch cuda

Writes ``WORK_DIR/checkpoints/iter_*.pth`` (full training state, atomic),
``WORK_DIR/model_final.pth`` (weights + config), ``log.csv``, ``tensorboard/``
and the resolved ``config.yaml``. ``--resume`` continues exactly from the newest
intact checkpoint in the work dir (a truncated or damaged newer one is passed
over, with a message); ``--resume PATH`` from that checkpoint file. The work is
done by ``sgetaichi.training.run.run_training``.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from sgetaichi import cli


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
    cli.add_debug_flag(p)
    args = p.parse_intermixed_args(argv)
    if isinstance(args.resume, str) and "=" in args.resume and not Path(args.resume).exists():
        # `--resume key=value`: the override was taken for the optional PATH.
        args.overrides.insert(0, args.resume)
        args.resume = True
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    from sgetaichi.training.run import run_training

    return run_training(args.config, args.overrides, args.work_dir, args.resume, args.seed, args.ti_arch)


if __name__ == "__main__":
    cli.run_main(main)
