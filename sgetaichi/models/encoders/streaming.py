"""SGE's streaming Gaussian encoder: a persistent, fixed-budget scene state of fine queries.

The per-frame encoder (LaGS) samples K fresh fine queries every frame. This one keeps
them: K slots, each a query feature anchored at a decoded Gaussian centre, carried from
frame to frame. Per frame and sample::

    EMC:      the state moves with the ego vehicle (engine.state: reference = T . centre),
              and carried features learn how they moved (feature-aware EMC, FiLM + gate)
    prune:    survivors by confidence, opacity and region, at most K - M by the policy
    sample:   the rest (>= M) fresh from the volume by feature norm (optionally
              ||f|| exp(-beta d), d the last frame's splatted density moved by ego motion)
    refine:   carried and fresh queries serialised together through the point transformer
    decode:   the Gaussian heads, then the confidence update from this frame's decoded
              opacity and cameras (read by the next frame's pruning)

Only the fine stream persists; the coarse stream is sampled per frame as in LaGS (and,
with ``model.encoder.decode_streams: [fine]``, not decoded into Gaussians at all).
The budget mechanics (geometry and numbers) live in :mod:`engine.state`; this module
composes them with features. Registered as ``streaming`` (:mod:`sgetaichi.models.encoders`).
"""
from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from engine.state import GaussianState, StateConfig, propagate_rotations, pruning_region

from ..encoder_losses import accuracy_target, consistency_loss, depth_splatting_loss, fov_loss
from ..gaussian_head import Gaussians
from ..motion_compensation import FeatureAwareEMC, identity_motion
from ..position_encoding import normalise_points
from ..query_sampling import feature_priority, gather_voxels, thin_priority
from .base import EncoderOutput, FrameInputs
from .per_frame import PerFrameGaussianEncoder

@dataclasses.dataclass(frozen=True)
class StreamState:
    """The encoder's state for B sequences (K = the fine budget).

    slots: B ``engine.state.GaussianState`` (None: no frame seen since the scene started);
    feats: (B, K, D) the refined fine query features, in slot order;
    decoded: per-slot decodings of the last frame (B, K, ...): "scales", "rotations" (moved
        with the ego vehicle at the next refresh), "class_logits", "acc" (accuracy head or None);
    density: (B, X, Y, Z) the last frame's splatted occupancy, or None;
    stats: B dicts of the last refresh: kept, fresh, mean_confidence.
    """

    slots: tuple
    feats: torch.Tensor
    decoded: dict
    density: torch.Tensor | None = None
    stats: tuple = ()

    def detach(self) -> "StreamState":
        return StreamState(self.slots, self.feats.detach(),
                           {k: (v.detach() if v is not None else None) for k, v in self.decoded.items()},
                           None if self.density is None else self.density.detach(), self.stats)

    def reset(self, mask: torch.Tensor) -> "StreamState":
        """Drop the slots of the sequences where ``mask`` (B,) is True (they start fresh)."""
        keep = mask.detach().cpu().tolist()
        return dataclasses.replace(self, slots=tuple(None if r else s for s, r in zip(self.slots, keep)))


def warp_volume(volume: torch.Tensor, ego_motion: torch.Tensor, grid) -> torch.Tensor:
    """A volume (X, Y, Z) of the previous ego frame, resampled in the current one (trilinear, 0 outside).

    ``ego_motion`` (4, 4) maps previous to current ego; each current voxel centre x reads
    the previous volume at T^-1 x.
    """
    inv = torch.linalg.inv(ego_motion.double()).to(device=volume.device)
    centres = grid.centers(torch.float64, volume.device)  # (X, Y, Z, 3)
    prev = centres @ inv[:3, :3].T + inv[:3, 3]
    lo = torch.tensor(grid.origin, dtype=torch.float64, device=volume.device)
    hi = torch.tensor(grid.upper, dtype=torch.float64, device=volume.device)
    n = 2.0 * (prev - lo) / (hi - lo) - 1.0            # [-1, 1] over the grid's extent, (X, Y, Z, 3)
    sample_at = n.flip(-1).to(volume.dtype)[None]        # grid_sample wants (w, h, d) = (z, y, x)
    out = F.grid_sample(volume[None, None], sample_at, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[0, 0]


def survivor_region(region, margin, grid):
    """The survivors' box of ``model.encoder.streaming`` (checked by :mod:`..config_rules`): ``region``
    as six floats [x0, y0, z0, x1, y1, z1] metres or, where it is None, the grid grown by ``margin``
    = [xy, z] metres (:func:`engine.state.pruning_region`, a float64 (2, 3) [lo, hi] tensor; the
    paper's V_p for 1 m, 1 m)."""
    if region is None:
        return pruning_region(grid, float(margin[0]), float(margin[1]))
    return [float(v) for v in region]


@dataclasses.dataclass
class StreamingAux:
    """What the streaming encoder's own losses read of one frame (B samples, K fine slots).

    fine: the fine stream's decoded :class:`Gaussians` (B, K, ...), in slot order;
    fresh: (B, K) bool, the slots sampled fresh this frame (the others were carried);
    cameras: B ``engine.Cameras`` of this frame;
    prev: per sample, the carried slots' last decodings moved into this frame (``opacities``,
        ``means``, ``scales``, ``class_logits``, ``rotations``, each (S_b, ...)), or None where
        nothing was carried (the consistency loss compares them with this frame's);
    acc_logits: (B, K) the accuracy head's logits (policy ``multinomial_acc``), or None;
    fov: (B, K) bool, whether a camera saw each slot's decoded centre this frame.
    """

    fine: Gaussians
    fresh: torch.Tensor
    cameras: list
    prev: list
    acc_logits: torch.Tensor | None
    fov: torch.Tensor


class StreamingGaussianEncoder(PerFrameGaussianEncoder):
    """SGE: the per-frame encoder's modules plus a persistent fine stream (see the module docstring).

    Config (``model.encoder``): everything of the per-frame encoder, ``fine.num_queries`` = K,
    and ``streaming``: num_new (M), emc (none | geometric | feature_aware), policy, the
    confidence constants, thresholds, region / region_margin, beta and the state backend.
    """

    def __init__(self, cfg: dict, coarse_ch: int, fine_ch: int, num_classes: int, embed_dim: int, grid,
                 dynamic_classes=()):
        super().__init__(cfg, coarse_ch, fine_ch, num_classes, embed_dim, grid)
        s = cfg["streaming"]   # checked by config_rules; the state constants by StateConfig
        k, m = int(cfg["fine"]["num_queries"]), int(s["num_new"])
        try:
            self.state_cfg = StateConfig(num_slots=k, num_new=m, lam=float(s["lam"]), lam_dist=float(s["lam_dist"]),
                                         lam_dyn=float(s["lam_dyn"]), tau_rho=float(s["tau_rho"]),
                                         tau_alpha=float(s["tau_alpha"]), policy=s["policy"], beta=float(s["beta"]))
        except ValueError as e:
            raise ValueError(f"model.encoder.streaming: {e}") from None
        self.grid, self.emc_mode, self.backend = grid, s["emc"], s["state_backend"]
        self.region = survivor_region(s["region"], s["region_margin"], grid)
        self.dynamic = tuple(int(c) for c in dynamic_classes)
        self.emc = FeatureAwareEMC(cfg["dim"]) if self.emc_mode == "feature_aware" else None
        self.acc_head = nn.Linear(cfg["dim"], 1) if s["policy"] == "multinomial_acc" else None
        # built only when enabled, so checkpoints without it load strictly
        self.carry_norm = nn.LayerNorm(cfg["dim"]) if s.get("carry_norm") else None

    # ------------------------------------------------------------ one frame
    def _carry(self, b: int, prev: GaussianState, state: StreamState, frame: FrameInputs, prio, gen):
        """Refresh sample b's slots: (new slots, Refresh, carried features (S, D), CL targets)."""
        motion = frame.ego_motion[b] if self.emc_mode != "none" else identity_motion(frame.ego_motion)
        density = None
        if self.state_cfg.beta != 0 and state.density is not None:
            density = warp_volume(state.density[b], motion, self.grid).to(prio.dtype)
        score = state.decoded["acc"][b] if self.acc_head is not None else None
        st, info = prev.refresh(motion, prio, gen, density=density, score=score, region=self.region,
                                backend=self.backend)
        keep = info.keep_idx
        carried = state.feats[b][keep]
        if self.emc is not None:
            carried = self.emc(carried, info.displacement[keep], motion)
        if self.carry_norm is not None:
            carried = self.carry_norm(carried)
        prev_dec = {"opacities": prev.opacities[keep], "means": st.ref_positions[: keep.shape[0]],
                    "scales": state.decoded["scales"][b][keep], "class_logits": state.decoded["class_logits"][b][keep],
                    "rotations": propagate_rotations(state.decoded["rotations"][b][keep], motion)}
        return st, info, carried, prev_dec

    def forward(self, frame: FrameInputs, state: StreamState | None = None) -> EncoderOutput:
        # fresh queries' features and priority: a stride-1 source (config_rules), so its voxels are the grid's
        vol = self.fine_volume(frame)
        b_n, dev = vol.shape[0], vol.device
        gen = self._generator(dev)
        c_feat, c01 = self.coarse(frame.levels[-1], gen)
        prio = thin_priority(feature_priority(vol))
        slots, feats, coords, fresh_masks, prevs, kept = [], [], [], [], [], []
        for b in range(b_n):
            prev = None
            if state is not None and not bool(frame.is_first[b]):
                prev = state.slots[b]
            if prev is None:
                st, info = GaussianState.fresh(prio[b], self.grid, gen, self.state_cfg, backend=self.backend)
                carried, prev_dec = vol.new_zeros(0, c_feat.shape[-1]), None
            else:
                st, info, carried, prev_dec = self._carry(b, prev, state, frame, prio[b], gen)
            fresh = self.fine.mlp(gather_voxels(vol[b], self.grid.unflat_index(info.new_voxels)))
            feats.append(torch.cat([carried.to(fresh.dtype), fresh]))
            coords.append(normalise_points(st.ref_positions.to(vol.dtype), self.grid).clamp(0.0, 1.0))
            mask = torch.zeros(st.config.num_slots, dtype=torch.bool, device=dev)
            mask[carried.shape[0]:] = True
            fresh_masks.append(mask)
            kept.append(carried.shape[0])
            slots.append(st)
            prevs.append(prev_dec)
        f_feat, f01 = torch.stack(feats), torch.stack(coords)
        c_feat, f_feat = self.transformer(c_feat, f_feat, c01, f01, frame.image)
        fine = self.fine_head(f_feat, f01)
        gaussians, query_feats, keypoints = self.decode(c_feat, c01, f_feat, fine)
        acc_logits = self.acc_head(f_feat)[..., 0] if self.acc_head is not None else None

        classes = fine.class_logits.detach().argmax(-1)
        decoded_slots, stats = [], []
        for b, st in enumerate(slots):
            st = st.with_decoded(fine.means[b].detach().to(st.dtype), fine.opacities[b].detach().to(st.dtype),
                                 classes[b], frame.cameras[b], dynamic_classes=self.dynamic, backend=self.backend)
            decoded_slots.append(st)
            stats.append({"kept": kept[b], "fresh": len(st) - kept[b], "mean_confidence": float(st.rho.mean())})
        decoded = {"scales": fine.scales.detach(), "rotations": fine.rotations.detach(),
                   "class_logits": fine.class_logits.detach(),
                   "acc": torch.sigmoid(acc_logits).detach() if acc_logits is not None else None}
        new_state = StreamState(tuple(decoded_slots), f_feat, decoded, None if state is None else state.density,
                                tuple(stats))
        aux = StreamingAux(fine, torch.stack(fresh_masks), frame.cameras, prevs, acc_logits,
                           torch.stack([st.fov for st in decoded_slots]))
        return EncoderOutput(gaussians, query_feats, new_state, aux, keypoints)

    carries_state = True

    @property
    def needs_occupancy(self) -> bool:
        return self.state_cfg.beta != 0

    def observe(self, state: StreamState, occupancy: torch.Tensor) -> StreamState:
        """Keep this frame's splatted occupancy (B, X, Y, Z) for density-aware sampling (beta != 0)."""
        if state is None or self.state_cfg.beta == 0:
            return state
        return dataclasses.replace(state, density=occupancy.detach().float())

    # --------------------------------------------------------------- losses
    def losses(self, aux: StreamingAux, batch: dict, weights: dict, targets: dict | None = None) -> dict:
        """DS, FoV, CL and accuracy losses (unweighted, mean over samples) for the non-zero weights."""
        fine, out = aux.fine, {}
        b_n = fine.means.shape[0]
        f32 = {k: getattr(fine, k).float() for k in ("means", "scales", "rotations", "opacities")}
        if weights.get("depth_splat", 0):
            if "lidar_depth" not in batch:
                raise KeyError("model.loss.depth_splat_weight > 0 needs LiDAR depth maps: the batch has no "
                               "'lidar_depth' (build the dataset with lidar_depth=True, or set the weight to 0)")
            out["depth_splat"] = sum(
                depth_splatting_loss(f32["means"][b], f32["scales"][b], f32["rotations"][b], f32["opacities"][b],
                                     aux.cameras[b], batch["lidar_depth"][b], backend=self.backend)
                for b in range(b_n)) / b_n
        if weights.get("fov", 0):
            # with_decoded saw this frame's decoded centres with this frame's cameras
            out["fov"] = sum(fov_loss(f32["opacities"][b], aux.fov[b], aux.fresh[b]) for b in range(b_n)) / b_n
        if weights.get("consistency", 0):
            terms = []
            for b, prev in enumerate(aux.prev):
                if prev is not None:
                    s = prev["opacities"].shape[0]
                    cur = {"opacities": f32["opacities"][b][:s], "means": f32["means"][b][:s],
                           "scales": f32["scales"][b][:s], "rotations": f32["rotations"][b][:s],
                           "class_logits": fine.class_logits[b][:s].float()}
                    terms.append(consistency_loss(cur, {k: v.float() for k, v in prev.items()}))
            out["consistency"] = sum(terms) / len(terms) if terms else f32["opacities"].sum() * 0.0
        if weights.get("accuracy", 0) and aux.acc_logits is not None:
            if targets is None:
                raise ValueError("the accuracy loss needs targets (sem_index, valid, free_index)")
            classes = fine.class_logits.detach().argmax(-1)
            terms = []
            for b in range(b_n):
                valid = None if targets["valid"] is None else targets["valid"][b]
                t, w = accuracy_target(f32["means"][b], classes[b], targets["sem_index"][b], self.grid, valid,
                                       targets["free_index"])
                bce = F.binary_cross_entropy_with_logits(aux.acc_logits[b].float(), t, reduction="none")
                terms.append((bce * w).sum() / w.sum().clamp_min(1.0))
            out["accuracy"] = sum(terms) / b_n
        return out


__all__ = ["StreamingGaussianEncoder", "StreamState", "StreamingAux", "warp_volume"]
