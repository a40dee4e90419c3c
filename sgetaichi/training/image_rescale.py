"""Train-time image rescale: every camera's image resized by one random factor per sample (LaGS' ``resize_lim``).

A sample (a frame, or a whole clip) draws one factor s uniform in [lo, hi]; each of
its cameras' *stored* images is resized by s and then cropped / zero-padded to
``data.image_size`` as at test time (centred horizontally, bottom-aligned,
:func:`sgetaichi.data.transforms.plan_resize_crop`). The intrinsics are scaled and
shifted with the pixels, and the LiDAR depth maps are projected with those new
intrinsics (and left empty over the padding), so every 3D point keeps landing on
the pixel that shows it and the depth losses stay consistent with the images.
Nothing in 3D changes: voxel labels, poses and ``cam_to_ego`` are untouched, so the
3D augmentation (:mod:`.augment`) composes with it.

Factors are of the stored size, as BEVDet-style ``resize_lim``: on nuScenes' 1600x900
images the test-time resize to 800x320 is s = 0.5 (then the bottom 320 rows), and LaGS
trains with s in [0.47, 0.625]. One factor for a whole clip keeps the camera model
fixed within it (SGE's carried state and the tracked queries see one rig).

The draw of item ``i`` in ``epoch`` depends only on (seed, epoch, i), so a resumed run
and worker processes reproduce it.
"""
from __future__ import annotations

import torch
from torch.utils.data import Dataset

from sgetaichi import seeding


class ImageRescale(Dataset):
    """Wraps a dataset whose ``load(index, image_scale=s)`` applies the rescale (sgetaichi.data's
    ``FrameDataset`` and ``ClipDataset``).

    Args:
        dataset: the frame or clip dataset.
        lo, hi: the factor range, 0 < lo <= hi (factors of the stored image size).
        seed: base seed of the draws.
        key: the config key, for error messages.
    """

    def __init__(self, dataset, lo: float, hi: float, seed: int = 0, key: str = "image_rescale"):
        lo, hi = float(lo), float(hi)
        if not 0.0 < lo <= hi:
            raise ValueError(f"{key} must be [lo, hi] with 0 < lo <= hi, got [{lo:g}, {hi:g}]")
        if not callable(getattr(dataset, "load", None)):
            raise ValueError(f"{key} needs a dataset with load(index, image_scale=...) (sgetaichi.data's "
                             f"FrameDataset / ClipDataset); {type(dataset).__name__} has none")
        self.dataset, self.lo, self.hi, self.seed, self.epoch = dataset, lo, hi, int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if callable(getattr(self.dataset, "set_epoch", None)):
            self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def draw(self, index: int) -> float:
        """The factor of item ``index`` in the current epoch."""
        # a stream apart from SceneAugment's (another multiplier), so the two draws are independent
        g = seeding.generator(seeding.stream_seed(self.seed, self.epoch, 6007), int(index) + 17, 1_000_033)
        u = float(torch.rand(1, generator=g, dtype=torch.float64))
        return self.lo + (self.hi - self.lo) * u

    def __getitem__(self, index: int) -> dict:
        return self.dataset.load(index, image_scale=self.draw(index))

    def __getattr__(self, name):
        # Forward dataset attributes (class_table, grid, scene lists, ...) to the wrapped set.
        if name == "dataset":
            raise AttributeError(name)
        return getattr(self.dataset, name)
