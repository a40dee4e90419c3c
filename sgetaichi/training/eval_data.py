"""The evaluation dataset of a config: the val split as frames in scene order, its grid checked."""
from __future__ import annotations

from sgetaichi import config as config_mod
from .grid_check import grid_checked


def build_eval_dataset(cfg: dict, components):
    """The ``data.val`` split of ``cfg`` as single frames (``clip_len=None``) for streaming evaluation.

    Raises ConfigError (see :mod:`.grid_check`) when the dataset's voxel grid is not
    the one of ``cfg["model"]``, before any model is built.
    """
    kwargs = config_mod.data_kwargs(cfg, "val")
    if "clip_len" in config_mod.data_schema(components.build_dataset):
        kwargs["clip_len"] = None
    return grid_checked(components.build_dataset, cfg["model"])(**kwargs)
