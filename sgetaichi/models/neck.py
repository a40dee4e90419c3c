"""FPN neck: fuse the stride-16 and stride-32 backbone maps into one stride-16 map."""
from __future__ import annotations

import torch.nn.functional as F
from torch import nn


class FPNNeck(nn.Module):
    """``forward([C4 (M, c4, h, w), C5 (M, c5, h/2, w/2)]) -> (M, channels, h, w)`` at stride 16."""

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
