"""tools/make_figures.py end to end on a world of the 'test' preset, with small random SGE and
per-frame checkpoints: the four PNGs, figures.json and the rerun recording read back."""
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
FRAMES = 6
SMALL = {  # cpu_tiny on the "test" preset's grid, shrunk to take seconds
    "grid": {"pc_range": [-16.0, -16.0, -1.0, 16.0, 16.0, 5.4]},
    "encoder": {"coarse": {"num_queries": 16}, "fine": {"num_queries": 128}},
    "decoder": {"instance_queries": 8, "semantic_queries": 8},
}


def _checkpoint(tmp, name, base, world, extra_model=None, seed=0):
    """A config over ``base`` for the test world and a checkpoint of its randomly initialised model."""
    import torch

    from sgetaichi import config as config_mod
    from sgetaichi.training import Components
    from sgetaichi.training.checkpoint import save_checkpoint
    from sgetaichi.training.weights import for_checkpoint

    model = {**SMALL, "encoder": {**SMALL["encoder"], **((extra_model or {}).get("encoder", {}))}}
    cfg_path = tmp / f"{name}.yaml"
    cfg_path.write_text(yaml.safe_dump({"_base_": str(ROOT / "configs" / base), "data": {"root": str(world)},
                                        "model": model, "train": {"num_threads": 1}}))
    comp = Components.default()
    cfg = config_mod.load_config(cfg_path, [], comp.model_defaults, comp.build_dataset)
    from sgetaichi.classes import get_table

    torch.manual_seed(seed)
    net = comp.build_model(for_checkpoint(cfg["model"]), get_table("occ3d_nuscenes"))
    ckpt = tmp / f"{name}.pth"
    save_checkpoint({"model": net.state_dict(), "config": cfg}, ckpt)
    return cfg_path, ckpt


@pytest.fixture(scope="module")
def figures(tmp_path_factory):
    pytest.importorskip("matplotlib")
    pytest.importorskip("rerun")
    import importlib.util

    from sgetaichi.data.synthetic.dataset_writer import write_synthetic_dataset

    tmp = tmp_path_factory.mktemp("figures")
    world = tmp / "world"
    write_synthetic_dataset("test", "nuscenes", str(world), 0, {"frames": FRAMES, "num_train": 0, "num_val": 1},
                            write_info=False, quiet=True)
    sge = _checkpoint(tmp, "sge", "cpu_tiny_sge.yaml", world, {"encoder": {"streaming": {"num_new": 32}}})
    base = _checkpoint(tmp, "base", "cpu_tiny.yaml", world, seed=1)
    spec = importlib.util.spec_from_file_location("make_figures_tool", ROOT / "tools" / "make_figures.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    out, rrd = tmp / "out", tmp / "scene.rrd"
    argv = [str(sge[0]), str(sge[1]), "--root", str(world), "--out", str(out), "--every", "2", "--num-frames", "3",
            "--strip-len", "3", "--baseline", str(base[0]), str(base[1]), "--rerun", str(rrd), "--trajectories", "40",
            "--threads", "1", "--ti-arch", "cpu"]
    assert tool.main(argv) == 0
    return out, rrd, world, sge, base


def _picture(path):
    from PIL import Image

    assert path.is_file(), path
    # a figure of axes and titles alone is a few KB; the colour counts below are the real check
    assert path.stat().st_size > 5_000, f"{path} is only {path.stat().st_size} bytes"
    img = np.asarray(Image.open(path).convert("RGB"))
    assert img.shape[0] > 200 and img.shape[1] > 200
    return img


def test_pngs_are_written_and_not_blank(figures):
    out = figures[0]
    for name, min_colours in (("gaussians_pca.png", 50), ("opacity.png", 30), ("trajectories.png", 10),
                              ("occlusion_strip.png", 10)):
        img = _picture(out / name)
        colours = np.unique(img.reshape(-1, 3), axis=0)
        assert len(colours) >= min_colours, f"{name}: {len(colours)} colours"
        assert (img.std(axis=(0, 1)) > 5).all(), f"{name} is nearly one colour"
    # the strip has a row per model: ground truth, per-frame, SGE (three rows of panels)
    strip = _picture(out / "occlusion_strip.png")
    pca = _picture(out / "gaussians_pca.png")
    assert strip.shape[0] > 2.2 * pca.shape[0]


def test_figures_json_names_the_inputs_and_the_chosen_frames(figures):
    out, rrd = figures[:2]
    s = json.loads((out / "figures.json").read_text())
    assert s["frames"] == [0, 2, 4] and s["scene_frames"] == FRAMES
    assert len(s["strip_frames"]) == 3 and s["strip_frames"] == sorted(s["strip_frames"])
    counts = s["hidden_voxels_per_frame"]
    assert len(counts) == FRAMES and counts[0] == 0
    # the automatic strip is the window of 3 frames with the most hidden voxels
    sums = [sum(counts[i:i + 3]) for i in range(FRAMES - 2)]
    assert sum(counts[f] for f in s["strip_frames"]) == max(sums)
    assert set(s["hidden_scores"][str(s["strip_frames"][-1])]) == {"sge", "baseline"}
    assert s["command"].startswith("tools/make_figures.py") and "--baseline" in s["command"]
    assert s["slot_steps"]["steps"] > 0 and s["files"]["rerun"] == str(rrd)


def test_rerun_recording_reads_back_with_its_entities_and_frames(figures):
    from sgetaichi.visualize.recording import recording_frames

    rrd = figures[1]
    got = recording_frames(rrd)
    per_frame = ["/world/ego", "/world/ego_path", "/world/ego/occupancy/gt", "/world/ego/occupancy/pred",
                 "/world/ego/gaussians", "/world/ego/instances/pred", "/world/ego/instances/gt"]
    for ent in per_frame:
        assert got.get(ent) == list(range(FRAMES)), (ent, got.get(ent))
    cams = [e for e in got if e.startswith("/world/ego/cameras/")]
    assert len(cams) == 6 and all(got[c] == list(range(FRAMES)) for c in cams)
    assert "/world" in got and got["/world"] == []          # static: view coordinates, class colours


def test_state_stats_tool_splits_the_carried_slots_by_age(figures, tmp_path, capsys):
    import importlib.util

    _, _, world, sge, base = figures
    spec = importlib.util.spec_from_file_location("state_stats_tool", ROOT / "tools" / "state_stats.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    out = tmp_path / "stats.json"
    assert tool.main([str(sge[0]), str(sge[1]), "--root", str(world), "--json", str(out), "--ti-arch", "cpu"]) == 0
    printed = capsys.readouterr().out
    assert "feat norm" in printed and "drift (m)" in printed
    res = json.loads(out.read_text())
    ages = res["by_age"]
    assert res["frames"] == FRAMES and res["provenance"]["command"][0] == "tools/state_stats.py"
    assert ages["0"]["slots"] >= 128          # the first frame's 128 slots are all fresh, and each later frame adds some
    assert ages["1"]["slots"] > 0 and ages["1"]["drift_m"] >= 0 and ages["1"]["feat_change"] > 0
    # every slot of every frame is in exactly one bin
    assert sum(a["slots"] for a in ages.values()) == FRAMES * 128
    from sgetaichi import cli

    with pytest.raises(cli.CommandError, match="not a streaming"):
        tool.main([str(base[0]), str(base[1]), "--root", str(world), "--ti-arch", "cpu"])
