#!/usr/bin/env python
"""Evaluate a checkpoint: stream every validation scene in order and print the paper-style table.

    python tools/test.py configs/cpu_tiny.yaml work_dirs/cpu_tiny/model_final.pth
    python tools/test.py CONFIG CHECKPOINT --save-preds preds/ --out results.json eval.max_scenes=1
    torchrun --nproc_per_node=8 tools/test.py CONFIG CHECKPOINT --ti-arch cuda

CHECKPOINT is a training checkpoint (``checkpoints/iter_*.pth``) or the
weights-only ``model_final.pth``; the EMA weights are used when it has them
(``eval.use_ema=false`` to take the raw ones). Scenes are sharded across ranks
and the metrics reduced. ``--save-preds`` writes ``DIR/<scene>/<sample_token>.npz``
(the format of ``tools/eval_predictions.py``); a run that fails part-way says how
many it wrote. The results go to ``--out`` (default ``out/test/<checkpoint stem>.results.json``
under the working directory, never into the checkpoint's folder; a results file already
there is kept and ``<stem>.results.<n>.json`` written), with the run's provenance (config,
overrides, command, commit, versions, threads: ``sgetaichi.provenance``). ``--hidden``
(the same as the override ``eval.hidden=true``; configs/cpu_tiny.yaml sets it) adds the
hidden-voxel figures (mIoU_hidden, IoU_hidden, mIoU_hidden_by_age; docs/data.md) to the table
and the results; they are meaningful only on the synthetic world, whose labels are complete
behind occluders. The work is done by ``sgetaichi.training.run.run_evaluation``.
"""
from __future__ import annotations

import argparse

from sgetaichi import cli


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", help="YAML config the checkpoint was trained with")
    p.add_argument("checkpoint", help="checkpoint file (.pth)")
    p.add_argument("overrides", nargs="*", help="key=value config overrides, e.g. eval.max_scenes=1")
    p.add_argument("--save-preds", metavar="DIR", help="write per-sample predictions here")
    p.add_argument("--out", metavar="JSON", help="results file (default: out/test/<checkpoint stem>.results.json, or .results.<n>.json if taken)")
    p.add_argument("--ti-arch", choices=("cpu", "cuda", "auto"), default="auto", help="Taichi / torch device")
    p.add_argument("--hidden", action="store_true",
                   help="also score hidden voxels (seen earlier, not now): the override eval.hidden=true")
    cli.add_debug_flag(p)
    return p.parse_intermixed_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    from sgetaichi.training.run import run_evaluation

    overrides = list(args.overrides) + (["eval.hidden=true"] if args.hidden else [])
    return run_evaluation(args.config, args.checkpoint, overrides, args.save_preds, args.out, args.ti_arch)


if __name__ == "__main__":
    cli.run_main(main)
