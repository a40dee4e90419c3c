"""tools/train.py then tools/test.py end to end, and their errors on bad files."""
import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "training"))
import training_double as d  # noqa: E402


def load_tool(name):
    spec = importlib.util.spec_from_file_location(f"tool_{name}", ROOT / "tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


train_tool, test_tool = load_tool("train"), load_tool("test")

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
    rc = train_tool.main([str(cfg), "--ti-arch", "cpu", "--work-dir", str(work), "--seed", "3",
                          "train.ema.enabled=true"], components=d.COMPONENTS)
    assert rc == 0
    out = capsys.readouterr().out
    assert "trained 5 iterations" in out
    assert (work / "model_final.pth").is_file() and (work / "log.csv").is_file()
    assert any((work / "tensorboard").iterdir())
    assert "seed: 3" in (work / "config.yaml").read_text()
    # Resuming a finished run trains nothing more.
    assert train_tool.main([str(cfg), "--ti-arch", "cpu", "--work-dir", str(work), "--resume", "--seed", "3",
                            "train.ema.enabled=true"], components=d.COMPONENTS) == 0
    out = capsys.readouterr().out
    assert "is complete" in out and "max_iters" in out and "nan s/iteration" not in out

    res, preds = tmp_path / "res.json", tmp_path / "preds"
    rc = test_tool.main([str(cfg), str(work / "model_final.pth"), "--ti-arch", "cpu", "--out", str(res),
                         "--save-preds", str(preds)], components=d.COMPONENTS)
    assert rc == 0
    out = capsys.readouterr().out
    assert "STQ" in out and "samples/s" in out and "ema weights" in out
    results = json.loads(res.read_text())
    assert results["num_samples"] == 8 and results["num_scenes"] == 2 and 0 <= results["mIoU"] <= 1
    assert len(list(preds.glob("val-*/tok*.npz"))) == 8


def test_bad_files_are_named(tmp_path, capsys):
    cfg = tmp_path / "double.yaml"
    cfg.write_text(DOUBLE_CONFIG)
    missing = tmp_path / "nope.pth"
    assert test_tool.main([str(cfg), str(missing), "--ti-arch", "cpu"], components=d.COMPONENTS) == 2
    assert f"checkpoint not found: {missing}" in capsys.readouterr().err
    corrupt = tmp_path / "corrupt.pth"
    corrupt.write_bytes(b"\x80\x02not a checkpoint")
    assert test_tool.main([str(cfg), str(corrupt), "--ti-arch", "cpu"], components=d.COMPONENTS) == 2
    assert "corrupt.pth is corrupt" in capsys.readouterr().err
    assert train_tool.main([str(tmp_path / "none.yaml"), "--ti-arch", "cpu"], components=d.COMPONENTS) == 2
    assert "none.yaml" in capsys.readouterr().err
    assert train_tool.main([str(cfg), "--ti-arch", "cpu", "train.lrr=1"], components=d.COMPONENTS) == 2
    assert "'train.lrr'" in capsys.readouterr().err
    assert train_tool.main([str(cfg), "--ti-arch", "cpu", "--work-dir", str(tmp_path / "w"), "--resume"],
                           components=d.COMPONENTS) == 2
    assert "no checkpoint in" in capsys.readouterr().err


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
    out = tmp_path_factory.mktemp("world") / "synthetic_test"
    load_tool("make_synthetic").main(["--preset", "test", "--format", "nuscenes", "--out", str(out),
                                      "--seed", "0", "--quiet", "--arch", "cpu"])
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
    assert train_tool.main([str(cfg), "--ti-arch", "cpu", "--work-dir", str(work)]) == 0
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
    assert test_tool.main([str(cfg), str(work / "checkpoints" / "iter_0000003.pth"), "--ti-arch", "cpu",
                           "--out", str(res), "--save-preds", str(preds)]) == 0
    out = capsys.readouterr().out
    assert "mIoU" in out and "samples/s" in out
    results = json.loads(res.read_text())
    for key in ("STQ", "AQ", "STQ_1", "AQ_1", "mIoU", "IoU", "samples_per_s"):
        assert 0.0 <= results[key] and (key == "samples_per_s" or results[key] <= 1.0), key
    assert results["num_samples"] == 4 and results["num_scenes"] == 1
    from sgetaichi.metrics import load_prediction

    files = sorted(preds.glob("*/*.npz"))
    assert len(files) == 4
    sem, inst = load_prediction(files[0])
    assert sem.shape == inst.shape == (40, 40, 8)
