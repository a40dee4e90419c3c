"""Pre-training the image part on the images alone: depth bins against LiDAR, 2D classes against
LiDAR-projected voxel labels (the targets of the auxiliary losses, so no extra annotation).

The 3D stages learn from a few hundred CPU iterations; a backbone that already tells a car from
the road, and at what depth, gives them inputs worth lifting from the first step. This trains
``backbone``, ``neck``, ``lifting.head`` and ``image_sem_head`` of the config's model on the
training split, then writes them (``sgetaichi.models.image_pretrained``) for
``model.image_pretrained: PATH``. Only the training split is read.
"""
from __future__ import annotations

import csv
import time
from pathlib import Path

import torch

from sgetaichi import config as config_mod
from sgetaichi import seeding
from sgetaichi.models.image_pretrained import IMAGE_PARTS, image_part_state
from sgetaichi.models.image_semantics import image_semantic_loss, pixel_class_targets, thing_cell_weight
from sgetaichi.models.lifting import depth_loss

from .batch import to_device
from .checkpoint import atomic_save, load_checkpoint, save_checkpoint
from .schedule import lr_factor


def image_losses(model, batch: dict) -> dict:
    """``{"depth", "image_sem", "loss"}`` of one batch, through the image part only.

    Weights: ``model.loss.depth_weight`` / ``image_semantic_weight``; thing cells weighted by
    ``depth_thing_weight`` (depth) and ``thing_weight`` (classes), as in the full model's losses.
    """
    lc = model.cfg["loss"]
    if model.image_sem_head is None:
        raise ValueError("image pre-training needs the 2D class head: set model.loss.image_semantic_weight > 0")
    if "lidar_depth" not in batch:
        raise KeyError("image pre-training needs batch['lidar_depth'] (the depth and 2D class targets)")
    feats = model.image_features(batch["images"])
    b, n = feats.shape[:2]
    logits, _ = model.lifting.head(feats.flatten(0, 1))
    depth_logits = logits.reshape(b, n, *logits.shape[1:])
    sem_logits = model.image_sem_head(feats.flatten(0, 1)).reshape(b, n, -1, *feats.shape[-2:])
    sem_index = model.labels.to_index(batch["semantics"])
    targets = pixel_class_targets(batch["lidar_depth"], sem_index, batch["intrinsics"], batch["cam_to_ego"],
                                  model.grid, model.labels.num_nonfree, model.stride)
    cell_w = thing_cell_weight(targets, model.labels.index_is_thing, lc["depth_thing_weight"])
    cw = torch.where(model.labels.index_is_thing.to(targets.device), float(lc["thing_weight"]), 1.0)
    out = {"depth": lc["depth_weight"] * depth_loss(depth_logits, batch["lidar_depth"], model.cfg["lifting"],
                                                    model.stride, cell_w),
           "image_sem": lc["image_semantic_weight"] * image_semantic_loss(sem_logits, targets, cw)}
    out["loss"] = out["depth"] + out["image_sem"]
    return out


def _order(n: int, it: int, batch_size: int, seed: int) -> list[int]:
    """The sample indices of iteration ``it``: a fresh permutation per pass, drawn from the seed alone
    (so a resumed run reads the same samples)."""
    first = it * batch_size
    out = []
    for k in range(first, first + batch_size):
        epoch, pos = divmod(k, n)
        perm = torch.randperm(n, generator=seeding.generator(seed, epoch, 100_003))
        out.append(int(perm[pos]))
    return out


def pretrain_image(cfg: dict, comp, out_path, iters: int, batch_size: int = 2, lr: float = 2e-3,
                   seed: int = 0, device=torch.device("cpu"), resume: bool = False, save_every: int = 100,
                   progress=None) -> dict:
    """Train the image part of ``cfg["model"]`` for ``iters`` iterations; write it to ``out_path``.

    Writes ``out_path`` (the image-part state dict, atomically), ``<out_path>.state.pth`` (weights +
    optimiser + iteration every ``save_every`` iterations, for ``resume``; removed at the end) and ``<out_path>.log.csv``.
    Returns ``{"iters", "seconds", "final": {loss name: mean of the last 20}}``.
    """
    if iters < 1 or batch_size < 1:
        raise ValueError(f"iters and batch_size must be >= 1, got {iters} and {batch_size}")
    out_path = Path(out_path)
    state_path = out_path.with_name(out_path.name + ".state.pth")
    log_path = out_path.with_name(out_path.name + ".log.csv")
    kwargs = config_mod.data_kwargs(cfg, "train")
    if "clip_len" in config_mod.data_schema(comp.build_dataset):
        kwargs["clip_len"] = None
    dataset = comp.build_dataset(**kwargs)
    from .components import class_table_for

    torch.manual_seed(seed)
    model = comp.build_model({**cfg["model"], "image_pretrained": None}, class_table_for(dataset, cfg["data"]))
    model = model.to(device).train()
    params = [p for k, p in model.named_parameters() if k.startswith(IMAGE_PARTS)]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=cfg["train"]["optimizer"]["weight_decay"])
    start = 0
    if resume and state_path.exists():
        st = load_checkpoint(state_path)
        model.load_state_dict(st["model"], strict=False)
        opt.load_state_dict(st["optimizer"])
        start = int(st["iter"])
    out_path.parent.mkdir(parents=True, exist_ok=True)
    log = open(log_path, "a" if start else "w", newline="")
    writer = csv.writer(log)
    if not start:
        writer.writerow(["iter", "lr", "loss", "depth", "image_sem", "time_s"])
    t0, recent = time.time(), []
    try:
        for it in range(start, iters):
            f = lr_factor(it, iters, 20, 0.01, 0.01)
            for g in opt.param_groups:
                g["lr"] = lr * f
            batch = to_device(comp.collate([dataset[i] for i in _order(len(dataset), it, batch_size, seed)]), device)
            losses = image_losses(model, batch)
            if not bool(torch.isfinite(losses["loss"])):
                raise FloatingPointError(f"image pre-training: non-finite loss at iteration {it}")
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            opt.step()
            vals = {k: float(v.detach()) for k, v in losses.items()}
            recent = (recent + [vals])[-20:]
            writer.writerow([it + 1, lr * f, vals["loss"], vals["depth"], vals["image_sem"],
                             round(time.time() - t0, 3)])
            if progress is not None:
                progress(it + 1, iters, vals)
            if (it + 1) % save_every == 0 and it + 1 < iters:
                log.flush()
                save_checkpoint({"model": image_part_state(model), "optimizer": opt.state_dict(),
                                 "iter": it + 1}, state_path)
    finally:
        log.close()
    atomic_save(image_part_state(model), out_path)
    state_path.unlink(missing_ok=True)   # finished: nothing left to resume
    final = {k: sum(r[k] for r in recent) / max(len(recent), 1) for k in ("loss", "depth", "image_sem")}
    return {"iters": iters, "seconds": round(time.time() - t0, 1), "final": final}
