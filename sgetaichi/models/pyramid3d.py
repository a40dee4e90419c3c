"""3D residual pyramid over the lifted volume, and a UNet decoder back to full resolution."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class StridedConv3d(nn.Conv3d):
    """``nn.Conv3d`` that leaves CPU bf16 autocast in the one case oneDNN gets wrong.

    PyTorch issue 169688 (fix proposed in PR 188426, open): on CPUs with AVX512-bf16 or
    AMX, bf16 conv3d runs a oneDNN primitive whose result is wrong when the innermost
    output size is 1 and its stride is above 1 (errors larger than the output itself).
    Such a convolution runs in float32 here; every other one is left to autocast. Only
    thin grids meet the case (e.g. Z = 2 at stride 2, as in the model tests' tiny grid).
    """

    def _degenerate_under_cpu_bf16(self, x: torch.Tensor) -> bool:
        if x.device.type != "cpu" or self.stride[-1] <= 1 or not torch.is_autocast_enabled("cpu"):
            return False
        if torch.get_autocast_dtype("cpu") != torch.bfloat16:
            return False
        k, s, p, d = self.kernel_size[-1], self.stride[-1], self.padding[-1], self.dilation[-1]
        return (x.shape[-1] + 2 * p - d * (k - 1) - 1) // s + 1 == 1

    def forward(self, x):
        if self._degenerate_under_cpu_bf16(x):
            with torch.autocast("cpu", enabled=False):
                return super().forward(x.float())
        return super().forward(x)


def conv_bn_relu3d(in_ch, out_ch, kernel=3, stride=1):
    return nn.Sequential(StridedConv3d(in_ch, out_ch, kernel, stride, kernel // 2, bias=False),
                         nn.BatchNorm3d(out_ch), nn.ReLU(inplace=True))


class ResBlock3d(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = conv_bn_relu3d(in_ch, out_ch, 3, stride)
        self.conv2 = nn.Sequential(nn.Conv3d(out_ch, out_ch, 3, 1, 1, bias=False), nn.BatchNorm3d(out_ch))
        self.skip = None
        if stride != 1 or in_ch != out_ch:
            self.skip = nn.Sequential(StridedConv3d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm3d(out_ch))

    def forward(self, x):
        idt = x if self.skip is None else self.skip(x)
        return F.relu(self.conv2(self.conv1(x)) + idt)


class Pyramid3D(nn.Module):
    """Residual stages then a UNet decoder.

    ``forward(volume (B, C_in, X, Y, Z)) -> (levels, full)``: ``levels`` is the list of
    stage outputs, finest first (stage i at stride prod(strides[:i+1])), and ``full`` is
    the (B, out_channels, X, Y, Z) decoded volume.
    """

    def __init__(self, in_ch: int, cfg: dict):
        super().__init__()
        blocks, chans, strides = cfg["blocks"], cfg["channels"], cfg["strides"]
        if not (len(blocks) == len(chans) == len(strides)):
            raise ValueError("model.pyramid: blocks, channels and strides must have the same length")
        self.stages = nn.ModuleList()
        c = in_ch
        for n, ch, s in zip(blocks, chans, strides):
            layers = [ResBlock3d(c, ch, s)] + [ResBlock3d(ch, ch) for _ in range(n - 1)]
            self.stages.append(nn.Sequential(*layers))
            c = ch
        # decoder: from the coarsest, upsample and merge with each finer stage
        self.up = nn.ModuleList()
        for i in range(len(chans) - 1, 0, -1):
            self.up.append(conv_bn_relu3d(chans[i] + chans[i - 1], chans[i - 1]))
        self.out = nn.Sequential(nn.Conv3d(chans[0], cfg["out_channels"], 1, bias=False),
                                 nn.BatchNorm3d(cfg["out_channels"]), nn.ReLU(inplace=True))
        self.first_stride = strides[0]
        self.channels = list(chans)

    def forward(self, x):
        full_size = x.shape[-3:]
        levels = []
        for st in self.stages:
            x = st(x)
            levels.append(x)
        y = levels[-1]
        for up, skip in zip(self.up, reversed(levels[:-1])):
            y = F.interpolate(y, size=skip.shape[-3:], mode="trilinear", align_corners=False)
            y = up(torch.cat([y, skip], dim=1))
        if tuple(y.shape[-3:]) != tuple(full_size):
            y = F.interpolate(y, size=full_size, mode="trilinear", align_corners=False)
        return levels, self.out(y)
