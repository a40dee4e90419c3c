"""The shipped checkpoints load and score exactly as when they were shipped.

A small slice of the tiny world (one val scene of 3 frames, generated from its seed)
is scored with ``checkpoints/cpu_tiny.pth`` and ``checkpoints/cpu_tiny_sge.pth``. The
per-frame figures were measured with the code that trained it (commit 0cd80e4), the
SGE ones when it was shipped; they must not move: a change that breaks inference, a
checkpoint's layout, the per-frame encoder's behaviour or SGE's streaming state step
(the slice streams 3 frames with the state carried) fails here.
"""
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[2]

# measured at commit 0cd80e4: tools/test.py configs/cpu_tiny.yaml checkpoints/cpu_tiny.pth data.root=SLICE
PINNED = {"cpu_tiny": {"mIoU": 0.219343977854986, "IoU": 0.7958568738229755, "STQ": 0.018687702054566005,
                       "AQ": 0.0015921577218368662, "mIoU_things": 0.005664488017429194},
          # measured when shipped: tools/test.py configs/cpu_tiny_sge.yaml checkpoints/cpu_tiny_sge.pth data.root=SLICE
          "cpu_tiny_sge": {"mIoU": 0.15662512646272228, "IoU": 0.8826555313483418, "STQ": 0.02522715739025548,
                           "AQ": 0.004063265482145938, "mIoU_things": 0.0}}


@pytest.fixture(scope="module")
def slice_root(tmp_path_factory):
    from sgetaichi.data.formats import NuScenesWriter
    from sgetaichi.data.synthetic import generate, get_preset

    root = tmp_path_factory.mktemp("tiny_slice") / "data"
    writer = NuScenesWriter(str(root), "v1.0-trainval", 92)   # make_synthetic.py's defaults
    for split, scene in generate(get_preset("tiny", dataset="nuscenes", num_train=0, num_val=1, frames=3), 0):
        writer.add_scene(scene, split)
    writer.close()
    return root


def _score(config: str, checkpoint: str, root) -> dict:
    from sgetaichi import config as config_mod
    from sgetaichi.training import Components
    from sgetaichi.training import distributed as dist_mod
    from sgetaichi.training.checkpoint import load_checkpoint
    from sgetaichi.training.components import class_table_for
    from sgetaichi.training.evaluate import evaluate_config

    comp = Components.default()
    cfg = config_mod.load_config(REPO / "configs" / config, [f"data.root={root}"], comp.model_defaults,
                                 comp.build_dataset)
    table = class_table_for(comp.build_dataset(**{**config_mod.data_kwargs(cfg, "val"), "clip_len": None}),
                            cfg["data"])
    model = comp.build_model(cfg["model"], table)
    model.load_state_dict(load_checkpoint(REPO / "checkpoints" / checkpoint)["model"])
    return evaluate_config(cfg, model, comp, dist_mod.DistContext(), table)


@pytest.mark.parametrize("name", sorted(PINNED))
def test_shipped_checkpoint_scores_as_shipped(slice_root, name):
    got = _score(f"{name}.yaml", f"{name}.pth", slice_root)
    for k, v in PINNED[name].items():
        assert got[k] == pytest.approx(v, abs=1e-9), k
