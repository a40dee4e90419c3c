"""What ``tools/train.py`` and ``tools/test.py`` do, as functions (the tools only parse arguments).

Errors of the inputs (config, checkpoint, data, grids) are raised as the
project's exceptions; ``sgetaichi.cli.run_main`` turns them into one line.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path


DEFAULT_RESULTS_DIR = Path("out") / "test"


def results_path(checkpoint, folder=DEFAULT_RESULTS_DIR) -> Path:
    """Where test results go without ``--out``: ``out/test/<checkpoint without .pth>.results.json``.

    Under ``out/`` (relative to the working directory, ignored by git), never beside
    the checkpoint: a shipped checkpoint's folder is part of the repository. The name
    follows the shipped files' scheme (``checkpoints/cpu_tiny.pth``,
    ``cpu_tiny.results.json``). A results file already there is never overwritten:
    the first free ``<stem>.results.<n>.json`` is taken instead.
    """
    p, folder = Path(checkpoint), Path(folder)
    stem = p.stem if p.suffix == ".pth" else p.name
    out, n = folder / f"{stem}.results.json", 1
    while out.exists():
        out, n = folder / f"{stem}.results.{n}.json", n + 1
    return out


def run_training(config, overrides=(), work_dir=None, resume=False, seed=None, ti_arch="auto",
                  components=None) -> int:
    """Train ``config`` into ``work_dir`` (default ``work_dirs/<config stem>``); 0 when done."""
    from sgetaichi.training import launch

    ctx = launch.start(ti_arch)
    from sgetaichi import provenance
    from sgetaichi.config import load_config
    from sgetaichi.training import Components, Trainer
    from sgetaichi.training import distributed as dist_mod
    from sgetaichi.training.grid_check import grid_checked

    components = components or Components.default()
    overrides = list(overrides) + ([f"train.seed={seed}"] if seed is not None else [])
    cfg = load_config(config, overrides, components.model_defaults, components.build_dataset)
    # Every dataset the trainer builds is checked against model.grid before the model is built.
    components = dataclasses.replace(components, build_dataset=grid_checked(components.build_dataset, cfg["model"]))
    work_dir = Path(work_dir or Path("work_dirs") / Path(config).stem)
    trainer = Trainer(cfg, work_dir, components, ctx, resume=resume)
    trainer.provenance = provenance.collect(config, overrides)
    if ctx.is_main and resume:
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
    history = trainer.run()
    elapsed = time.perf_counter() - t0
    if ctx.is_main:
        per_it = elapsed / len(history) if history else float("nan")
        print(f"trained {len(history)} iterations in {elapsed:.1f} s ({per_it:.3f} s/iteration, "
              f"data loading and checkpoints included); weights: {work_dir / 'model_final.pth'}")
    dist_mod.cleanup(ctx)
    return 0


def _progress_note(save_dir: Path, since: float, total: dict):
    """A note for sgetaichi.cli.on_failure: how many predictions this run wrote before it stopped.

    ``total["samples"]`` is filled in once the scenes are known (the failure may come first).
    """

    def note():
        of = f" of {total['samples']}" if total.get("samples") is not None else ""
        files = [p for p in save_dir.glob("*/*.npz") if p.stat().st_mtime >= since] if save_dir.is_dir() else []
        if not files:
            return f"no prediction written to {save_dir} before the failure ({of.strip() or 'of ?'} samples)"
        last = max(files, key=lambda p: (p.stat().st_mtime_ns, str(p)))   # coarse clocks tie: then by name
        return (f"wrote {len(files)}{of} predictions to {save_dir} before the failure "
                f"(last: {last.parent.name}/{last.name}); they are complete files")

    return note


def run_evaluation(config, checkpoint, overrides=(), save_preds=None, out=None, ti_arch="auto",
                 components=None) -> int:
    """Evaluate ``checkpoint`` on the val scenes of ``config``: print the table, write the results json."""
    from sgetaichi.training import launch

    ctx = launch.start(ti_arch)
    from sgetaichi import cli
    from sgetaichi import config as config_mod
    from sgetaichi import provenance
    from sgetaichi.metrics import format_hidden, format_table
    from sgetaichi.training import Components
    from sgetaichi.training import distributed as dist_mod
    from sgetaichi.training.checkpoint import check_encoder_type, load_checkpoint
    from sgetaichi.training.components import class_table_for
    from sgetaichi.training.eval_data import build_eval_dataset
    from sgetaichi.training.grid_check import check_checkpoint_grid
    from sgetaichi.training.evaluate import build_metrics, evaluate, scene_sequences
    from sgetaichi.training.launch import autocast_context, configure_allocator, set_threads
    from sgetaichi.training.weights import load_weights, unused_weights

    components = components or Components.default()
    cfg = config_mod.load_config(config, overrides, components.model_defaults, components.build_dataset)
    ckpt = load_checkpoint(checkpoint)
    check_encoder_type(ckpt, cfg["model"], checkpoint)
    check_checkpoint_grid(ckpt, cfg["model"], checkpoint)
    set_threads(cfg["train"]["num_threads"])
    configure_allocator(cfg["train"]["allocator"])
    dataset = build_eval_dataset(cfg, components)
    table = class_table_for(dataset, cfg["data"])
    from .weights import for_checkpoint  # the checkpoint holds every weight

    model = components.build_model(for_checkpoint(cfg["model"]), table).to(ctx.device)
    drop = bool(cfg["eval"]["drop_unused_weights"])
    dropped = unused_weights(model, ckpt, checkpoint, cfg["eval"]["use_ema"]) if drop else []
    which = load_weights(model, ckpt, checkpoint, cfg["eval"]["use_ema"], drop_unused=drop)
    if dropped and ctx.is_main:
        print(f"eval.drop_unused_weights: ignoring {len(dropped)} checkpoint weights the model does not build "
              f"({', '.join(sorted({k.rsplit('.', 1)[0] for k in dropped}))[:300]})")
    if save_preds:
        total: dict = {}
        cli.on_failure(_progress_note(Path(save_preds), time.time() - 1.0, total))
        seqs = scene_sequences(dataset)[: cfg["eval"]["max_scenes"] or None]
        total["samples"] = sum(len(ix) for _, ix in seqs)
    results = evaluate(model, dataset, components.collate, build_metrics(table, cfg["eval"]), cfg["eval"], ctx,
                       ctx.device, lambda: autocast_context(ctx.device, cfg["train"]["amp"]), save_preds)
    if ctx.is_main:
        step = (ckpt.get("position") or {}).get("global_step")
        print(format_table(results, title=f"{Path(config).name}  {checkpoint}  ({which} weights, "
                                          f"step {step}, protocol {cfg['eval']['protocol']})"))
        if "mIoU_hidden" in results:
            print(format_hidden(results))
        print(f"{results['num_samples']} samples in {results['num_scenes']} scenes: "
              f"{results['samples_per_s']:.2f} samples/s (model), "
              f"{results['samples_per_s_end_to_end']:.2f} samples/s end to end, {ctx.world_size} rank(s)")
        out = Path(out) if out else results_path(checkpoint)
        out.parent.mkdir(parents=True, exist_ok=True)

        results = {**results, "config": str(config), "checkpoint": str(checkpoint), "weights": which,
                   "global_step": step, "provenance": provenance.collect(config, overrides)}
        if drop:
            results["dropped_weights"] = dropped
        out.write_text(json.dumps(results, indent=2, default=str))
        print(f"results: {out}")
        if save_preds:
            print(f"predictions: {save_preds}/<scene>/<sample_token>.npz")
    dist_mod.cleanup(ctx)
    return 0
