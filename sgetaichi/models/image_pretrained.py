"""Loading a pre-trained image part (backbone, neck, depth / context head, 2D class head) from a file.

The image part is what ``tools/pretrain_image.py`` trains on the images alone (depth against
LiDAR, 2D classes against LiDAR-projected voxel labels) before the 3D stages exist. The file
is a flat state dict whose keys are the model's own (``backbone.*``, ``neck.*``,
``lifting.head.*``, ``image_sem_head.*``), loaded by ``model.image_pretrained: PATH``.
"""
from __future__ import annotations

import os

import torch

from .backbones.checkpoint import read_state_file

IMAGE_PARTS = ("backbone.", "neck.", "lifting.head.", "image_sem_head.")
#: what ``model.freeze_image`` keeps fixed: the image part less the context projection, which the
#: pre-training never trains (its targets are depth and 2D classes), so it stays learnable
FROZEN_IMAGE_PARTS = ("backbone.", "neck.", "lifting.head.trunk.", "lifting.head.depth_blocks.",
                      "lifting.head.depth.", "image_sem_head.")


def image_part_state(model) -> dict:
    """``{name: tensor}`` of ``model``'s image-part parameters and buffers (CPU copies)."""
    return {k: v.detach().cpu().clone() for k, v in model.state_dict().items() if k.startswith(IMAGE_PARTS)}


def freeze_image_part(model) -> list[str]:
    """Stop training ``FROZEN_IMAGE_PARTS`` of ``model``; returns the frozen parameter names.

    Their BatchNorm layers must also stay in eval mode: ``frozen_image_modules`` lists them for
    ``model.train()``.
    """
    names = []
    for name, p in model.named_parameters():
        if name.startswith(FROZEN_IMAGE_PARTS):
            p.requires_grad_(False)
            names.append(name)
    return names


def frozen_image_modules(model) -> list:
    """The BatchNorm modules inside ``FROZEN_IMAGE_PARTS`` (kept in eval mode while training)."""
    return [m for name, m in model.named_modules()
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and f"{name}.".startswith(FROZEN_IMAGE_PARTS)]


def load_image_part(model, path) -> list[str]:
    """Load the image part saved at ``path`` into ``model``; returns the loaded names.

    Every image-part key of the model must be in the file with its shape, and every key of
    the file must be an image-part key of the model (BatchNorm batch counters excepted).

    Raises:
        FileNotFoundError / ValueError naming ``path`` and the keys at fault.
    """
    path = os.fspath(path)
    state = read_state_file(path, "model.image_pretrained")
    if not all(hasattr(v, "shape") for v in state.values()):
        raise ValueError(f"model.image_pretrained: {path} is not a flat state dict of tensors")
    own = {k: v for k, v in model.state_dict().items() if k.startswith(IMAGE_PARTS)}
    counter = "num_batches_tracked"
    missing = sorted(k for k in own if k not in state and not k.endswith(counter))
    unexpected = sorted(k for k in state if k not in own)
    wrong = sorted(f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                   for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape))
    if missing or unexpected or wrong:
        parts = [f"{len(x)} {what} {x[:8]}{' ...' if len(x) > 8 else ''}"
                 for what, x in (("missing keys", missing), ("unexpected keys", unexpected),
                                 ("shape mismatches", wrong)) if x]
        raise ValueError(f"model.image_pretrained: {path} does not fit this model's image part "
                         f"(backbone / neck / lifting.head / image_sem_head): " + "; ".join(parts))
    model.load_state_dict({k: state[k] for k in own if k in state}, strict=False)
    return sorted(k for k in own if k in state)
