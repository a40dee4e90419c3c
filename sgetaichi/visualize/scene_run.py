"""One scene through a model, frame by frame with the state carried, kept for pictures.

:func:`load_model` builds a model from a config and a checkpoint as the evaluation does
(the checkpoint's encoder type and grid checked, the EMA weights when asked for);
:func:`run_scene` streams the frames of one scene through it and returns one
:class:`FrameRecord` per frame: the ground truth, the prediction and the fine
Gaussians with their query features (for SGE the persistent state's slots with their
confidence ``rho`` and persistent ``slot_id``; for the per-frame encoder this frame's
fresh fine queries, without either).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch


@dataclasses.dataclass
class FrameGaussians:
    """The K fine Gaussians of one frame (ego frame of that frame).

    means (K, 3) m, scales (K, 3) m, opacities (K,), feats (K, D) refined query features,
    classes (K,) dataset class ids (argmax); rho (K,) confidence and slot_id (K,) persistent
    ids for the streaming encoder, None for the per-frame one.
    """

    means: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    feats: np.ndarray
    classes: np.ndarray
    rho: np.ndarray | None = None
    slot_id: np.ndarray | None = None


@dataclasses.dataclass
class FrameRecord:
    """One frame of a scene: GT, prediction, Gaussians (and the cameras when kept).

    semantics / instances / mask_camera: (X, Y, Z) GT; pred_semantics / pred_instances:
    (X, Y, Z) the model's; occupancy (X, Y, Z) float16 the Gaussians' splatted occupancy;
    images (N, H, W, 3) uint8, intrinsics (N, 3, 3), cam_to_ego (N, 4, 4) or None.
    """

    scene: str
    frame_index: int
    token: str
    ego_to_global: np.ndarray
    semantics: np.ndarray
    instances: np.ndarray
    mask_camera: np.ndarray
    pred_semantics: np.ndarray
    pred_instances: np.ndarray
    gaussians: FrameGaussians
    occupancy: np.ndarray
    images: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    cam_to_ego: np.ndarray | None = None
    cam_names: list | None = None


@dataclasses.dataclass
class LoadedModel:
    cfg: dict
    model: torch.nn.Module
    name: str


def load_model(config, checkpoint, overrides=(), root=None, components=None, device="cpu", seed: int = 0,
               build_dataset: bool = True):
    """(LoadedModel, dataset or None, class table) for ``config`` + ``checkpoint`` (``"none"``: random weights).

    The dataset is the config's val split (``data.root`` replaced by ``root``), its grid
    checked against the model's; the split is chosen by the caller through ``overrides``
    (``data.val.split=...``).
    """
    from sgetaichi import config as config_mod
    from sgetaichi.training import Components
    from sgetaichi.training.checkpoint import check_encoder_type, load_checkpoint
    from sgetaichi.training.components import class_table_for
    from sgetaichi.training.eval_data import build_eval_dataset
    from sgetaichi.training.grid_check import check_checkpoint_grid
    from sgetaichi.training.weights import for_checkpoint, load_weights

    comp = components or Components.default()
    overrides = list(overrides) + ([f"data.root={root}"] if root else [])
    cfg = config_mod.load_config(config, overrides, comp.model_defaults, comp.build_dataset)
    ckpt = None
    if str(checkpoint) != "none":
        ckpt = load_checkpoint(checkpoint)
        check_encoder_type(ckpt, cfg["model"], checkpoint)
        check_checkpoint_grid(ckpt, cfg["model"], checkpoint)
    dataset = build_eval_dataset(cfg, comp) if build_dataset else None
    if dataset is not None:
        table = class_table_for(dataset, cfg["data"])
    else:
        from sgetaichi.training.components import FORMAT_TABLES
        from sgetaichi.classes import get_table

        table = get_table(FORMAT_TABLES[cfg["data"]["format"]])
    torch.manual_seed(seed)
    model = comp.build_model(for_checkpoint(cfg["model"]), table).to(device)
    if ckpt is not None:
        load_weights(model, ckpt, checkpoint, cfg["eval"]["use_ema"])
    model.eval()
    name = "random" if ckpt is None else Path(str(checkpoint)).stem
    return LoadedModel(cfg, model, name), dataset, table


def scene_indices(dataset, scene: str | None) -> tuple[str, list[int]]:
    """(scene name, dataset indices in time order) of ``scene`` (None: the first scene of the split)."""
    from sgetaichi.training.evaluate import scene_sequences

    seqs = scene_sequences(dataset)
    if not seqs:
        raise ValueError("the dataset split has no frames")
    if scene is None:
        return seqs[0]
    for name, ix in seqs:
        if name == scene:
            return name, ix
    names = [s for s, _ in seqs]
    raise LookupError(f"scene {scene!r} is not in the split; it has {names[:12]}{' ...' if len(names) > 12 else ''}")


def _gaussians(model, outputs, state) -> FrameGaussians:
    """Sample 0's fine Gaussians: the streaming state's slots, or this frame's fine queries."""
    kf = int(model.cfg["encoder"]["fine"]["num_queries"])   # the fine Gaussians are listed last
    g = outputs.gaussians
    enc = getattr(state, "encoder", None)
    slots = getattr(enc, "slots", None)
    logits = g.class_logits[0, -kf:]
    classes = model.labels.to_class(logits.float().argmax(-1)).cpu().numpy()
    common = dict(means=g.means[0, -kf:].float().cpu().numpy(), scales=g.scales[0, -kf:].float().cpu().numpy(),
                  opacities=g.opacities[0, -kf:].float().cpu().numpy(), classes=classes)
    if slots and slots[0] is not None:
        st = slots[0]
        return FrameGaussians(**common, feats=enc.feats[0].float().cpu().numpy(),
                              rho=st.rho.float().cpu().numpy(), slot_id=st.slot_id.cpu().numpy())
    return FrameGaussians(**common, feats=outputs.query_feats[0, -kf:].float().cpu().numpy())


@torch.no_grad()
def run_scene(model, dataset, indices, collate, device, last: int | None = None, keep_images: bool = False,
              cam_names: bool = True, progress=None) -> list[FrameRecord]:
    """Stream ``indices`` (one scene, time order) through ``model`` from the scene's first frame.

    Args:
        last: stop after this scene frame (position in ``indices``); None: the whole scene.
        keep_images: keep the camera images (uint8), intrinsics and cam_to_ego in the records.
        progress: optional ``f(k, n)`` after each frame.
    """
    from sgetaichi.training.batch import to_device

    model.eval()
    n = len(indices) if last is None else min(len(indices), int(last) + 1)
    state, out = None, []
    for k, i in enumerate(indices[:n]):
        item = dataset[i]
        batch = to_device(collate([item]), device)
        outputs, state = model(batch, state)
        pred, state = model.predict(outputs, state)
        rec = FrameRecord(
            scene=str(item["scene"]), frame_index=int(item["frame_index"]), token=str(item["sample_token"]),
            ego_to_global=item["ego_to_global"].numpy().astype(np.float64),
            semantics=item["semantics"].numpy().astype(np.int16), instances=item["instances"].numpy().astype(np.int32),
            mask_camera=item["mask_camera"].numpy().astype(bool),
            pred_semantics=pred["semantics"][0].cpu().numpy().astype(np.int16),
            pred_instances=pred["instances"][0].cpu().numpy().astype(np.int32),
            gaussians=_gaussians(model, outputs, state),
            occupancy=outputs.gauss_occupancy[0].float().cpu().numpy().astype(np.float16))
        if keep_images:
            rec.images = (item["images"].permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
            rec.intrinsics = item["intrinsics"].numpy().astype(np.float64)
            rec.cam_to_ego = item["cam_to_ego"].numpy().astype(np.float64)
            frames = getattr(dataset, "frames", None)
            if cam_names and frames is not None:
                rec.cam_names = list(frames[i].cam_names)
        out.append(rec)
        if progress is not None:
            progress(k, n)
    return out


__all__ = ["FrameGaussians", "FrameRecord", "LoadedModel", "load_model", "scene_indices", "run_scene"]
