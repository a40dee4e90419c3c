"""Streaming evaluation: every validation scene in order, frame by frame, carrying the model state.

Scenes are sharded whole across ranks (a scene's frames never leave its rank,
since the state and the tracks run through it). Each rank accumulates its own
``PanopticTrackingMetrics``; the per-rank metric states are gathered and merged
(scenes are disjoint, so the pooled sums add up) and every rank returns the same
results. Throughput is reported as samples (frames) per second of the model
(forward + predict) and end to end (data loading and scoring included).
"""
from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np
import torch

from . import distributed as dist_mod
from .batch import to_device
from .launch import autocast_context

MASK_KEYS = {"camera": "mask_camera", "lidar": "mask_lidar", "none": None}


def _numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def scene_sequences(dataset) -> list[tuple[str, list[int]]]:
    """[(scene name, dataset indices of its frames in time order)] in the dataset's scene order.

    Uses ``dataset.scenes()`` or ``dataset.frames`` (FrameInfo-like: ``scene``,
    ``frame_index``) when the dataset has them, else reads every item's "scene" and
    "frame_index" (slow: loads the items).
    """
    if callable(getattr(dataset, "scenes", None)):
        return [(str(s), list(ix)) for s, ix in dataset.scenes()]
    frames = getattr(dataset, "frames", None)
    if frames is not None and len(frames) == len(dataset) and all(hasattr(f, "scene") for f in frames):
        keys = [(f.scene, int(f.frame_index)) for f in frames]
    else:
        keys = []
        for i in range(len(dataset)):
            item = dataset[i]
            keys.append((str(item["scene"]), int(item["frame_index"])))
    groups: "OrderedDict[str, list]" = OrderedDict()
    for i, (scene, fi) in enumerate(keys):
        groups.setdefault(str(scene), []).append((fi, i))
    return [(s, [i for _, i in sorted(v)]) for s, v in groups.items()]


def merge_metrics(metrics: list):
    """One metric object holding the pooled counts of several (over disjoint scenes)."""
    first = metrics[0]
    if len(metrics) == 1:
        return first
    if not hasattr(first, "merge"):
        raise TypeError(f"{type(first).__name__} has no merge(): cannot reduce across ranks")
    for m in metrics[1:]:
        first.merge(m)
    return first


def build_metrics(class_table, eval_cfg: dict):
    from sgetaichi.metrics import PanopticTrackingMetrics

    return PanopticTrackingMetrics(class_table.num_classes, class_table.thing_classes, class_table.free_class,
                                   ignore_index=class_table.ignore_index, protocol=eval_cfg["protocol"],
                                   class_names=class_table.names, per_scene=eval_cfg["per_scene"],
                                   hidden=bool(eval_cfg.get("hidden", False)))


def dataset_grid(dataset):
    """The grid (origin and voxel size) of a frame dataset for the hidden-voxel figures: its ``grid``
    dict ({"range", "voxel_size", "shape"}), else its ``grid_range`` and ``voxel_size``; None if neither."""
    grid = getattr(dataset, "grid", None)
    if grid is not None:
        return grid
    if getattr(dataset, "grid_range", None) is not None and getattr(dataset, "voxel_size", None) is not None:
        return {"range": list(dataset.grid_range), "voxel_size": dataset.voxel_size}
    return None


def _hidden_inputs(item, scene, grid) -> dict:
    """The keyword arguments ``metrics.update`` needs for hidden voxels (eval.hidden): the frame's
    camera mask, ego pose and grid; a clear error where the dataset gives none."""
    where = f"eval.hidden: scene {scene}, sample {item.get('sample_token', item.get('frame_index'))}"
    for key in ("mask_camera", "ego_to_global"):
        if item.get(key) is None:
            raise ValueError(f"{where}: the dataset item has no {key!r}; hidden-voxel scoring needs every frame's "
                             f"camera mask and ego pose (set eval.hidden=false to score without them)")
    if grid is None:
        raise ValueError(f"{where}: the dataset has no grid (grid, or grid_range and voxel_size)")
    return {"camera_mask": _numpy(item["mask_camera"]).astype(bool), "ego_to_global": _numpy(item["ego_to_global"]),
            "grid": grid}


@torch.no_grad()
def evaluate(model, dataset, collate, metrics, eval_cfg: dict, ctx: dist_mod.DistContext | None = None,
             device: torch.device | None = None, amp=None, save_dir=None) -> dict:
    """Stream this rank's scenes through ``model``; metrics reduced over ranks.

    Args:
        model: the model of ``sgetaichi.models`` (not DDP-wrapped).
        dataset: frame dataset of the validation split (clip_len None).
        collate: ``sgetaichi.data.collate``.
        metrics: a fresh ``PanopticTrackingMetrics`` (see :func:`build_metrics`); with ``hidden`` on,
            each frame's ``mask_camera``, ``ego_to_global`` and the dataset's grid go to it too.
        eval_cfg: the config's ``eval`` section.
        amp: a context manager factory for autocast (default none).
        save_dir: write ``<save_dir>/<scene>/<sample_token>.npz`` predictions.

    Returns:
        ``metrics.compute()`` plus ``samples_per_s`` (model), ``samples_per_s_end_to_end``,
        ``num_samples``, ``seconds``.
    """
    from contextlib import nullcontext

    ctx = ctx or dist_mod.DistContext()
    device = device or ctx.device
    if eval_cfg["mask"] not in MASK_KEYS:
        raise ValueError(f"eval.mask must be one of {sorted(MASK_KEYS)}, got {eval_cfg['mask']!r}")
    mask_key = MASK_KEYS[eval_cfg["mask"]]
    hidden, grid = bool(getattr(metrics, "hidden", False)), dataset_grid(dataset)
    seqs = scene_sequences(dataset)
    if eval_cfg.get("max_scenes"):
        seqs = seqs[: int(eval_cfg["max_scenes"])]
    mine = dist_mod.shard_scenes(seqs, ctx)
    total_frames = sum(len(ix) for _, ix in mine)
    bar = None
    if eval_cfg.get("progress") and ctx.is_main:
        from tqdm import tqdm

        bar = tqdm(total=total_frames, desc="eval", unit="frame", dynamic_ncols=True)
    if save_dir is not None:
        from sgetaichi.metrics import prediction_path, save_prediction
    was_training = model.training
    model.eval()
    model_time, n = 0.0, 0
    t_start = time.perf_counter()
    try:
        for scene, indices in mine:
            state = None
            for i in indices:
                item = dataset[i]
                batch = to_device(collate([item]), device)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                t0 = time.perf_counter()
                with (amp() if amp is not None else nullcontext()):
                    outputs, state = model(batch, state)
                    pred, state = model.predict(outputs, state)
                sem = _numpy(pred["semantics"][0])
                inst = _numpy(pred["instances"][0])
                model_time += time.perf_counter() - t0
                valid = _numpy(item[mask_key]).astype(bool) if mask_key else None
                extra = _hidden_inputs(item, scene, grid) if hidden else {}
                metrics.update(scene, sem, inst, _numpy(item["semantics"]), _numpy(item["instances"]), valid, **extra)
                if save_dir is not None:
                    token = item.get("sample_token", f"{int(item['frame_index']):06d}")
                    save_prediction(prediction_path(save_dir, scene, str(token)), sem, inst)
                n += 1
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        model.train(was_training)
    wall = time.perf_counter() - t_start
    gathered = dist_mod.all_gather_objects((metrics, n, model_time, wall), ctx)
    merged = merge_metrics([g[0] for g in gathered])
    results = merged.compute()
    n_all = sum(g[1] for g in gathered)
    # Ranks run concurrently: throughput = all frames / the slowest rank's time.
    slowest_model = max(g[2] for g in gathered)
    slowest_wall = max(g[3] for g in gathered)
    results.update({"num_samples": n_all, "seconds": slowest_wall,
                    "samples_per_s": n_all / slowest_model if slowest_model > 0 else 0.0,
                    "samples_per_s_end_to_end": n_all / slowest_wall if slowest_wall > 0 else 0.0,
                    "world_size": ctx.world_size})
    return results


def evaluate_config(cfg: dict, model, components, ctx, class_table, save_dir=None) -> dict:
    """Build the validation set of ``cfg`` and :func:`evaluate` ``model`` on it."""
    from .eval_data import build_eval_dataset

    dataset = build_eval_dataset(cfg, components)      # checks model.grid against the data's grid
    device = next(model.parameters()).device
    amp = (lambda: autocast_context(device, cfg["train"]["amp"]))
    return evaluate(model, dataset, components.collate, build_metrics(class_table, cfg["eval"]), cfg["eval"],
                    ctx, device, amp, save_dir)
