"""The shipped checkpoints load and score exactly as when they were shipped.

A small slice of the tiny world (one val scene of 3 frames, generated from its seed)
is scored with ``checkpoints/cpu_tiny.pth`` and ``checkpoints/cpu_tiny_sge.pth``. The
figures were measured when they were shipped; they must not move: a change that breaks inference, a
checkpoint's layout, the per-frame encoder's behaviour or SGE's streaming state step
(the slice streams 3 frames with the state carried) fails here.
"""
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

# measured when shipped (per-frame: the recipe on the 384x168 tiny world, seed 2; SGE: its
# 950 + 140-iteration schedule on that world, seed 1), and again when the CPU configs took their
# classes from the voxel head (model.panoptic.semantics: voxel_head; the weights are unchanged):
#   tools/test.py configs/<name>.yaml checkpoints/<name>.pth data.root=SLICE, with torch on one
#   thread as tests/models/conftest.py sets it (SGE's score moves in the 4th digit on 2 threads:
#   sums whose last bits depend on the thread count feed its sampling and pruning).
# SGE re-measured (weights unchanged) when the state's eligibility went back to the paper's OR rule
# (rho >= tau_rho or alpha >= tau_alpha; docs/engine_state.md): under the AND rule it scored
# mIoU 0.29982780797054376, IoU 0.8374376039933444, STQ 0.04768476551827291, AQ 0.007583809113383037,
# mIoU_things 0.03352391401700325 here
PINNED = {"cpu_tiny": {"mIoU": 0.2920458219065292, "IoU": 0.7803797790561523, "STQ": 0.0550582553235217,
                       "AQ": 0.010379917300239018, "mIoU_things": 0.03403336264514438},
          "cpu_tiny_sge": {"mIoU": 0.3006596626098211, "IoU": 0.8418910631655238, "STQ": 0.04832973433639714,
                           "AQ": 0.007768794791930385, "mIoU_things": 0.035347911524681745}}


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
    from sgetaichi.training.weights import for_checkpoint

    model = comp.build_model(for_checkpoint(cfg["model"]), table)
    model.load_state_dict(load_checkpoint(REPO / "checkpoints" / checkpoint)["model"])
    return evaluate_config(cfg, model, comp, dist_mod.DistContext(), table)


@pytest.mark.parametrize("name", sorted(PINNED))
def test_shipped_checkpoint_scores_as_shipped(slice_root, name):
    got = _score(f"{name}.yaml", f"{name}.pth", slice_root)
    for k, v in PINNED[name].items():
        assert got[k] == pytest.approx(v, abs=1e-9), k
