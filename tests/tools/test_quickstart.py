"""tools/quickstart.py end to end on the 'test' preset: world, short training, evaluation, pictures."""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]


def load_tool(name):
    spec = importlib.util.spec_from_file_location(f"tool_{name}", ROOT / "tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_quickstart_on_the_test_preset(tmp_path, capsys):
    cv2 = pytest.importorskip("cv2")
    cfg = tmp_path / "cpu_test.yaml"
    cfg.write_text(yaml.safe_dump({  # cpu_tiny on the test preset's 32 m grid, shrunk to take seconds
        "_base_": str(ROOT / "configs" / "cpu_tiny.yaml"),
        "model": {"grid": {"pc_range": [-16.0, -16.0, -1.0, 16.0, 16.0, 5.4]},
                  "encoder": {"coarse": {"num_queries": 32}, "fine": {"num_queries": 256}},
                  "decoder": {"instance_queries": 16, "semantic_queries": 8}, "loss": {"num_points": 512}},
        "train": {"schedule": {"warmup_iters": 1}, "progress": False, "tensorboard": False},
        "eval": {"progress": False}}))
    data, out = tmp_path / "world", tmp_path / "qs"
    rc = load_tool("quickstart").main(["--preset", "test", "--data", str(data), "--out", str(out),
                                       "--config", str(cfg), "--checkpoint", "none", "--train-iters", "2"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "[quickstart] val: STQ" in printed and "mIoU" in printed
    assert (data / "synthetic_meta.json").is_file()
    assert (out / "train" / "model_final.pth").is_file() and (out / "train" / "log.csv").is_file()
    results = json.loads((out / "results.json").read_text())
    assert results["num_samples"] == len(list((out / "preds").glob("*/*.npz"))) > 0
    pictures = sorted((out / "pictures").glob("*.png"))
    assert pictures, "no picture written"
    img = cv2.imread(str(pictures[0]))
    assert img is not None and img.shape[0] > 200 and img.shape[1] >= 4 * 200
    # A second run reuses the world instead of regenerating it, and says so.
    assert load_tool("quickstart").main(["--preset", "test", "--data", str(data), "--out", str(out),
                                         "--config", str(cfg), "--checkpoint", str(out / "train" / "model_final.pth"),
                                         "--train-iters", "0"]) == 0
    assert "using the synthetic world already in" in capsys.readouterr().out


def test_quickstart_refuses_a_half_written_world(tmp_path):
    data = tmp_path / "world"
    data.mkdir()
    (data / "stray.txt").write_text("x")
    with pytest.raises(SystemExit, match="holds no finished synthetic world"):
        load_tool("quickstart").main(["--preset", "test", "--data", str(data), "--out", str(tmp_path / "o")])
