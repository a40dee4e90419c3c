"""The 4D panoptic occupancy model, as the paper draws it.

``outputs, state = model(batch, state)`` runs one frame for B sequences through the
pipeline, one line a stage::

    images -> features          backbone + FPN neck              image_features
           -> lifted 3D volume  LSS depth distribution            lifting
           -> 3D pyramid        stages + UNet volume              pyramid
           -> Gaussians         per-frame (LaGS) or SGE           encoder (:mod:`.encoders`)
           -> voxel features    splat, fused with the volume      splat_gaussians, fusion
           -> masks, classes    mask decoder, tracked queries     decoder (:mod:`.mask_decoder`)

and returns a :class:`~.outputs.ModelOutputs`. The decoder reads the splatted Gaussians,
beside this frame's UNet volume unless ``model.fusion.volume`` is false. What is not the
forward path has its own part: ``model.losses(outputs, batch, state)`` is the
:class:`~.criterion.Criterion` (matching, every loss, which queries carry over in
training); ``model.predict(outputs, state)`` the :class:`~.postprocess.PostProcessor`
(panoptic fusion and tracker); ``model.warmup(batch, state)`` runs the encoder alone
(SGE's warm-up frames; an encoder that carries nothing skips them). The state is a
:class:`~.model_state.ModelState`, advanced only by its own methods. The config's
cross-key rules are checked once, at build (:mod:`.config_rules`).
"""
from __future__ import annotations

import torch
from torch import nn

import engine
from sgetaichi import seeding

from .backbones import build_backbone
from .config_rules import check_model_config
from .criterion import Criterion
from .encoders import FrameInputs, build_encoder, fine_source_channels
from .frame_batch import ImageTokens, check_batch, ego_motion, frame_cameras, image_hw
from .image_pretrained import freeze_image_part, frozen_image_modules, load_image_part
from .labels import LabelSpace
from .lifting import Lifting
from .mask_decoder import MaskDecoder
from .model_state import ModelState
from .neck import FPNNeck
from .outputs import DecoderOutput, ModelOutputs
from .postprocess import PostProcessor
from .pyramid3d import Pyramid3D
from .splat_fusion import SplatFusion, splat_gaussians


class OccupancyModel(nn.Module):
    """Images of B sequences -> per-voxel classes and track ids, one frame at a time (see the module docstring).

    ``cfg``: the merged model config (:data:`~.defaults.DEFAULTS` keys); ``class_table``: the
    dataset's class table (:mod:`sgetaichi.classes`).
    """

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
        # the parts that are not the forward path (plain objects: no state-dict keys of their own)
        self.criterion = Criterion(cfg, self.labels, self.grid, self.stride)
        self.postprocess = PostProcessor(cfg, self.labels, self.num_instance)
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

    def start_frame(self, batch: dict, state: ModelState | None) -> ModelState:
        """The batch checked, and the state this frame starts from: fresh for None, reset where
        ``batch["is_first"]`` (a scene starts)."""
        check_batch(batch)
        if state is None:
            state = self.init_state(batch["images"].shape[0], batch["images"].device)
        if not isinstance(state, ModelState):
            raise TypeError(f"state must be a ModelState (or None), got {type(state).__name__}")
        return state.reset(batch["is_first"])

    # ---------------------------------------------------------------- forward
    def forward(self, batch: dict, state: ModelState | None = None) -> tuple[ModelOutputs, ModelState]:
        """One frame: (its outputs, the state with this frame's encoder state and boxes)."""
        state = self.start_frame(batch, state)
        feats = self.image_features(batch["images"])                          # images -> features
        volume, depth_logits = self.lift(feats, batch)                        # -> lifted 3D volume
        levels, full = self.pyramid(volume)                                   # -> 3D pyramid
        frame = self.frame_inputs(batch, feats, levels, full)
        enc = self.encoder(frame, state.encoder)                              # -> Gaussians
        embed, class_probs, occupancy = splat_gaussians(enc.gaussians, self.grid, self.cfg["splat"])   # -> splat
        vox = self.fusion(full if self.fusion.reads_volume else None, embed, occupancy)
        dec = self.decode(vox, feats, batch, frame.ego_motion, state, enc.keypoints)   # -> masks, classes
        voxel_sem, image_sem = self.class_heads(vox, feats)
        outputs = ModelOutputs(dec, enc.gaussians, enc.query_feats, class_probs, occupancy, enc.aux, depth_logits,
                               feats, voxel_sem, image_sem)
        boxes = dec.boxes[-1] if dec.boxes is not None else None
        return outputs, state.after_forward(self.encoder.observe(enc.state, occupancy), boxes)

    @torch.no_grad()
    def warmup(self, batch: dict, state: ModelState | None = None) -> ModelState:
        """A warm-up frame: the encoder only (no decoder, no loss), to build SGE's state.

        An encoder that carries nothing (the per-frame one) skips it: the state only sees the
        frame's scene start, so a config with warm-up frames runs for both encoders alike.
        """
        state = self.start_frame(batch, state)
        if not self.encoder.carries_state:
            return state
        feats = self.image_features(batch["images"])
        volume, _ = self.lift(feats, batch)
        levels, full = self.pyramid(volume)
        enc = self.encoder(self.frame_inputs(batch, feats, levels, full), state.encoder)
        enc_state = enc.state
        if enc_state is not None and self.encoder.needs_occupancy:   # density-aware sampling reads the splat
            _, _, occupancy = splat_gaussians(enc.gaussians, self.grid, self.cfg["splat"])
            enc_state = self.encoder.observe(enc_state, occupancy)
        return state.after_forward(enc_state)

    def image_features(self, images):
        """(B, N, 3, H, W) in [0, 1] -> neck features (B, N, C, H/s, W/s), s = model.neck.stride."""
        b, n = images.shape[:2]
        x = (images.flatten(0, 1) - self.pixel_mean) / self.pixel_std
        f = self.neck(self.backbone(x)[self._first_level:])
        return f.reshape(b, n, *f.shape[1:])

    def lift(self, feats, batch: dict):
        """Neck features -> (volume (B, C, X, Y, Z), depth logits (B, N, bins, h, w))."""
        return self.lifting(feats, batch["intrinsics"].float(), batch["cam_to_ego"].float(), image_hw(batch),
                            batch.get("lidar_depth"))

    def image_tokens(self, tokens: ImageTokens, feats, batch: dict):
        """The neck features as one consumer's tokens (``encoder_tokens`` or ``decoder_tokens``)."""
        return tokens(feats, batch["intrinsics"].float(), batch["cam_to_ego"].float(), image_hw(batch), self.stride,
                      self.grid)

    def frame_inputs(self, batch: dict, feats, levels, full) -> FrameInputs:
        """What the encoder reads of this frame: the pyramid, its image tokens, ego motion and cameras."""
        dev = batch["images"].device
        tokens = self.image_tokens(self.encoder_tokens, feats, batch)
        return FrameInputs(levels, full, tokens, batch["is_first"].to(dev), ego_motion(batch),
                           frame_cameras(batch["intrinsics"], batch["cam_to_ego"], image_hw(batch)), self.grid)

    def decode(self, vox, feats, batch: dict, motion, state: ModelState, keypoints) -> DecoderOutput:
        """The mask decoder on the fused volume (B, C, X, Y, Z): the slots that carry start from their
        last query and, with the box head, look around their last box moved by ``motion`` (B, 4, 4)."""
        img = self.image_tokens(self.decoder_tokens, feats, batch)
        init_q = self.decoder.initial_instance_queries(feats.shape[0])
        queries = torch.where(state.carry[..., None], state.queries.to(init_q.dtype), init_q)
        ref = None
        if self.decoder.box_head is not None and state.boxes is not None:
            ref = self.decoder.tracked_reference(state.boxes, motion)
        return self.decoder(vox, img, queries, ref, state.carry, keypoints)   # keypoints: the coarse stream

    def class_heads(self, vox, feats):
        """The optional class heads: per voxel (B, C + 1, X, Y, Z) and, while it trains, per
        image cell (B, N, C, h, w); None where off."""
        voxel = self.voxel_sem_head(vox) if self.voxel_sem_head is not None else None
        image = None
        if self.image_sem_head is not None and self.training and self.image_sem_head.weight.requires_grad:
            b, n = feats.shape[:2]
            image = self.image_sem_head(feats.flatten(0, 1)).reshape(b, n, -1, *feats.shape[-2:])
        return voxel, image

    # ------------------------------------------------- the parts beside the forward
    def losses(self, outputs: ModelOutputs, batch: dict, state: ModelState):
        """Weighted losses ({name: scalar}, "loss" = total) and the state with this frame's matching
        (:class:`~.criterion.Criterion`)."""
        # this call's point-sampling draws: the seed and the call count saved with the weights
        generator = seeding.generator(self.cfg["loss"]["seed"], self.loss_calls)
        self.loss_calls += 1
        return self.criterion(outputs, batch, state, generator, self.encoder)

    @torch.no_grad()
    def predict(self, outputs: ModelOutputs, state: ModelState):
        """({"semantics": (B, X, Y, Z) class ids, "instances": (B, X, Y, Z) track ids (0 = stuff/free)},
        the state with this frame's tracks) (:class:`~.postprocess.PostProcessor`)."""
        return self.postprocess(outputs, state)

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
