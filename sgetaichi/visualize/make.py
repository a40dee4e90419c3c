"""What tools/make_figures.py runs: one scene through SGE (and a per-frame baseline), then the figures.

:func:`make_figures` loads the models, picks the frames, streams the scene, draws the
four PNGs of :mod:`.figures` and, when asked, the rerun recording of :mod:`.recording`;
it writes ``figures.json`` beside the PNGs with the command's inputs, the frames it chose
and the hidden-voxel counts behind the occlusion strip.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

FIGURES = {"pca": "gaussians_pca.png", "opacity": "opacity.png", "trajectories": "trajectories.png",
           "occlusion": "occlusion_strip.png"}


def parse_frames(text: str | None) -> list[int] | None:
    """"0,4,8" -> [0, 4, 8]; None -> None."""
    if text is None:
        return None
    try:
        frames = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"frames must be comma-separated integers, got {text!r}") from None
    if not frames:
        raise ValueError("frames: no frame given")
    return frames


def figure_frames(length: int, frames=None, every: int = 4, num_frames: int = 4) -> list[int]:
    """The frames of the row figures: ``frames`` (checked against the scene's ``length``), else
    0, every, 2 every, ... (``num_frames`` of them, as many as the scene holds)."""
    if frames is not None:
        bad = [f for f in frames if not 0 <= f < length]
        if bad:
            raise ValueError(f"frames {bad} are outside the scene's frames 0..{length - 1}")
        return sorted(set(int(f) for f in frames))
    if every < 1 or num_frames < 1:
        raise ValueError(f"--every and --num-frames must be >= 1, got {every} and {num_frames}")
    return [f for f in range(0, every * num_frames, every) if f < length]


def strip_frames(counts, length: int, step: int = 1) -> list[int]:
    """The ``length`` frames (``step`` apart) of the scene with the most hidden voxels in all."""
    from .hidden import best_window

    c = np.asarray(counts)
    if step < 1:
        raise ValueError(f"--strip-step must be >= 1, got {step}")
    span = (length - 1) * step + 1
    if len(c) <= span:
        return list(range(0, len(c), step))[:length]
    sums = [c[s:s + span:step].sum() for s in range(len(c) - span + 1)]
    start = int(np.argmax(sums)) if step > 1 else best_window(c, length)
    return list(range(start, start + span, step))


def scene_visibility(dataset, indices):
    """(T, X, Y, Z) mask_camera and (T, 4, 4) ego_to_global of a scene, read without the images
    where the dataset has a reader (else from its items)."""
    reader, frames = getattr(dataset, "reader", None), getattr(dataset, "frames", None)
    masks, poses = [], []
    for i in indices:
        if reader is not None and frames is not None and hasattr(reader, "load_labels"):
            masks.append(np.asarray(reader.load_labels(frames[i])["mask_camera"], bool))
            poses.append(np.asarray(frames[i].ego_to_global, np.float64))
        else:
            item = dataset[i]
            masks.append(item["mask_camera"].numpy().astype(bool))
            poses.append(item["ego_to_global"].numpy().astype(np.float64))
    return np.stack(masks), np.stack(poses)


def _commit() -> str | None:
    try:
        root = Path(__file__).resolve().parents[2]
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                              timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _versions() -> dict:
    import matplotlib
    import torch

    out = {"python": platform.python_version(), "numpy": np.__version__, "torch": torch.__version__,
           "matplotlib": matplotlib.__version__}
    try:
        import rerun

        out["rerun-sdk"] = rerun.__version__
    except ImportError:
        pass
    return out


def make_figures(config, checkpoint, out, root=None, scene=None, split="val", overrides=(), frames=None,
                 every: int = 4, num_frames: int = 4, strip=None, strip_len: int = 4, strip_step: int = 1,
                 strip_zoom: float | None = None,
                 baseline=None, rerun=None, num_tracks: int = 300, seed: int = 0, device="cpu",
                 threads=None, command: str | None = None, components=None, log=print) -> dict:
    """Run the scene and write the figures; returns the summary also written to ``out/figures.json``.

    Args:
        config, checkpoint: the SGE model (checkpoint ``"none"``: random weights from ``seed``).
        baseline: optional (config, checkpoint) of the per-frame model for the occlusion strip.
        frames: the row figures' frames (and the strip's, unless ``strip`` is given); None:
            ``every`` / ``num_frames`` for the rows, the window of ``strip_len`` frames
            ``strip_step`` apart with the most hidden voxels for the strip.
        strip_zoom: the strip's square view in metres (None: half the grid, 0: the whole grid).
        rerun: an .rrd path: also record the whole scene there.
        threads: torch threads (None: the config's ``train.num_threads``).
        command: the command line, recorded in figures.json (None: this process's).
    """
    from sgetaichi.training import Components
    from sgetaichi.training.launch import set_threads

    from . import figures as F
    from .hidden import hidden_voxels
    from .scene_run import load_model, run_scene, scene_indices

    t0 = time.time()
    comp = components or Components.default()
    out = Path(out)
    over = list(overrides) + [f"data.val.split={split}"]
    sge, dataset, table = load_model(config, checkpoint, over, root, comp, device, seed)
    set_threads(threads or sge.cfg["train"]["num_threads"])
    if sge.cfg["model"]["encoder"]["type"] != "streaming":
        log(f"make_figures: {config} is not a streaming (SGE) model: the trajectory figure is left out")
    grid = sge.cfg["model"]["grid"]
    rng, vs = [float(v) for v in grid["pc_range"]], float(grid["voxel_size"])
    base = None
    if baseline is not None:
        base, _, _ = load_model(baseline[0], baseline[1], over, root, comp, device, seed, build_dataset=False)
        bg = base.cfg["model"]["grid"]
        if [float(v) for v in bg["pc_range"]] != rng or float(bg["voxel_size"]) != vs:
            raise ValueError(f"the baseline's model.grid ({bg}) is not the SGE model's ({grid})")
    name, indices = scene_indices(dataset, scene)
    length = len(indices)
    rows = figure_frames(length, frames, every, num_frames)
    masks, poses = scene_visibility(dataset, indices)
    hidden = hidden_voxels(masks, poses, rng[:3], vs)
    counts = hidden.reshape(length, -1).sum(axis=1)
    if strip is not None:
        strip_fr = figure_frames(length, strip)
    elif frames is not None:
        strip_fr = rows
    else:
        strip_fr = strip_frames(counts, strip_len, strip_step)
    last = length - 1 if rerun else max(rows + strip_fr)
    log(f"make_figures: scene {name} ({length} frames), rows {rows}, strip {strip_fr}, "
        f"streaming frames 0..{last}")

    def progress(tag):
        return lambda k, n: log(f"  {tag} frame {k + 1}/{n}") if (k + 1) % 10 == 0 or k + 1 == n else None

    recs = run_scene(sge.model, dataset, indices, comp.collate, device, last, keep_images=bool(rerun),
                     progress=progress(sge.name))
    base_recs = None
    if base is not None:
        base_recs = run_scene(base.model, dataset, indices, comp.collate, device, max(strip_fr),
                              progress=progress(base.name))
    pca = F.fit_pca(recs, rows)
    written = {}
    tag = f"{sge.name}, {name}"
    written["pca"] = F.gaussian_pca_figure(recs, rows, pca, table, rng, out / FIGURES["pca"],
                                           title=f"Gaussians coloured by a PCA of their query features "
                                                 f"(one PCA for all frames): {tag}")
    written["opacity"] = F.opacity_figure(recs, rows, table, rng, out / FIGURES["opacity"],
                                          title=f"Opacity in bird's-eye view (cyan: ground-truth objects): {tag}")
    if recs[0].gaussians.slot_id is not None:
        written["trajectories"] = F.trajectory_figure(recs, rows[0], rows[-1], table, rng,
                                                      out / FIGURES["trajectories"], n=num_tracks, seed=seed,
                                                      title=f"Slot trajectories in frame {rows[0]}'s ego frame: "
                                                            f"{tag}")
    written["occlusion"] = F.occlusion_strip_figure(
        recs, strip_fr, {f: hidden[f] for f in strip_fr}, table, rng, out / FIGURES["occlusion"],
        baseline_records=base_recs, sge_name=f"SGE ({sge.name})",
        baseline_name=f"per-frame ({base.name})" if base is not None else "per-frame", zoom=strip_zoom)
    scores = {}
    for f in strip_fr:
        r = next(x for x in recs if x.frame_index == f)
        scores[str(f)] = {"sge": F.hidden_scores(r.pred_semantics, r.semantics, hidden[f], table.free_class,
                                                   table.thing_classes)}
        if base_recs is not None:
            b = next(x for x in base_recs if x.frame_index == f)
            scores[str(f)]["baseline"] = F.hidden_scores(b.pred_semantics, r.semantics, hidden[f],
                                                          table.free_class, table.thing_classes)
    traj = None
    if recs[0].gaussians.slot_id is not None:
        steps = F.step_lengths(F.slot_tracks(recs, rows[0], rows[-1]))
        traj = {"frames": [rows[0], rows[-1]], "steps": int(len(steps)),
                "median_step_m": float(np.median(steps)) if len(steps) else None,
                "p90_step_m": float(np.percentile(steps, 90)) if len(steps) else None}
    if rerun:
        from .recording import write_recording

        written["rerun"] = write_recording(rerun, recs, table, rng, vs, pca)
    summary = {
        "command": command if command is not None else " ".join(sys.argv),
        "config": str(config), "checkpoint": str(checkpoint), "overrides": list(overrides),
        "baseline": [str(v) for v in baseline] if baseline else None, "root": root, "split": split,
        "scene": name, "scene_frames": length, "frames": rows, "strip_frames": strip_fr,
        "hidden_voxels_per_frame": [int(c) for c in counts], "hidden_scores": scores,
        "slot_steps": traj,
        "files": {k: os.path.relpath(v, out) if k != "rerun" else str(v) for k, v in written.items()},
        "seed": seed, "commit": _commit(), "versions": _versions(),
        "seconds": round(time.time() - t0, 1),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures.json").write_text(json.dumps(summary, indent=2))
    return summary


__all__ = ["make_figures", "figure_frames", "strip_frames", "parse_frames", "scene_visibility", "FIGURES"]
