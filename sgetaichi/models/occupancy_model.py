"""The 4D panoptic occupancy model: images -> lifted volume -> Gaussians -> splat -> mask decoder -> tracks.

``outputs, state = model(batch, state)`` runs one frame for B sequences;
``model.losses(outputs, batch, state)`` computes the training losses (and moves the
training-time query tracking forward); ``model.predict(outputs, state)`` gives
per-voxel semantics and track ids; ``model.warmup(batch, state)`` runs only the
encoder (SGE's warm-up frames; an encoder that carries nothing skips them). The state
is a :class:`~.model_state.ModelState`. The decoder reads the splatted Gaussians, beside
this frame's UNet volume unless ``model.fusion.volume`` is false.
The Gaussian encoder is swappable (``encoders.build_encoder``): ``per_frame``
(LaGS) or ``streaming`` (SGE).
"""
from __future__ import annotations

import torch
from torch import nn

import engine
from sgetaichi import seeding

from .backbones import build_backbone
from .encoders import FrameInputs, build_encoder, fine_source_channels
from .labels import LabelSpace
from .image_semantics import image_semantic_loss, pixel_class_targets, thing_cell_weight
from .image_pretrained import freeze_image_part, frozen_image_modules, load_image_part
from .lifting import Lifting, depth_loss
from .config_rules import check_model_config
from .criterion import assigned_slots, decoder_losses
from .loss_region import loss_region
from .losses import gaussian_semantic_loss, voxel_semantic_loss
from .mask_decoder import MaskDecoder
from .matching import batch_box_targets, build_segments, sample_points
from .model_state import ModelState
from .neck import FPNNeck
from .outputs import ModelOutputs
from .panoptic import panoptic_fusion, voxel_head_fusion
from .point_transformer import ImageContext
from .position_encoding import CameraRayEncoder
from .pyramid3d import Pyramid3D
from .splat_fusion import SplatFusion, splat_gaussians
from .tracker import slots_to_instances, step_tracks

_BATCH_KEYS = ("images", "intrinsics", "cam_to_ego", "is_first")
ENCODER_LOSSES = ("depth_splat", "fov", "consistency", "accuracy")  # weights: model.loss.<name>_weight


def frame_cameras(intrinsics: torch.Tensor, cam_to_ego: torch.Tensor, image_hw) -> list:
    """B ``engine.Cameras`` (world = ego) from (B, N, 3, 3) intrinsics and (B, N, 4, 4) cam_to_ego."""
    h, w = (int(v) for v in image_hw)
    w2c = torch.linalg.inv(cam_to_ego.double()).to(intrinsics.dtype)
    return [engine.Cameras(intrinsics[b], w2c[b], width=w, height=h) for b in range(intrinsics.shape[0])]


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
        check_model_config(cfg)   # every cross-key rule, once; the parts trust the config
        self.cfg = cfg
        self.labels = LabelSpace(class_table)
        self.grid = engine.VoxelGrid.from_range(cfg["grid"]["pc_range"], cfg["grid"]["voxel_size"])
        self.stride = int(cfg["neck"]["stride"])
        self.register_buffer("pixel_mean", torch.tensor(cfg["image"]["mean"]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(cfg["image"]["std"]).view(1, 3, 1, 1), persistent=False)
        self.backbone = build_backbone(cfg["backbone"])
        nc = cfg["neck"]["channels"]
        # the backbone's maps from the neck's stride down (stride 16 keeps C4 + C5, as before)
        self._first_level = self.backbone.strides.index(self.stride)
        self.neck = FPNNeck(self.backbone.out_channels[self._first_level:], nc)
        self.lifting = Lifting(cfg["lifting"], nc, self.grid, self.stride)
        self.pyramid = Pyramid3D(cfg["lifting"]["context_channels"], cfg["pyramid"])
        ed = cfg["encoder"]["dim"]
        self.encoder_tokens = ImageTokens(nc, ed)
        dynamic = [int(self.labels.class_to_index[c]) for c in class_table.dynamic_classes]
        fine_ch = fine_source_channels(cfg["encoder"], cfg["pyramid"])
        self.encoder = build_encoder(cfg["encoder"], cfg["pyramid"]["channels"][-1], fine_ch,
                                     self.labels.num_nonfree, cfg["splat"]["embed_dim"], self.grid, dynamic)
        # model.fusion.volume false: the splatted Gaussians alone (no UNet volume input channels)
        self.fusion = SplatFusion(cfg["pyramid"]["out_channels"] if cfg["fusion"]["volume"] else 0,
                                  cfg["splat"]["embed_dim"], cfg["fusion"]["channels"], cfg["fusion"]["mid_channels"])
        dd = cfg["decoder"]["dim"]
        self.decoder_tokens = ImageTokens(nc, dd)
        self.decoder = MaskDecoder(cfg["decoder"], cfg["fusion"]["channels"], self.labels.num_nonfree, self.grid,
                                   keypoint_ch=ed)
        self.num_instance = cfg["decoder"]["instance_queries"]
        # Optional dense supervision of the volume the masks are read from (classes + free).
        self.voxel_sem_head = (nn.Conv3d(cfg["fusion"]["channels"], self.labels.num_nonfree + 1, 1)
                               if cfg["loss"]["voxel_semantic_weight"] > 0 else None)
        # Optional 2D class head on the neck features, trained on LiDAR-projected voxel labels
        self.image_sem_head = (nn.Conv2d(nc, self.labels.num_nonfree, 1)
                               if cfg["loss"]["image_semantic_weight"] > 0 else None)
        # point-sampling draws repeat from the seed and a call count that is saved with the
        # weights, so a resumed run continues the same sequence
        self.register_buffer("loss_calls", torch.zeros((), dtype=torch.long))
        if cfg["image_pretrained"]:   # the image part trained on images alone (tools/pretrain_image.py)
            load_image_part(self, cfg["image_pretrained"])
        # BatchNorm layers that train() keeps in eval mode: the backbone's with backbone.frozen_bn,
        # the frozen image part's with freeze_image (their pre-trained statistics stay)
        self._frozen_bn = ([m for m in self.backbone.modules() if isinstance(m, nn.BatchNorm2d)]
                           if cfg["backbone"].get("frozen_bn") else [])
        if cfg.get("freeze_image"):   # the image part keeps its pre-trained weights (no backward through it)
            freeze_image_part(self)
            self._frozen_bn += [m for m in frozen_image_modules(self) if m not in self._frozen_bn]

    # ------------------------------------------------------------------ state
    def init_state(self, batch: int, device) -> ModelState:
        """Fresh per-sequence state for B sequences."""
        return ModelState.fresh(batch, self.num_instance, self.cfg["decoder"]["dim"], device)

    @staticmethod
    def detach_state(state: ModelState) -> ModelState:
        """The same state with every tensor detached (no gradients across frames)."""
        return state.detach()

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
        """(B, N, 3, H, W) in [0, 1] -> neck features (B, N, C, H/s, W/s), s = model.neck.stride."""
        b, n = images.shape[:2]
        x = (images.flatten(0, 1) - self.pixel_mean) / self.pixel_std
        f = self.neck(self.backbone(x)[self._first_level:])
        return f.reshape(b, n, *f.shape[1:])

    def _frame_inputs(self, batch: dict, state: ModelState | None):
        """Shared start of forward and warmup: (state after scene resets, features, FrameInputs, extras)."""
        self._check_batch(batch)
        images = batch["images"]
        b, dev = images.shape[0], images.device
        hw = tuple(images.shape[-2:])
        if state is None:
            state = self.init_state(b, dev)
        if not isinstance(state, ModelState):
            raise TypeError(f"state must be a ModelState (or None), got {type(state).__name__}")
        state = state.reset(batch["is_first"])
        intr, c2e = batch["intrinsics"].float(), batch["cam_to_ego"].float()
        feats = self.image_features(images)
        volume, depth_logits = self.lifting(feats, intr, c2e, hw, batch.get("lidar_depth"))
        levels, full = self.pyramid(volume)
        enc_img = self.encoder_tokens(feats, intr, c2e, hw, self.stride, self.grid)
        ego_motion = batch.get("ego_motion")
        if ego_motion is None:
            ego_motion = torch.eye(4, dtype=torch.float64).expand(b, 4, 4)
        ego_motion = ego_motion.to(device=dev, dtype=torch.float64)
        if not bool(torch.isfinite(ego_motion).all()):
            raise ValueError("batch['ego_motion'] contains NaN or infinite values")
        frame = FrameInputs(levels, full, enc_img, batch["is_first"].to(dev), ego_motion,
                            frame_cameras(batch["intrinsics"], batch["cam_to_ego"], hw), self.grid)
        return state, feats, frame, depth_logits, full

    @torch.no_grad()
    def warmup(self, batch: dict, state: ModelState | None = None) -> ModelState:
        """A warm-up frame: the encoder only (no decoder, no loss), to build SGE's state.

        An encoder that carries nothing (the per-frame one) skips it: the state only sees the
        frame's scene start, so a config with warm-up frames runs for both encoders alike.
        """
        if not self.encoder.carries_state:
            self._check_batch(batch)
            if state is None:
                state = self.init_state(batch["images"].shape[0], batch["images"].device)
            return state.reset(batch["is_first"])
        state, _, frame, _, _ = self._frame_inputs(batch, state)
        enc = self.encoder(frame, state.encoder)
        enc_state = enc.state
        if enc_state is not None and self.encoder.needs_occupancy:
            _, _, occupancy = splat_gaussians(enc.gaussians, self.grid, self.cfg["splat"])
            enc_state = self.encoder.observe(enc_state, occupancy)
        return state.replace(encoder=enc_state)

    def forward(self, batch: dict, state: ModelState | None = None):
        state, feats, frame, depth_logits, full = self._frame_inputs(batch, state)
        images = batch["images"]
        b, hw = images.shape[0], tuple(images.shape[-2:])
        intr, c2e = batch["intrinsics"].float(), batch["cam_to_ego"].float()
        enc = self.encoder(frame, state.encoder)
        gaussians = enc.gaussians
        embed, class_probs, occupancy = splat_gaussians(gaussians, self.grid, self.cfg["splat"])
        vox = self.fusion(full if self.fusion.reads_volume else None, embed, occupancy)
        dec_img = self.decoder_tokens(feats, intr, c2e, hw, self.stride, self.grid)
        init_q = self.decoder.initial_instance_queries(b)
        inst_q = torch.where(state.carry[..., None], state.queries.to(init_q.dtype), init_q)
        ref = None  # tracked slots start from their last box, moved (box head only)
        if self.decoder.box_head is not None and state.boxes is not None:
            ref = self.decoder.tracked_reference(state.boxes, frame.ego_motion)
        dec = self.decoder(vox, dec_img, inst_q, ref, state.carry, enc.keypoints)  # keypoints: the coarse stream
        voxel_sem = self.voxel_sem_head(vox) if self.voxel_sem_head is not None else None
        image_sem = None
        if self.image_sem_head is not None and self.training and self.image_sem_head.weight.requires_grad:
            image_sem = self.image_sem_head(feats.flatten(0, 1)).reshape(b, feats.shape[1], -1, *feats.shape[-2:])
        outputs = ModelOutputs(dec, gaussians, enc.query_feats, class_probs, occupancy, enc.aux, depth_logits, feats,
                               voxel_sem, image_sem)
        enc_state = self.encoder.observe(enc.state, occupancy) if enc.state is not None else None
        boxes = dec.boxes[-1].detach() if dec.boxes is not None else state.boxes
        return outputs, state.replace(encoder=enc_state, boxes=boxes)

    # ----------------------------------------------------------------- losses
    def losses(self, outputs: ModelOutputs, batch: dict, state: ModelState):
        """Weighted losses (dict of scalars, "loss" = total) and the state with this frame's query tracking.

        The dense and decoder losses count the voxels of ``model.loss.region``
        (:mod:`.loss_region`; "observed" reads ``batch["clip_history"]``, the clip so far).
        """
        lc = self.cfg["loss"]
        sem, inst = batch["semantics"], batch["instances"]
        b = sem.shape[0]
        valid = self.loss_region(batch)
        pts, seg_pts, segments = [], [], []
        gen = seeding.generator(lc["seed"], self.loss_calls)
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
        if outputs.decoder.boxes is not None:  # box head: targets from the instance voxels (velocity from the carried slots)
            box_t, box_w = batch_box_targets(segments, inst, self.grid, state.slot_gt, state.gt_centres,
                                             batch.get("ego_motion"))
        out, assign = decoder_losses(outputs.decoder, segments, pts, seg_pts, state.slot_gt, self.num_instance, lc,
                                     box_t, box_w)
        new_slot_gt, new_centres = assigned_slots(assign, segments, state.slot_gt,
                                                  None if box_t is None else [t[:, :3] for t in box_t])
        sem_index = self.labels.to_index(sem)
        cw = None
        if lc["thing_weight"] != 1.0:  # thing voxels weighted up in the dense losses
            cw = torch.where(self.labels.index_is_thing, float(lc["thing_weight"]), 1.0)
        out["loss_gauss_sem"] = lc["gaussian_semantic_weight"] * gaussian_semantic_loss(
            outputs.gauss_class_probs, outputs.gauss_occupancy, sem_index, valid, lc["free_weight"], cw)
        if outputs.voxel_sem_logits is not None:
            out["loss_voxel_sem"] = lc["voxel_semantic_weight"] * voxel_semantic_loss(
                outputs.voxel_sem_logits, sem_index, valid, lc["free_weight"], cw)
        targets = None
        if outputs.image_sem_logits is not None or lc["depth_thing_weight"] != 1.0:
            if "lidar_depth" not in batch:
                raise KeyError("model.loss.image_semantic_weight > 0 and depth_thing_weight != 1 need "
                               "batch['lidar_depth'] (LiDAR returns looked up in the voxel labels)")
            targets = pixel_class_targets(batch["lidar_depth"], sem_index, batch["intrinsics"], batch["cam_to_ego"],
                                          self.grid, self.labels.num_nonfree, self.stride)
        if outputs.image_sem_logits is not None:
            out["loss_image_sem"] = lc["image_semantic_weight"] * image_semantic_loss(
                outputs.image_sem_logits, targets, cw)
        if "lidar_depth" in batch and lc["depth_weight"] > 0:
            cell_w = None
            if lc["depth_thing_weight"] != 1.0:  # cells whose return lies on an object weighted up
                cell_w = thing_cell_weight(targets, self.labels.index_is_thing, lc["depth_thing_weight"])
            out["loss_depth"] = lc["depth_weight"] * depth_loss(outputs.depth_logits, batch["lidar_depth"],
                                                                self.cfg["lifting"], self.stride, cell_w)
        out.update(self._encoder_losses(outputs, batch, sem_index, valid))
        out["loss"] = sum(out.values())
        # training carries the queries matched to objects (inference: those holding a track)
        return out, state.replace(slot_gt=new_slot_gt, carry=new_slot_gt >= 0, queries=outputs.decoder.query_out,
                                  gt_centres=new_centres if new_centres is not None else state.gt_centres)

    def loss_region(self, batch: dict):
        """(B, X, Y, Z) bool: the voxels this frame's losses count (``model.loss.region``), or None: all."""
        lc = self.cfg["loss"]
        return loss_region(lc["region"], batch, lc["use_camera_mask"], self.grid.origin, self.grid.voxel_size)

    def _encoder_losses(self, outputs: ModelOutputs, batch: dict, sem_index, valid) -> dict:
        """The encoder's own losses (SGE: depth splatting, FoV, consistency, accuracy), weighted."""
        lc = self.cfg["loss"]
        weights = {name: float(lc[f"{name}_weight"]) for name in ENCODER_LOSSES}
        targets = {"sem_index": sem_index, "valid": valid, "free_index": self.labels.num_nonfree}
        raw = self.encoder.losses(outputs.encoder_aux, batch, weights, targets)
        return {f"loss_{k}": weights[k] * v for k, v in raw.items()}

    # ---------------------------------------------------------------- predict
    @torch.no_grad()
    def predict(self, outputs: ModelOutputs, state: ModelState):
        """{"semantics": (B, X, Y, Z) class ids, "instances": (B, X, Y, Z) track ids (0 = stuff/free)}."""
        pc, dec = self.cfg["panoptic"], outputs.decoder
        if pc["semantics"] == "voxel_head":
            sem, slot, detected, scores = voxel_head_fusion(
                outputs.voxel_sem_logits, dec.class_logits[-1], dec.mask_embed[-1], dec.mask_feats, self.labels,
                self.num_instance, pc)
        else:
            sem, slot, detected, scores = panoptic_fusion(dec.class_logits[-1], dec.mask_embed[-1], dec.mask_feats,
                                                          self.labels, self.num_instance, pc)
        tracks, shown = step_tracks(state.tracks, torch.where(detected, scores, 0.0), self.cfg["tracker"])
        inst = slots_to_instances(slot, shown)
        # inference carries the queries that hold a track (training: losses() carries the matched ones)
        new_state = state.replace(tracks=tracks, carry=tracks.track_ids > 0, queries=dec.query_out)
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
        if mode:
            for m in self._frozen_bn:
                m.eval()
        return self
