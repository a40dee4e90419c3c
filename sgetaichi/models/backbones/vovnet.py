"""VoVNetV2 (OSA modules with identity mapping and effective squeeze-excitation).

Module names follow the public VoVNet-detectron2 / DD3D checkpoints, e.g.
``stem.stem_1/conv.weight``, ``stage2.OSA2_1.layers.0.OSA2_1_0/conv.weight``,
``stage4.OSA4_3.concat.OSA4_3_concat/norm.running_var``,
``stage5.OSA5_1.ese.fc.weight``; ``load_pretrained`` finds them under the
``backbone.bottom_up.`` (DD3D) or ``img_backbone.`` (mmdetection3d) prefix those files carry.
"""
from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from .checkpoint import load_backbone_state

# name: (stem channels, stage conv channels, stage out channels, layers per block, blocks per stage)
SPECS = {
    "V-99-eSE": ((64, 64, 128), (128, 160, 192, 224), (256, 512, 768, 1024), 5, (1, 3, 9, 3)),
    "V-39-eSE": ((64, 64, 128), (128, 160, 192, 224), (256, 512, 768, 1024), 5, (1, 1, 2, 2)),
}


def _conv_bn_relu(in_ch, out_ch, name, postfix, stride=1, kernel=3):
    return [
        (f"{name}_{postfix}/conv", nn.Conv2d(in_ch, out_ch, kernel, stride, kernel // 2, bias=False)),
        (f"{name}_{postfix}/norm", nn.BatchNorm2d(out_ch)),
        (f"{name}_{postfix}/relu", nn.ReLU(inplace=True)),
    ]


class EffectiveSE(nn.Module):
    """Channel attention with one FC (as 1x1 conv) and a hard sigmoid."""

    def __init__(self, ch: int):
        super().__init__()
        self.fc = nn.Conv2d(ch, ch, 1)

    def forward(self, x):
        w = self.fc(F.adaptive_avg_pool2d(x, 1))
        return x * F.hardsigmoid(w)


class OSAModule(nn.Module):
    """One-shot aggregation: a chain of 3x3 convs, all outputs concatenated, 1x1 conv, eSE."""

    def __init__(self, in_ch, stage_ch, concat_ch, n_layers, name, identity=False):
        super().__init__()
        self.identity = identity
        self.layers = nn.ModuleList()
        c = in_ch
        for i in range(n_layers):
            self.layers.append(nn.Sequential(OrderedDict(_conv_bn_relu(c, stage_ch, name, i))))
            c = stage_ch
        self.concat = nn.Sequential(OrderedDict(_conv_bn_relu(in_ch + n_layers * stage_ch, concat_ch, name, "concat", kernel=1)))
        self.ese = EffectiveSE(concat_ch)

    def forward(self, x):
        outs = [x]
        y = x
        for layer in self.layers:
            y = layer(y)
            outs.append(y)
        y = self.ese(self.concat(torch.cat(outs, dim=1)))
        return y + x if self.identity else y


class VoVNet(nn.Module):
    """VoVNetV2 trunk; ``forward(images (M, 3, H, W)) -> [stage4 (stride 16), stage5 (stride 32)]``."""

    def __init__(self, spec: str = "V-99-eSE"):
        super().__init__()
        if spec not in SPECS:
            raise ValueError(f"unknown VoVNet spec {spec!r}; known: {sorted(SPECS)}")
        stem_ch, conv_ch, out_ch, n_layers, n_blocks = SPECS[spec]
        stem = (_conv_bn_relu(3, stem_ch[0], "stem", "1", 2) + _conv_bn_relu(stem_ch[0], stem_ch[1], "stem", "2", 1)
                + _conv_bn_relu(stem_ch[1], stem_ch[2], "stem", "3", 2))
        self.stem = nn.Sequential(OrderedDict(stem))
        in_ch = stem_ch[2]
        for i in range(4):
            s = i + 2
            stage = nn.Sequential()
            if s != 2:
                stage.add_module("Pooling", nn.MaxPool2d(3, 2, ceil_mode=True))
            for b in range(n_blocks[i]):
                name = f"OSA{s}_{b + 1}"
                stage.add_module(name, OSAModule(in_ch if b == 0 else out_ch[i], conv_ch[i], out_ch[i], n_layers, name,
                                                 identity=b > 0))
            setattr(self, f"stage{s}", stage)
            in_ch = out_ch[i]
        self.out_channels = [out_ch[1], out_ch[2], out_ch[3]]
        self.strides = [8, 16, 32]

    def forward(self, x):
        """(M, 3, H, W) -> [C3 (stride 8), C4 (stride 16), C5 (stride 32)]."""
        c3 = self.stage3(self.stage2(self.stem(x)))
        c4 = self.stage4(c3)
        return [c3, c4, self.stage5(c4)]

    def load_pretrained(self, path) -> list[str]:
        """Load VoVNet weights: the DD3D / detectron2 layout (``{"model": {"backbone.bottom_up.stem...``,
        FrozenBN without batch counters) or the mmdetection3d remap of it used by FCOS3D / PETR-family
        configs (``img_backbone.stem...``). Returns the keys it did not set (BatchNorm batch counters);
        raises ``ValueError`` listing missing / unexpected keys otherwise."""
        return load_backbone_state(self, path, "VoVNet")
