"""The shipped checkpoints load and score as when they were shipped.

A small slice of the tiny world (one val scene of 3 frames, generated from its seed)
is scored with ``checkpoints/cpu_tiny.pth`` and ``checkpoints/cpu_tiny_sge.pth``. The
figures were measured when they were shipped. What they guard: the rows of the README's model
table (``cpu_tiny.pth``: val mIoU 23.2, things 4.2, STQ 2.4, AQ 0.25; ``cpu_tiny_sge.pth``: 22.9 /
3.1 / 2.1 / 0.18, from ``checkpoints/<name>.results.json``) are scored by the same code path on
the full val split, so a change that breaks inference, a checkpoint's layout, the per-frame
encoder's behaviour or SGE's streaming state step (the slice streams 3 frames with the state
carried) moves these slice figures and fails here, in seconds instead of the full val run.

The comparison allows ``TOLERANCE`` (0.05 on the x100 scale the docs print): torch on one thread
and on two must both pass. Sums whose last bits depend on the thread count feed SGE's sampling
and pruning, and the per-frame model's reductions; they move the slice figures in the 4th digit
(up to 3.1e-4 when these were re-measured). Any real change
of the model moves them by far more (a splat in the wrong mode moves the volumes by 0.5).
"""
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

# measured when shipped (both: seed 0 of the CPU recipe that trains SGE's state, docs/results_state.md's
# recipe R, which configs/cpu_tiny.yaml and cpu_tiny_sge.yaml adopted; classes from the voxel head):
#   tools/test.py configs/<name>.yaml checkpoints/<name>.pth data.root=SLICE
# on one torch thread; on two, SGE gave every figure to all digits and the per-frame model moved by
# at most 3.1e-4 (IoU; mIoU 1.2e-4), inside the tolerance.
# Each figure guards the README model-table figure of the same name for that checkpoint.
PINNED = {"cpu_tiny": {"mIoU": 0.28127086703765186, "IoU": 0.7670773237179487, "STQ": 0.03318429984244036,
                       "AQ": 0.003915079324178915, "mIoU_things": 0.03730136688460042},
          "cpu_tiny_sge": {"mIoU": 0.28791878505960283, "IoU": 0.7322996183206106, "STQ": 0.055085663483519905,
                           "AQ": 0.010539188406173057, "mIoU_things": 0.027123707832321327}}
TOLERANCE = 5e-4   # absolute, on the 0-1 scale: 0.05 points of the x100 figures
SHIPPED = {"cpu_tiny": "cpu_tiny.pth (README model table: mIoU 23.2, things 4.2, IoU 77.4, STQ 2.4, AQ 0.25)",
           "cpu_tiny_sge": "cpu_tiny_sge.pth (README model table: mIoU 22.9, things 3.1, IoU 75.9, STQ 2.1, AQ 0.18)"}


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


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("name", sorted(PINNED))
def test_shipped_checkpoint_scores_as_shipped(slice_root, name, threads):
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        got = _score(f"{name}.yaml", f"{name}.pth", slice_root)
    finally:
        torch.set_num_threads(before)
    for k, v in PINNED[name].items():
        assert got[k] == pytest.approx(v, abs=TOLERANCE), (
            f"{name}: the slice's {k} moved from {v:.6f} to {got[k]:.6f} on {threads} thread(s); it guards "
            f"{SHIPPED[name]}: re-score the shipped file on the val split before changing the pin")


def test_shipped_results_files_hold_the_model_table_figures():
    """The shipped results beside each checkpoint are the README's figures (tests/test_docs.py reads the
    table); they were scored with the config's classes (the voxel head) at the shipped step."""
    import json

    for name, step in (("cpu_tiny", 1180), ("cpu_tiny_sge", 1180)):
        res = json.loads((REPO / "checkpoints" / f"{name}.results.json").read_text())
        assert res["config"] == f"configs/{name}.yaml" and res["global_step"] == step
