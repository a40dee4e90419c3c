"""The 4D panoptic occupancy model: images -> lifted volume -> Gaussians -> splat -> mask decoder -> tracks.

``outputs, state = model(batch, state)`` runs one frame for B sequences;
``model.losses(outputs, batch, state)`` computes the training losses (and moves the
training-time query tracking forward); ``model.predict(outputs, state)`` gives
per-voxel semantics and track ids. The Gaussian encoder is swappable
(``gaussian_encoder.build_encoder``).
"""
from __future__ import annotations

import torch
from torch import nn

import engine

from .backbones import build_backbone
from .gaussian_encoder import FrameInputs, build_encoder
from .labels import LabelSpace
from .lifting import Lifting, depth_loss
from .criterion import assigned_slots, decoder_losses
from .losses import gaussian_semantic_loss, voxel_semantic_loss
from .mask_decoder import MaskDecoder
from .matching import batch_box_targets, build_segments, sample_points
from .neck import FPNNeck
from .panoptic import panoptic_fusion
from .point_transformer import ImageContext
from .position_encoding import CameraRayEncoder
from .pyramid3d import Pyramid3D
from .splat_fusion import SplatFusion, splat_gaussians
from .tracker import init_tracks, reset_tracks, slots_to_instances, step_tracks

_BATCH_KEYS = ("images", "intrinsics", "cam_to_ego", "is_first")


class ImageTokens(nn.Module):
    """Neck maps -> tokens for one consumer: (B, N, C, h, w) -> ImageContext at ``dim`` channels."""

    def __init__(self, in_ch: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(in_ch, dim, 1)
        self.rays = CameraRayEncoder(dim)

    def forward(self, feats, intrinsics, cam_to_ego, image_hw, stride, grid) -> ImageContext:
        b, n, c, h, w = feats.shape
        f = self.proj(feats.flatten(0, 1)).reshape(b, n, -1, h, w)
        tokens = f.permute(0, 1, 3, 4, 2).reshape(b, n * h * w, -1)
        pos = self.rays(intrinsics.float(), cam_to_ego.float(), h, w, stride, grid)
        return ImageContext(tokens, pos, f, intrinsics.float(), cam_to_ego.float(), image_hw)


class OccupancyModel(nn.Module):
    def __init__(self, cfg: dict, class_table):
        super().__init__()
        self.cfg = cfg
        self.labels = LabelSpace(class_table)
        self.grid = engine.VoxelGrid.from_range(cfg["grid"]["pc_range"], cfg["grid"]["voxel_size"])
        if cfg["neck"]["stride"] != 16:
            raise ValueError("model.neck.stride must be 16 (the neck fuses the stride-16 and stride-32 maps)")
        if cfg["encoder"]["point_transformer"]["dim"] != cfg["encoder"]["dim"]:
            raise ValueError("model.encoder.point_transformer.dim must equal model.encoder.dim")
        self.stride = 16
        self.register_buffer("pixel_mean", torch.tensor(cfg["image"]["mean"]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(cfg["image"]["std"]).view(1, 3, 1, 1), persistent=False)
        self.backbone = build_backbone(cfg["backbone"])
        nc = cfg["neck"]["channels"]
        self.neck = FPNNeck(self.backbone.out_channels, nc)
        self.lifting = Lifting(cfg["lifting"], nc, self.grid, self.stride)
        self.pyramid = Pyramid3D(cfg["lifting"]["context_channels"], cfg["pyramid"])
        ed = cfg["encoder"]["dim"]
        self.encoder_tokens = ImageTokens(nc, ed)
        self.encoder = build_encoder(cfg["encoder"], cfg["pyramid"]["channels"][-1], cfg["pyramid"]["out_channels"],
                                     self.labels.num_nonfree, cfg["splat"]["embed_dim"], self.grid)
        self.fusion = SplatFusion(cfg["pyramid"]["out_channels"], cfg["splat"]["embed_dim"], cfg["fusion"]["channels"],
                                  cfg["fusion"]["mid_channels"])
        dd = cfg["decoder"]["dim"]
        self.decoder_tokens = ImageTokens(nc, dd)
        self.decoder = MaskDecoder(cfg["decoder"], cfg["fusion"]["channels"], self.labels.num_nonfree, self.grid,
                                   keypoint_ch=ed)
        self.num_instance = cfg["decoder"]["instance_queries"]
        # Optional dense supervision of the volume the masks are read from (classes + free).
        self.voxel_sem_head = (nn.Conv3d(cfg["fusion"]["channels"], self.labels.num_nonfree + 1, 1)
                               if cfg["loss"]["voxel_semantic_weight"] > 0 else None)
        # point-sampling draws repeat from the seed and a call count that is saved with the
        # weights, so a resumed run continues the same sequence
        self.register_buffer("loss_calls", torch.zeros((), dtype=torch.long))

    # ------------------------------------------------------------------ state
    def init_state(self, batch: int, device) -> dict:
        """Fresh per-sequence state for B sequences."""
        d = self.cfg["decoder"]["dim"]
        return {"encoder": None,
                "queries": torch.zeros(batch, self.num_instance, d, device=device),
                "carry": torch.zeros(batch, self.num_instance, dtype=torch.bool, device=device),
                "slot_gt": torch.full((batch, self.num_instance), -1, dtype=torch.long, device=device),
                "tracks": init_tracks(batch, self.num_instance, device),
                "carry_set": False}

    def _reset(self, state: dict, reset: torch.Tensor) -> dict:
        r = reset.to(state["carry"].device)
        state = dict(state)
        state["carry"] = state["carry"] & ~r[:, None]
        state["slot_gt"] = torch.where(r[:, None], -1, state["slot_gt"])
        state["tracks"] = reset_tracks(state["tracks"], r)
        return state

    def detach_state(self, state):
        """The same state with every tensor detached (no gradients across frames)."""
        if isinstance(state, torch.Tensor):
            return state.detach()
        if isinstance(state, dict):
            return {k: self.detach_state(v) for k, v in state.items()}
        if isinstance(state, (list, tuple)):
            return type(state)(self.detach_state(v) for v in state)
        if hasattr(state, "__dataclass_fields__"):
            return type(state)(**{k: self.detach_state(getattr(state, k)) for k in state.__dataclass_fields__})
        return state

    # ---------------------------------------------------------------- forward
    def _check_batch(self, batch):
        for k in _BATCH_KEYS:
            if k not in batch:
                raise KeyError(f"model batch is missing {k!r}; it has {sorted(batch)}")
        im = batch["images"]
        if im.dim() != 5 or im.shape[2] != 3:
            raise ValueError(f"batch['images'] must be (B, N, 3, H, W), got {tuple(im.shape)}")
        b, n = im.shape[:2]
        if tuple(batch["intrinsics"].shape) != (b, n, 3, 3) or tuple(batch["cam_to_ego"].shape) != (b, n, 4, 4):
            raise ValueError(f"batch intrinsics {tuple(batch['intrinsics'].shape)} / cam_to_ego "
                             f"{tuple(batch['cam_to_ego'].shape)} do not match images (B={b}, N={n})")
        if not bool(torch.isfinite(batch["cam_to_ego"]).all()):
            raise ValueError("batch['cam_to_ego'] contains NaN or infinite values")

    def image_features(self, images):
        """(B, N, 3, H, W) in [0, 1] -> neck features (B, N, C, H/16, W/16)."""
        b, n = images.shape[:2]
        x = (images.flatten(0, 1) - self.pixel_mean) / self.pixel_std
        f = self.neck(self.backbone(x))
        return f.reshape(b, n, *f.shape[1:])

    def forward(self, batch: dict, state: dict | None = None):
        self._check_batch(batch)
        images = batch["images"]
        b, dev = images.shape[0], images.device
        hw = tuple(images.shape[-2:])
        if state is None:
            state = self.init_state(b, dev)
        state = self._reset(state, batch["is_first"])
        intr, c2e = batch["intrinsics"].float(), batch["cam_to_ego"].float()

        feats = self.image_features(images)
        volume, depth_logits = self.lifting(feats, intr, c2e, hw)
        levels, full = self.pyramid(volume)
        enc_img = self.encoder_tokens(feats, intr, c2e, hw, self.stride, self.grid)
        ego_motion = batch.get("ego_motion", torch.eye(4, dtype=torch.float64).expand(b, 4, 4))
        frame = FrameInputs(levels, full, enc_img, batch["is_first"], ego_motion)
        gaussians, query_feats, enc_state = self.encoder(frame, state["encoder"])
        embed, class_probs, occupancy = splat_gaussians(gaussians, self.grid, self.cfg["splat"])
        vox = self.fusion(full, embed, occupancy)
        dec_img = self.decoder_tokens(feats, intr, c2e, hw, self.stride, self.grid)
        init_q = self.decoder.initial_instance_queries(b)
        inst_q = torch.where(state["carry"][..., None], state["queries"].to(init_q.dtype), init_q)
        ref = None  # tracked slots start from their last box, moved (box head only)
        if self.decoder.box_head is not None and state.get("boxes") is not None:
            ref = self.decoder.tracked_reference(state["boxes"], ego_motion)
        kc = self.cfg["encoder"]["coarse"]["num_queries"]  # keypoints: the coarse Gaussians (listed first)
        dec = self.decoder(vox, dec_img, inst_q, ref, state["carry"], (query_feats[:, :kc], gaussians.means[:, :kc]))
        outputs = dict(dec)
        outputs.update({"depth_logits": depth_logits, "gaussians": gaussians, "query_feats": query_feats,
                        "gauss_class_probs": class_probs, "gauss_occupancy": occupancy})
        if self.voxel_sem_head is not None:
            outputs["voxel_sem_logits"] = self.voxel_sem_head(vox)
        new_state = dict(state)
        new_state["encoder"] = enc_state
        if "boxes" in dec:
            new_state["boxes"] = dec["boxes"][-1].detach()
        new_state["carry_set"] = False
        return outputs, new_state

    # ----------------------------------------------------------------- losses
    def losses(self, outputs: dict, batch: dict, state: dict):
        """Weighted losses (dict of scalars, "loss" = total) and the state with this frame's query tracking."""
        lc = self.cfg["loss"]
        sem, inst = batch["semantics"], batch["instances"]
        b = sem.shape[0]
        valid = batch["mask_camera"].bool() if lc["use_camera_mask"] and "mask_camera" in batch else None
        pts, seg_pts, segments = [], [], []
        gen = torch.Generator().manual_seed(int(lc["seed"]) * 1_000_003 + int(self.loss_calls))
        self.loss_calls += 1
        for i in range(b):
            segs = build_segments(sem[i], inst[i], self.labels, None if valid is None else valid[i])
            p = sample_points(sem[i], self.labels, None if valid is None else valid[i], lc["num_points"],
                              gen, lc["occupied_point_fraction"], segs, lc["balanced_point_fraction"]).to(sem.device)
            pts.append(p)
            seg_pts.append(segs.masks[:, p])
            segments.append(segs)
        pts = torch.stack(pts)
        box_t = box_w = None
        if "boxes" in outputs:  # box head: targets from the instance voxels (velocity from the carried slots)
            box_t, box_w = batch_box_targets(segments, inst, self.grid, state["slot_gt"], state.get("gt_centres"),
                                             batch.get("ego_motion"))
        out, assign = decoder_losses(outputs, segments, pts, seg_pts, state["slot_gt"], self.num_instance, lc,
                                     box_t, box_w)
        new_slot_gt, new_centres = assigned_slots(assign, segments, state["slot_gt"],
                                                  None if box_t is None else [t[:, :3] for t in box_t])
        sem_index = self.labels.to_index(sem)
        out["loss_gauss_sem"] = lc["gaussian_semantic_weight"] * gaussian_semantic_loss(
            outputs["gauss_class_probs"], outputs["gauss_occupancy"], sem_index, valid, lc["free_weight"])
        if "voxel_sem_logits" in outputs:
            out["loss_voxel_sem"] = lc["voxel_semantic_weight"] * voxel_semantic_loss(
                outputs["voxel_sem_logits"], sem_index, valid, lc["free_weight"])
        if "lidar_depth" in batch and lc["depth_weight"] > 0:
            out["loss_depth"] = lc["depth_weight"] * depth_loss(outputs["depth_logits"], batch["lidar_depth"],
                                                                self.cfg["lifting"], self.stride)
        out["loss"] = sum(out.values())
        new_state = dict(state)
        new_state["slot_gt"] = new_slot_gt
        if new_centres is not None:
            new_state["gt_centres"] = new_centres
        new_state["carry"] = new_slot_gt >= 0
        new_state["queries"] = outputs["query_out"]
        new_state["carry_set"] = True
        return out, new_state

    # ---------------------------------------------------------------- predict
    @torch.no_grad()
    def predict(self, outputs: dict, state: dict):
        """{"semantics": (B, X, Y, Z) class ids, "instances": (B, X, Y, Z) track ids (0 = stuff/free)}."""
        sem, slot, detected, scores = panoptic_fusion(outputs["class_logits"][-1], outputs["mask_embed"][-1],
                                                      outputs["mask_feats"], self.labels, self.num_instance,
                                                      self.cfg["panoptic"])
        tracks, shown = step_tracks(state["tracks"], torch.where(detected, scores, 0.0), self.cfg["tracker"])
        inst = slots_to_instances(slot, shown)
        new_state = dict(state)
        new_state["tracks"] = tracks
        if not state.get("carry_set", False):  # losses() already set the training-time carry
            new_state["carry"] = tracks["track_ids"] > 0
            new_state["queries"] = outputs["query_out"]
        return {"semantics": sem, "instances": inst}, new_state

    # ------------------------------------------------------------- optimiser
    def param_groups(self, lr: float, backbone_lr: float, weight_decay: float) -> list[dict]:
        """AdamW groups: backbone at ``backbone_lr``; no decay on norms, biases and embeddings."""
        groups = {}
        for name, p in self.named_parameters():
            if not p.requires_grad:
                continue
            is_backbone = name.startswith("backbone.")
            no_decay = p.dim() <= 1 or name.endswith("_embed.weight") or "ref_logits" in name
            key = (is_backbone, no_decay)
            if key not in groups:
                groups[key] = {"params": [], "lr": backbone_lr if is_backbone else lr,
                               "weight_decay": 0.0 if no_decay else weight_decay,
                               "name": ("backbone" if is_backbone else "model") + ("_no_decay" if no_decay else "")}
            groups[key]["params"].append(p)
        return list(groups.values())

    def train(self, mode: bool = True):
        super().train(mode)
        if mode and self.cfg["backbone"].get("frozen_bn"):
            for m in self.backbone.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        return self
