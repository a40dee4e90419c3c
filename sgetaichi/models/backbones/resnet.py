"""ResNet image backbones with torchvision's state-dict names.

``ResNet.load_pretrained(path)`` reads a local torchvision-style checkpoint
(``conv1.weight``, ``layer1.0.conv1.weight``, ``layer4.2.bn3.running_var`` ...);
the classifier (``fc.*``) is ignored. Outputs are the stride-16 and stride-32
feature maps (C4, C5) that the FPN neck consumes.
"""
from __future__ import annotations

from torch import nn

from .checkpoint import load_backbone_state


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_ch: int, ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, ch, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(ch)
        self.conv2 = nn.Conv2d(ch, ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or in_ch != ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, ch, 1, stride, bias=False), nn.BatchNorm2d(ch))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(y)) + idt)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, in_ch: int, ch: int, stride: int = 1):
        super().__init__()
        out = ch * self.expansion
        self.conv1 = nn.Conv2d(in_ch, ch, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(ch)
        # torchvision (v1.5) puts the stride on the 3x3 conv
        self.conv2 = nn.Conv2d(ch, ch, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(ch)
        self.conv3 = nn.Conv2d(ch, out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or in_ch != out:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out, 1, stride, bias=False), nn.BatchNorm2d(out))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        return self.relu(self.bn3(self.conv3(y)) + idt)


class ResNet(nn.Module):
    """ResNet trunk: stem (stride 4) and four stages (strides 4, 8, 16, 32).

    Args:
        block: ``BasicBlock`` or ``Bottleneck``.
        layers: blocks per stage, e.g. (3, 4, 6, 3) for ResNet-50.
        widths: base width per stage, e.g. (64, 128, 256, 512).
        stem_width: channels of the stem conv.

    ``forward(images (M, 3, H, W)) -> [C3 (M, c3, H/8, W/8), C4 (M, c4, H/16, W/16), C5 (M, c5, H/32, W/32)]``
    (``strides`` = [8, 16, 32]; the neck takes the maps from its own stride down).
    """

    def __init__(self, block, layers, widths=(64, 128, 256, 512), stem_width: int = 64):
        super().__init__()
        self.conv1 = nn.Conv2d(3, stem_width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem_width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_ch = stem_width
        for i, (n, w) in enumerate(zip(layers, widths)):
            blocks = []
            for j in range(n):
                blocks.append(block(in_ch, w, (1 if i == 0 else 2) if j == 0 else 1))
                in_ch = w * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
        self.out_channels = [widths[1] * block.expansion, widths[2] * block.expansion, widths[3] * block.expansion]
        self.strides = [8, 16, 32]

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        c3 = self.layer2(self.layer1(x))
        c4 = self.layer3(c3)
        c5 = self.layer4(c4)
        return [c3, c4, c5]

    def load_pretrained(self, path) -> list[str]:
        """Load a torchvision-named checkpoint from ``path`` (plain, or under a detector's
        ``backbone.`` / ``img_backbone.`` prefix); the classifier (``fc.*``) is ignored.
        Returns the keys it did not set (BatchNorm batch counters only); raises
        ``ValueError`` listing missing / unexpected keys otherwise."""
        return load_backbone_state(self, path, "torchvision ResNet", ignore=("fc.",))


def resnet50() -> ResNet:
    return ResNet(Bottleneck, (3, 4, 6, 3))


def resnet_tiny(widths=(16, 32, 64, 128)) -> ResNet:
    """A small BasicBlock ResNet (one block per stage) for CPU configs."""
    return ResNet(BasicBlock, (1, 1, 1, 1), widths=tuple(widths), stem_width=widths[0])
