"""What tools/train.py and tools/test.py run (sgetaichi.training.run), end to end, and their errors."""
import importlib.util
import json
from pathlib import Path

import pytest

from sgetaichi.config import ConfigError
from sgetaichi.training.checkpoint import CheckpointError
from sgetaichi.training.run import results_path, run_evaluation, run_training

ROOT = Path(__file__).resolve().parents[2]


def _load_double():
    """The model / dataset double beside the training tests (a test helper, not a tool)."""
    spec = importlib.util.spec_from_file_location("training_double", ROOT / "tests" / "training" / "training_double.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


d = _load_double()

DOUBLE_CONFIG = """
data: {format: nuscenes, root: unused, val: {num_scenes: 2}}
model: {hidden: 4}
train:
  batch_size: 2
  single: {max_iters: 3}
  multi: {max_iters: 2, clip_len: 2}
  schedule: {warmup_iters: 1}
  checkpoint_interval: 2
  log_interval: 1
  progress: false
eval: {progress: false}
"""


def test_train_then_test_with_the_double(tmp_path, capsys):
    cfg = tmp_path / "double.yaml"
    cfg.write_text(DOUBLE_CONFIG)
    work = tmp_path / "work"
    rc = run_training(cfg, ["train.ema.enabled=true"], work, seed=3, ti_arch="cpu", components=d.COMPONENTS)
    assert rc == 0
    out = capsys.readouterr().out
    assert "trained 5 iterations" in out
    assert (work / "model_final.pth").is_file() and (work / "log.csv").is_file()
    assert any((work / "tensorboard").iterdir())
    assert "seed: 3" in (work / "config.yaml").read_text()
    # Resuming a finished run trains nothing more.
    assert run_training(cfg, ["train.ema.enabled=true"], work, resume=True, seed=3, ti_arch="cpu",
                         components=d.COMPONENTS) == 0
    out = capsys.readouterr().out
    assert "is complete" in out and "max_iters" in out and "nan s/iteration" not in out

    res, preds = tmp_path / "res.json", tmp_path / "preds"
    rc = run_evaluation(cfg, work / "model_final.pth", save_preds=preds, out=res, ti_arch="cpu",
                      components=d.COMPONENTS)
    assert rc == 0
    out = capsys.readouterr().out
    assert "STQ" in out and "samples/s" in out and "ema weights" in out
    results = json.loads(res.read_text())
    assert results["num_samples"] == 8 and results["num_scenes"] == 2 and 0 <= results["mIoU"] <= 1
    assert len(list(preds.glob("val-*/tok*.npz"))) == 8


def test_hidden_figures_reach_the_results_file(tmp_path, capsys):
    """eval.hidden (tools/test.py --hidden) puts the hidden-voxel figures in the printout and the results json;
    without it they are absent. The double's cameras see every voxel, so no voxel is hidden."""
    cfg = tmp_path / "double.yaml"
    cfg.write_text(DOUBLE_CONFIG)
    work = tmp_path / "work"
    assert run_training(cfg, work_dir=work, ti_arch="cpu", components=d.COMPONENTS) == 0
    res = tmp_path / "res.json"
    assert run_evaluation(cfg, work / "model_final.pth", ["eval.hidden=true"], out=res, ti_arch="cpu",
                          components=d.COMPONENTS) == 0
    assert "hidden voxels (seen earlier, not now)" in capsys.readouterr().out
    results = json.loads(res.read_text())
    assert results["num_hidden_voxels"] == 0 and results["mIoU_hidden"] == 0.0
    assert set(results["mIoU_hidden_by_age"]) == {"1-2", "3-5", "6+"}
    assert results["provenance"]["overrides"] == ["eval.hidden=true"] and results["provenance"]["host"]["torch_num_threads"] >= 1
    plain = tmp_path / "plain.json"
    assert run_evaluation(cfg, work / "model_final.pth", out=plain, ti_arch="cpu", components=d.COMPONENTS) == 0
    assert "mIoU_hidden" not in json.loads(plain.read_text())
    assert "hidden voxels" not in capsys.readouterr().out


def test_test_tool_hidden_flag_is_the_override(monkeypatch):
    import sgetaichi.training.run as run_mod

    spec = importlib.util.spec_from_file_location("test_tool", ROOT / "tools" / "test.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    seen = []
    monkeypatch.setattr(run_mod, "run_evaluation", lambda *a: seen.append(a) or 0)
    assert tool.main(["c.yaml", "m.pth", "eval.max_scenes=1", "--hidden"]) == 0
    assert tool.main(["c.yaml", "m.pth"]) == 0
    assert seen[0][2] == ["eval.max_scenes=1", "eval.hidden=true"] and seen[1][2] == []


def test_bad_files_are_named(tmp_path):
    cfg = tmp_path / "double.yaml"
    cfg.write_text(DOUBLE_CONFIG)
    missing = tmp_path / "nope.pth"
    with pytest.raises(CheckpointError, match=f"checkpoint not found: {missing}"):
        run_evaluation(cfg, missing, ti_arch="cpu", components=d.COMPONENTS)
    corrupt = tmp_path / "corrupt.pth"
    corrupt.write_bytes(b"\x80\x02not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt.pth is corrupt"):
        run_evaluation(cfg, corrupt, ti_arch="cpu", components=d.COMPONENTS)
    with pytest.raises(ConfigError, match="none.yaml"):
        run_training(tmp_path / "none.yaml", ti_arch="cpu", components=d.COMPONENTS)
    with pytest.raises(ConfigError, match="'train.lrr'"):
        run_training(cfg, ["train.lrr=1"], ti_arch="cpu", components=d.COMPONENTS)
    with pytest.raises(CheckpointError, match="no checkpoint in"):
        run_training(cfg, work_dir=tmp_path / "w", resume=True, ti_arch="cpu", components=d.COMPONENTS)


def test_results_file_naming(tmp_path):
    # without --out, results go under out/test/ of the working directory, never beside the checkpoint
    assert results_path(tmp_path / "model_final.pth") == Path("out") / "test" / "model_final.results.json"
    assert results_path(ROOT / "checkpoints" / "cpu_tiny.pth").parent == Path("out") / "test"
    out = tmp_path / "res"
    assert results_path(tmp_path / "model_final.pth", out) == out / "model_final.results.json"
    assert results_path(tmp_path / "weights.bin", out) == out / "weights.bin.results.json"
    out.mkdir()
    (out / "model_final.results.json").write_text("{}")
    (out / "model_final.results.1.json").write_text("{}")
    assert results_path(tmp_path / "model_final.pth", out) == out / "model_final.results.2.json"


def test_default_results_leave_the_checkpoint_folder_alone(tmp_path, monkeypatch):
    """tools/test.py without --out writes out/test/<stem>.results.json (with provenance), nothing beside it."""
    cfg = tmp_path / "double.yaml"
    cfg.write_text(DOUBLE_CONFIG)
    work = tmp_path / "work"
    assert run_training(cfg, ["train.eval_at_end=true"], work_dir=work, seed=2, ti_arch="cpu",
                        components=d.COMPONENTS) == 0
    # train.py's results.json names its config, overrides (the --seed flag's included) and command
    prov = json.loads((work / "results.json").read_text())["provenance"]
    assert prov["config"] == str(cfg) and prov["overrides"] == ["train.eval_at_end=true", "train.seed=2"]
    assert prov["command"] and prov["versions"]["torch"] and prov["host"]["torch_num_threads"] >= 1
    run_dir = tmp_path / "cwd"
    run_dir.mkdir()
    monkeypatch.chdir(run_dir)
    before = sorted(p.name for p in work.iterdir())
    assert run_evaluation(cfg, work / "model_final.pth", ["eval.max_scenes=1"], ti_arch="cpu",
                          components=d.COMPONENTS) == 0
    assert sorted(p.name for p in work.iterdir()) == before
    res = json.loads((run_dir / "out" / "test" / "model_final.results.json").read_text())
    assert res["provenance"]["config"] == str(cfg) and res["provenance"]["overrides"] == ["eval.max_scenes=1"]


# ------------------------------------------------------- the real model and data
FAST_MODEL = {  # configs/cpu_tiny.yaml shrunk further so that the test takes seconds
    "grid": {"pc_range": [-16.0, -16.0, -1.0, 16.0, 16.0, 5.4]},   # the "test" preset's grid
    "encoder": {"coarse": {"num_queries": 32}, "fine": {"num_queries": 256}},
    "decoder": {"instance_queries": 16, "semantic_queries": 8},
    "loss": {"num_points": 512},
}


@pytest.fixture(autouse=True)
def keep_torch_threads():
    """cpu_tiny sets train.num_threads=1; give the later tests of the session their threads back."""
    import torch

    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def test_world(tmp_path_factory):
    from sgetaichi.data.synthetic.dataset_writer import write_synthetic_dataset

    out = tmp_path_factory.mktemp("world") / "synthetic_test"
    write_synthetic_dataset("test", "nuscenes", str(out), seed=0, quiet=True)
    return out


def test_train_then_test_on_the_test_preset(test_world, tmp_path, capsys):
    import yaml

    cfg = tmp_path / "cpu_test.yaml"
    cfg.write_text(yaml.safe_dump({
        "_base_": str(ROOT / "configs" / "cpu_tiny.yaml"),
        "data": {"root": str(test_world)},
        "model": FAST_MODEL,
        "train": {"num_workers": 0, "single": {"max_iters": 2}, "multi": {"max_iters": 1, "clip_len": 2},
                  "schedule": {"warmup_iters": 1}, "log_interval": 1, "checkpoint_interval": 1,
                  "progress": False, "tensorboard": False},
        "eval": {"progress": False}}))
    work = tmp_path / "work"
    assert run_training(cfg, work_dir=work, ti_arch="cpu") == 0
    assert "trained 3 iterations" in capsys.readouterr().out
    import csv

    rows = list(csv.DictReader(open(work / "log.csv")))
    assert [r["stage"] for r in rows] == ["single", "single", "multi"]
    assert all(float(r["loss"]) > 0 for r in rows) and "loss_depth" in rows[0]

    # Killed after the first iteration, resumed: the same next losses with the real model.
    from sgetaichi.config import load_config
    from sgetaichi.training import Trainer

    resolved = load_config(cfg)
    Trainer(resolved, tmp_path / "killed").run(stop_after=1)
    rest = Trainer(resolved, tmp_path / "killed", resume=True).run()
    assert [h["loss"] for h in rest] == [float(r["loss"]) for r in rows[1:]]

    res, preds = tmp_path / "res.json", tmp_path / "preds"
    assert run_evaluation(cfg, work / "checkpoints" / "iter_0000003.pth", save_preds=preds, out=res,
                        ti_arch="cpu") == 0
    out = capsys.readouterr().out
    assert "mIoU" in out and "samples/s" in out
    results = json.loads(res.read_text())
    for key in ("STQ", "AQ", "STQ_1", "AQ_1", "mIoU", "IoU", "samples_per_s"):
        assert 0.0 <= results[key] and (key == "samples_per_s" or results[key] <= 1.0), key
    assert results["num_samples"] == 4 and results["num_scenes"] == 1
    # cpu_tiny.yaml asks for the hidden-voxel figures (eval.hidden): the synthetic ego drives, so
    # voxels seen in one frame are out of view in a later one
    assert results["num_hidden_voxels"] > 0 and 0.0 <= results["mIoU_hidden"] <= 1.0
    assert sum(b["num_voxels"] for b in results["mIoU_hidden_by_age"].values()) == results["num_hidden_voxels"]
    from sgetaichi.metrics import load_prediction

    files = sorted(preds.glob("*/*.npz"))
    assert len(files) == 4
    sem, inst = load_prediction(files[0])
    assert sem.shape == inst.shape == (40, 40, 8)


def test_model_grid_against_the_data_grid_before_the_model_is_built(test_world, tmp_path):
    """cpu_tiny's 100x100x8 grid on the test world's 40x40x8: an error naming model.grid and both grids,
    before any model is built (it once ran the whole model first, then failed on a shape)."""
    import dataclasses

    from sgetaichi.config import load_config
    from sgetaichi.training import Components
    from sgetaichi.training.eval_data import build_eval_dataset

    def no_model(*a, **k):
        raise AssertionError("the model was built before the grids were compared")

    comps = dataclasses.replace(Components.default(), build_model=no_model)
    cfg = ROOT / "configs" / "cpu_tiny.yaml"
    over = [f"data.root={test_world}"]
    match = r"model.grid \(range .* \(100x100x8 voxels\)\) does not match the grid of the dataset .* \(40x40x8 voxels\)"
    with pytest.raises(ConfigError, match=match):
        run_training(cfg, over, tmp_path / "w", ti_arch="cpu", components=comps)
    with pytest.raises(ConfigError, match=match):
        build_eval_dataset(load_config(cfg, over), comps)
    # The fix the message names works.
    fixed = over + ["model.grid.pc_range=[-16,-16,-1,16,16,5.4]"]
    assert len(build_eval_dataset(load_config(cfg, fixed), comps)) == 4


def test_checkpoint_grid_against_the_config(tmp_path):
    from sgetaichi.training.grid_check import check_checkpoint_grid

    grid = {"pc_range": [-40.0, -40.0, -1.0, 40.0, 40.0, 5.4], "voxel_size": 0.8}
    ckpt = {"config": {"model": {"grid": grid}}}
    check_checkpoint_grid(ckpt, {"grid": dict(grid)}, "a.pth")
    check_checkpoint_grid({"config": None}, {"grid": grid}, "a.pth")          # nothing saved: nothing to check
    with pytest.raises(ConfigError, match=r"a.pth was trained with model.grid .*100x100x8.* the config .*40x40x8"):
        check_checkpoint_grid(ckpt, {"grid": {"pc_range": [-16, -16, -1, 16, 16, 5.4], "voxel_size": 0.8}}, "a.pth")


def test_a_crashed_save_preds_run_says_how_far_it_got(tmp_path, capsys):
    """The 6th of 8 val frames cannot be read: one error line, then how many predictions were written."""
    import dataclasses
    import functools

    from sgetaichi import cli
    from sgetaichi.data.errors import DatasetError

    cfg = tmp_path / "double.yaml"
    cfg.write_text(DOUBLE_CONFIG)
    work = tmp_path / "work"
    assert run_training(cfg, work_dir=work, ti_arch="cpu", components=d.COMPONENTS) == 0

    class Broken:
        """The double's val frames; the 6th cannot be read. Scenes known without reading items."""

        def __init__(self, inner):
            self.inner, self.class_table = inner, inner.class_table

        def __len__(self):
            return len(self.inner)

        def __getitem__(self, i):
            if i == 5:
                raise DatasetError("samples/CAM_FRONT/tok1_1.jpg: JPEG file is truncated")
            return self.inner[i]

        def scenes(self):
            n = self.inner.frames_per_scene
            return [(name, list(range(k * n, (k + 1) * n))) for k, name in enumerate(self.inner.scenes)]

    @functools.wraps(d.build_dataset)       # the config's data keys are read from its signature
    def broken_dataset(*args, **kwargs):
        return Broken(d.build_dataset(*args, **kwargs))

    comps = dataclasses.replace(d.COMPONENTS, build_dataset=broken_dataset)
    preds = tmp_path / "preds"
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        cli.run_main(lambda argv: run_evaluation(cfg, work / "model_final.pth", save_preds=preds, ti_arch="cpu",
                                                 components=comps), [], prog="test.py")
    assert info.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "test.py: error: samples/CAM_FRONT/tok1_1.jpg: JPEG file is truncated"
    assert err[1].startswith(f"wrote 5 of 8 predictions to {preds} before the failure (last: ")
    assert len(list(preds.glob("*/*.npz"))) == 5
