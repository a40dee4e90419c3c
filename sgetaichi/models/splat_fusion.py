"""Splat the decoded Gaussians into the voxel grid and fuse the result (with the UNet volume, or alone)."""
from __future__ import annotations

import torch
from torch import nn

import engine

from .gaussian_head import Gaussians
from .pyramid3d import conv_bn_relu3d


def splat_gaussians(g: Gaussians, grid, cfg: dict):
    """Splat embeddings and class probabilities of B batches of Gaussians (one engine call per sample).

    Returns ``(embed (B, E, X, Y, Z), class_probs (B, C-1, X, Y, Z), occupancy (B, X, Y, Z))``;
    in probabilistic mode the features are already weighted by occupancy, so
    ``class_probs`` holds alpha * p(c) per voxel.
    """
    e = g.embeddings.shape[-1]
    feats, occs = [], []
    # the engine works in float32/float64: leave any autocast region (bf16 training) here
    with torch.autocast(g.means.device.type, enabled=False):
        probs = g.class_logits.float().softmax(dim=-1)
        for b in range(g.means.shape[0]):
            field = engine.GaussianField(g.means[b].float(), g.scales[b].float(), g.rotations[b].float(),
                                         g.opacities[b].float(), torch.cat([g.embeddings[b].float(), probs[b]], dim=-1))
            f, occ = field.splat(grid, cfg["mode"], cfg["scale_multiplier"], cfg["min_radius"], backend=cfg["backend"])
            feats.append(f)
            occs.append(occ)
    f = torch.stack(feats).permute(0, 4, 1, 2, 3)
    return f[:, :e], f[:, e:], torch.stack(occs)


class SplatFusion(nn.Module):
    """``forward(volume (B, C, X, Y, Z) or None, embed (B, E, ...), occupancy (B, ...)) -> (B, out, X, Y, Z)``.

    Concatenation, a 1x1 projection and a residual bottleneck of 3x3x3 convolutions.
    ``vol_ch`` 0 (``model.fusion.volume: false``): the splatted Gaussians alone, the volume
    is not an input (pass None); otherwise the volume sits beside them (LaGS).
    """

    def __init__(self, vol_ch: int, embed_ch: int, out_ch: int, mid_ch: int):
        super().__init__()
        self.vol_ch = int(vol_ch)
        self.proj = nn.Sequential(nn.Conv3d(self.vol_ch + embed_ch + 1, out_ch, 1, bias=False),
                                  nn.BatchNorm3d(out_ch), nn.ReLU(inplace=True))
        self.refine = nn.Sequential(conv_bn_relu3d(out_ch, mid_ch, 1), conv_bn_relu3d(mid_ch, mid_ch, 3),
                                    nn.Conv3d(mid_ch, out_ch, 1))

    @property
    def reads_volume(self) -> bool:
        return self.vol_ch > 0

    def forward(self, volume, embed, occupancy):
        if (volume is not None) != self.reads_volume:
            raise ValueError("SplatFusion built " + ("with" if self.reads_volume else "without") +
                             f" a volume input (model.fusion.volume = {self.reads_volume}) got "
                             + ("none" if volume is None else "one"))
        parts = ([volume] if volume is not None else []) + [embed, occupancy[:, None]]
        x = self.proj(torch.cat(parts, dim=1))
        return x + self.refine(x)
