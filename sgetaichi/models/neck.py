"""FPN neck: fuse the backbone maps from the neck's stride down (8 or 16, to 32) into one map at that stride."""
from __future__ import annotations

import torch.nn.functional as F
from torch import nn


class FPNNeck(nn.Module):
    """``forward([C_s (M, c_s, h, w), ..., C5 (M, c5, h·s/32, w·s/32)]) -> (M, channels, h, w)`` at the
    first map's stride s (16: C4 + C5, as LaGS; 8: C3 + C4 + C5, finer features for small images)."""

    def __init__(self, in_channels, channels: int = 256):
        super().__init__()
        self.lateral = nn.ModuleList([nn.Conv2d(c, channels, 1) for c in in_channels])
        self.output = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1, bias=False),
                                    nn.BatchNorm2d(channels), nn.ReLU(inplace=True))

    def forward(self, feats):
        top = self.lateral[-1](feats[-1])
        for lat, f in zip(reversed(self.lateral[:-1]), reversed(feats[:-1])):
            top = lat(f) + F.interpolate(top, size=f.shape[-2:], mode="bilinear", align_corners=False)
        return self.output(top)
