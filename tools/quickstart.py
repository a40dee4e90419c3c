#!/usr/bin/env python
"""The main job on its embedded default: the synthetic world, the shipped model, a short training, pictures.

    python tools/quickstart.py                       # everything, into out/quickstart
    python tools/quickstart.py --train-iters 0       # skip the short training
    python tools/quickstart.py --preset test --checkpoint none --out /tmp/qs   # a minute or two (no shipped model)

Steps, each printed with its progress:

1. generate the synthetic "tiny" world (8 train + 2 held-out val scenes in the
   nuScenes / Occ3D layout) into ``--data``, unless it is already there;
2. evaluate the shipped checkpoint (``checkpoints/cpu_tiny.pth``, trained by
   ``python tools/train.py configs/cpu_tiny.yaml``) on the val scenes, streaming
   each scene in order: the paper-style table (STQ, AQ, STQ_1, AQ_1, mIoU, IoU),
   ``results.json`` and the predictions;
3. train briefly from the shipped pre-trained image part (``--train-iters`` single-frame iterations, then a
   few clip iterations) into ``<out>/train``, to show the training loop, its
   checkpoints and its log (``tools/train.py --resume`` continues it exactly);
   with ``--checkpoint none`` this model is the one evaluated, after training;
4. write pictures: predicted against GT bird's-eye views for a few val frames
   (``<out>/pictures``), and the predicted occupancy of one frame as a .ply.

Every step runs the project's own tools as subprocesses (``make_synthetic.py``,
``test.py``, ``train.py``, ``show_predictions.py``): what this script does, a user
can do by hand.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

from sgetaichi import cli

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "cpu_tiny.yaml"
CHECKPOINT = ROOT / "checkpoints" / "cpu_tiny.pth"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="out/quickstart", help="output folder (default out/quickstart)")
    p.add_argument("--data", default=None, help="dataset root (default data/synthetic_<preset>)")
    p.add_argument("--preset", default="tiny", choices=("test", "tiny"), help="synthetic preset to generate")
    p.add_argument("--checkpoint", default=str(CHECKPOINT),
                   help="model to evaluate ('none': evaluate the briefly trained one instead)")
    p.add_argument("--config", default=str(CONFIG))
    p.add_argument("--train-iters", type=int, default=20, help="single-frame iterations of the short training")
    p.add_argument("--eval-scenes", type=int, default=None, help="evaluate only the first N val scenes")
    p.add_argument("--ti-arch", default="cpu", choices=("cpu", "cuda", "auto"))
    cli.add_debug_flag(p)
    return p.parse_args(argv)


def run(step: str, args: list[str]) -> None:
    """Run one of the project's tools; stop with its exit status if it fails."""
    print(f"\n[quickstart] {step}\n[quickstart] $ python {' '.join(args)}", flush=True)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, *args], cwd=ROOT)
    if r.returncode:
        raise cli.CommandError(f"[quickstart] step failed ({step}): exit status {r.returncode}")
    print(f"[quickstart] {step}: done in {time.perf_counter() - t0:.0f} s", flush=True)


def meta_file(data_root: Path) -> Path:
    """The world's ``synthetic_meta.json``, as make_synthetic.py writes it."""
    from sgetaichi.data.synthetic.dataset_writer import META_FILE

    return data_root / META_FILE


def stored_preset(data_root: Path) -> dict:
    """The preset the world was generated with (OSError / ValueError / KeyError / TypeError if unreadable)."""
    return json.loads(meta_file(data_root).read_text())["preset"]


def grid_overrides(data_root: Path) -> list[str]:
    """``model.grid`` overrides for the world's voxel grid (a checkpoint of another grid is then an error)."""
    meta = meta_file(data_root)
    try:
        preset = stored_preset(data_root)
        rng, vs = [float(v) for v in preset["grid_range"]], float(preset["voxel_size"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise cli.CommandError(f"[quickstart] {meta}: cannot read the world's grid ({e})") from None
    return [f"model.grid.pc_range=[{','.join(f'{v:g}' for v in rng)}]", f"model.grid.voxel_size={vs:g}"]


def preset_drift(data_root: Path, preset: str) -> list[str]:
    """The preset fields in which the stored world differs from today's ``preset`` (a world generated
    before the preset changed: the shipped figures were measured on today's)."""
    from dataclasses import asdict

    from sgetaichi.data.synthetic import get_preset

    try:
        stored = stored_preset(data_root)
    except (OSError, ValueError, KeyError, TypeError):
        return []          # grid_overrides names an unreadable file
    now = json.loads(json.dumps(asdict(get_preset(preset))))     # tuples as the stored lists
    return sorted(k for k in now if k != "name" and stored.get(k) != now[k])


def export_occupancy(pred_file: Path, data_root: Path, out: Path) -> Path:
    """The predicted occupancy of one frame as coloured voxel cubes (.ply, open3d)."""
    import numpy as np

    from engine import VoxelGrid
    from engine.export import export_voxels
    from sgetaichi.classes import OCC3D_NUSCENES as table
    from sgetaichi.metrics.predictions import load_prediction

    preset = stored_preset(data_root)
    grid = VoxelGrid.from_range(preset["grid_range"], preset["voxel_size"])
    sem, _ = load_prediction(pred_file)
    if not (sem != table.free_class).any():
        print(f"[quickstart] {pred_file} predicts no occupied voxel: no .ply written")
        return None
    n = export_voxels(out, grid, labels=np.asarray(sem, np.int64), palette=table.colors,
                      free_label=table.free_class, cubes=True)
    print(f"[quickstart] {n} occupied voxels")
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    out = (ROOT / args.out) if not os.path.isabs(args.out) else Path(args.out)
    data = Path(args.data) if args.data else ROOT / "data" / f"synthetic_{args.preset}"
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    data_over = [f"data.root={data}"]

    if meta_file(data).is_file():
        print(f"[quickstart] using the synthetic world already in {data}")
        drift = preset_drift(data, args.preset)
        if drift:
            print(f"[quickstart] note: this world was generated with another '{args.preset}' preset "
                  f"(differs in {', '.join(drift)}): the shipped model's figures in the README were measured "
                  f"on today's; remove {data} to regenerate it")
    else:
        if data.exists() and any(data.iterdir()):
            raise cli.CommandError(f"[quickstart] {data} exists but holds no finished synthetic world "
                                   "(no synthetic_meta.json): remove it or pass --data")
        run(f"generate the synthetic '{args.preset}' world", [
            "tools/make_synthetic.py", "--preset", args.preset, "--format", "nuscenes", "--out", str(data),
            "--seed", "0", "--write-info"])

    train_dir = out / "train"
    preds, results = out / "preds", out / "results.json"
    use_trained = args.checkpoint == "none"
    data_over += grid_overrides(data)    # the model follows the world's grid (the config's may be another)
    eval_over = data_over + ([f"eval.max_scenes={args.eval_scenes}"] if args.eval_scenes else [])
    ckpt = str(train_dir / "model_final.pth") if use_trained else args.checkpoint
    if use_trained and args.train_iters <= 0:
        raise cli.CommandError("[quickstart] --checkpoint none needs the short training (--train-iters > 0)")
    if not use_trained and not Path(ckpt).is_file():
        raise cli.CommandError(f"[quickstart] checkpoint {ckpt} not found (train one with "
                                   f"`python tools/train.py {args.config}`, or pass --checkpoint none)")

    def evaluate():
        run(f"evaluate {Path(ckpt).name} on the held-out val scenes", [
            "tools/test.py", args.config, ckpt, "--ti-arch", args.ti_arch, "--save-preds", str(preds),
            "--out", str(results), *eval_over])

    if not use_trained:
        evaluate()
    if args.train_iters > 0:
        run(f"train briefly from the pre-trained image part ({args.train_iters} iterations) into {train_dir}", [
            "tools/train.py", args.config, "--ti-arch", args.ti_arch, "--work-dir", str(train_dir),
            *data_over, f"train.single.max_iters={args.train_iters}",
            f"train.multi.max_iters={max(1, args.train_iters // 10)}", "train.log_interval=5",
            f"train.checkpoint_interval={max(1, args.train_iters // 2)}"])
    if use_trained:
        evaluate()

    pictures = out / "pictures"
    # with --eval-scenes only the first scenes have predictions, and the pictures walk the
    # scenes in the same order: one every 10 frames of what was predicted, at most 6
    pred_files = sorted(preds.glob("*/*.npz"))
    n_pictures = min(6, max(1, math.ceil(len(pred_files) / 10)))
    run("pictures: predicted against GT bird's-eye views", [
        "tools/show_predictions.py", "--format", "nuscenes", "--root", str(data), "--split", "val",
        "--pred-dir", str(preds), "--out", str(pictures), "--every", "10", "--max-pictures", str(n_pictures)])
    first = pred_files[0]
    try:
        ply = export_occupancy(first, data, out / "occupancy.ply")
        if ply:
            print(f"[quickstart] predicted occupancy of {first.parent.name}/{first.stem} -> {ply}")
    except ImportError as e:  # open3d is the optional export extra
        print(f"[quickstart] skipped the .ply export: {e}")

    res = json.loads(results.read_text())
    print(f"\n[quickstart] finished in {time.perf_counter() - t_start:.0f} s")
    print("[quickstart] val: " + "  ".join(f"{k} {100 * res[k]:.1f}" for k in
                                         ("STQ", "AQ", "STQ_1", "AQ_1", "mIoU", "IoU") if k in res))
    print(f"[quickstart] results {results}\n[quickstart] pictures {pictures}/\n"
          f"[quickstart] short training run {train_dir}/ (log.csv, checkpoints/)")
    return 0


if __name__ == "__main__":
    cli.run_main(main)
