"""Image backbones chosen by name; each returns [stride-16, stride-32] feature maps."""
from __future__ import annotations

from .resnet import ResNet, resnet50, resnet_tiny
from .vovnet import VoVNet

BACKBONES = ("resnet50", "vovnet99", "resnet_tiny")


def build_backbone(cfg: dict):
    """The backbone named ``cfg["type"]``, with ``cfg["pretrained"]`` (a local path) loaded if given."""
    kind = cfg["type"]
    if kind == "resnet50":
        net = resnet50()
    elif kind == "vovnet99":
        net = VoVNet("V-99-eSE")
    elif kind == "resnet_tiny":
        net = resnet_tiny(cfg["widths"])
    else:
        raise ValueError(f"model.backbone.type must be one of {BACKBONES}, got {kind!r}")
    if cfg.get("pretrained"):
        net.load_pretrained(cfg["pretrained"])
    return net


__all__ = ["build_backbone", "ResNet", "VoVNet", "resnet50", "resnet_tiny", "BACKBONES"]
