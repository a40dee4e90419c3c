"""Which part of the model sees what: per-class IoU of each read-out of one forward.

The panoptic output is what the metrics score; when a class scores zero there, the dense
read-outs say where it was lost: the fused volume's voxel head (``voxel_sem_logits``), the
splatted Gaussians' argmax ([alpha * p(c), 1 - alpha]), and the 2D head on the image features
(against LiDAR-projected voxel labels). A class that the 2D head finds and every 3D read-out
calls free is a localisation failure (lifting / occupancy), not a recognition failure.
"""
from __future__ import annotations

import numpy as np
import torch

from sgetaichi.models.image_semantics import pixel_class_targets
from sgetaichi.models.lifting import depth_bin_centres, downsample_lidar_depth

from .batch import to_device
from .evaluate import scene_sequences


def _confusion(gt: torch.Tensor, pred: torch.Tensor, n: int) -> np.ndarray:
    """(n, n) counts, rows = ground truth, columns = prediction, of two equal-shape index tensors."""
    flat = (gt.reshape(-1).long() * n + pred.reshape(-1).long()).cpu().numpy()
    return np.bincount(flat, minlength=n * n).reshape(n, n)


@torch.no_grad()
def readout_confusions(model, dataset, collate, device, every: int = 1, mask_key: str | None = "mask_camera") -> dict:
    """Confusion matrices (model class indices, free last) of every read-out over the dataset.

    Streams each scene in order (state carried, as evaluation does), scoring every
    ``every``-th frame. Returns ``{readout: (C, C) int64}`` with C = model classes + free
    ("image" is (C-1, C-1): the 2D head has no free class). With LiDAR in the batch, "depth" is a
    (C-1, 3) float64 array per class of the feature cells' LiDAR-projected label: cells scored,
    cells whose argmax depth bin is within one bin of the LiDAR depth, and the summed absolute
    error of the argmax bin's centre in metres: whether the lifting puts each class at its depth.
    """
    labels = model.labels
    c = labels.num_nonfree + 1
    out = {}
    was_training = model.training
    model.eval()
    try:
        for _, indices in scene_sequences(dataset):
            state = None
            for k, i in enumerate(indices):
                item = dataset[i]
                batch = to_device(collate([item]), device)
                outputs, state = model(batch, state)
                pred, state = model.predict(outputs, state)
                if k % every:
                    continue
                gt = labels.to_index(batch["semantics"][0])
                keep = batch[mask_key][0].bool() if mask_key and mask_key in batch else torch.ones_like(gt, dtype=torch.bool)
                reads = {"panoptic": labels.to_index(pred["semantics"][0])}
                if outputs.voxel_sem_logits is not None:
                    reads["voxel_head"] = outputs.voxel_sem_logits[0].argmax(0)
                probs, occ = outputs.gauss_class_probs[0], outputs.gauss_occupancy[0]
                reads["gaussians"] = torch.cat([probs, (1 - occ)[None]], 0).argmax(0)
                for name, r in reads.items():
                    out[name] = out.get(name, 0) + _confusion(gt[keep], r[keep], c)
                if "lidar_depth" not in batch:
                    continue
                t = pixel_class_targets(batch["lidar_depth"], gt[None], batch["intrinsics"], batch["cam_to_ego"],
                                        model.grid, labels.num_nonfree, model.stride)[0]
                ok = t >= 0
                if model.image_sem_head is not None:
                    lg = model.image_sem_head(outputs.image_feats.flatten(0, 1))  # the frame's own features
                    out["image"] = out.get("image", 0) + _confusion(t[ok], lg.argmax(1)[ok], c - 1)
                out["depth"] = out.get("depth", 0) + _depth_by_class(outputs.depth_logits[0], batch["lidar_depth"],
                                                                     t, model.lifting.cfg, model.stride, c - 1)
    finally:
        model.train(was_training)
    return out


@torch.no_grad()
def image_part_confusions(model, dataset, collate, device, every: int = 1) -> dict:
    """``{"depth", "image"}`` of :func:`readout_confusions` from the image part alone (backbone, neck,
    depth head, 2D head: no 3D stage runs), over every ``every``-th frame of ``dataset``.

    For an image part pre-trained on its own (``tools/pretrain_image.py``), before any 3D stage exists.
    """
    if model.image_sem_head is None:
        raise ValueError("the image part has no 2D class head (model.loss.image_semantic_weight is 0)")
    n = model.labels.num_nonfree
    out = {"depth": np.zeros((n, 3)), "image": np.zeros((n, n), dtype=np.int64)}
    was_training = model.training
    model.eval()
    try:
        for i in range(0, len(dataset), every):
            batch = to_device(collate([dataset[i]]), device)
            if "lidar_depth" not in batch:
                raise KeyError("image read-outs need batch['lidar_depth']")
            feats = model.image_features(batch["images"])
            logits, _ = model.lifting.head(feats.flatten(0, 1))
            gt = model.labels.to_index(batch["semantics"])
            t = pixel_class_targets(batch["lidar_depth"], gt, batch["intrinsics"], batch["cam_to_ego"],
                                    model.grid, n, model.stride)[0]
            out["depth"] += _depth_by_class(logits, batch["lidar_depth"], t, model.lifting.cfg, model.stride, n)
            ok = t >= 0
            out["image"] += _confusion(t[ok], model.image_sem_head(feats.flatten(0, 1)).argmax(1)[ok], n)
    finally:
        model.train(was_training)
    return out


def _depth_by_class(logits: torch.Tensor, lidar_depth: torch.Tensor, targets: torch.Tensor, lift_cfg: dict,
                    stride: int, n: int) -> np.ndarray:
    """(n, 3) [cells, within one bin, sum |error| m] per class of one frame's depth argmax.

    logits: (N, D, h, w); lidar_depth: (1, N, H, W) metres; targets: (N, h, w) class or -1.
    """
    depth = downsample_lidar_depth(lidar_depth, stride)[0][..., :logits.shape[-2], :logits.shape[-1]].double()
    step = (lift_cfg["depth_max"] - lift_cfg["depth_min"]) / lift_cfg["depth_bins"]
    centres = depth_bin_centres(lift_cfg, dtype=torch.float64, device=logits.device)
    pred = centres[logits.argmax(1)]
    ok = (targets >= 0) & (depth >= lift_cfg["depth_min"]) & (depth < lift_cfg["depth_max"])
    cls, err = targets[ok].long(), (pred - depth)[ok].abs()
    out = np.zeros((n, 3))
    out[:, 0] = np.bincount(cls.cpu().numpy(), minlength=n)
    out[:, 1] = np.bincount(cls.cpu().numpy(), weights=(err <= 1.5 * step).double().cpu().numpy(), minlength=n)
    out[:, 2] = np.bincount(cls.cpu().numpy(), weights=err.cpu().numpy(), minlength=n)
    return out


def summarise(confusions: dict, labels, class_names) -> dict:
    """Per read-out: per-class IoU (None where the class is absent from the ground truth), the
    things / stuff means, and, per thing class, the share of its voxels each read-out calls free
    (``thing_voxels_called_free``) and its whole confusion row (``thing_rows``: {predicted class:
    share}, largest first)."""
    index_names = [class_names[int(k)] for k in labels.index_to_class]
    is_thing = labels.index_is_thing.numpy()
    res = {}
    for name, cm in confusions.items():
        if name == "depth":
            res[name] = {index_names[i]: {"cells": int(cm[i, 0]), "within_one_bin": float(cm[i, 1] / cm[i, 0]),
                                          "mean_abs_error_m": float(cm[i, 2] / cm[i, 0])}
                         for i in range(cm.shape[0]) if cm[i, 0] > 0}
            continue
        n = cm.shape[0]
        tp = np.diag(cm).astype(np.float64)
        denom = cm.sum(0) + cm.sum(1) - tp
        present = cm.sum(1) > 0
        iou = np.where(present, tp / np.maximum(denom, 1), np.nan)
        classes = range(n if n < len(index_names) else n - 1)   # free is not a class of the mean
        things = [iou[i] for i in classes if present[i] and is_thing[i]]
        stuff = [iou[i] for i in classes if present[i] and not is_thing[i]]
        entry = {"per_class_IoU": {index_names[i]: float(iou[i]) for i in classes if present[i]},
                 "things_mIoU": float(np.mean(things)) if things else None,
                 "stuff_mIoU": float(np.mean(stuff)) if stuff else None}
        # each thing class's row: the shares of its voxels (pixels, for "image") each class gets
        entry["thing_rows"] = {index_names[i]: {index_names[k]: float(cm[i, k] / cm[i].sum())
                                                for k in np.argsort(-cm[i], kind="stable") if cm[i, k] > 0}
                               for i in classes if present[i] and is_thing[i]}
        if n == len(index_names):
            entry["thing_voxels_called_free"] = {index_names[i]: float(cm[i, n - 1] / cm[i].sum())
                                                 for i in classes if present[i] and is_thing[i]}
        res[name] = entry
    return res
