"""Learning curves and per-class bars: the running mean by hand, the class rows, and the tool's PNGs."""
import json
from pathlib import Path

import numpy as np
import pytest

from sgetaichi.visualize.result_plots import class_rows, read_log, running_mean

ROOT = Path(__file__).resolve().parents[2]


def test_running_mean_by_hand_skips_nans():
    x = np.array([1.0, 3.0, np.nan, 5.0, 7.0])
    got = running_mean(x, 2)
    assert np.allclose(got, [1.0, 2.0, 3.0, 5.0, 6.0])
    assert np.isnan(running_mean(np.array([np.nan]), 3)[0])


def test_class_rows_leave_out_classes_without_ground_truth():
    res = {"class_names": ["car", "truck", "road"], "per_class_IoU": [0.25, None, 0.5]}
    assert class_rows(res) == {"car": 25.0, "road": 50.0}
    with pytest.raises(KeyError, match="per_class_IoU_hidden"):
        class_rows(res, "per_class_IoU_hidden")


def test_read_log_names_a_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        read_log(tmp_path / "nope.csv")


def test_the_tool_draws_the_shipped_curves_and_bars(tmp_path):
    pytest.importorskip("matplotlib")
    import importlib.util

    from PIL import Image

    spec = importlib.util.spec_from_file_location("plot_results_tool", ROOT / "tools" / "plot_results.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    curves, bars = tmp_path / "c.png", tmp_path / "b.png"
    assert tool.main(["--logs", f"pf={ROOT / 'checkpoints/cpu_tiny.log.csv'}", f"sge={ROOT / 'checkpoints/cpu_tiny_sge.log.csv'}",
                      "--curves", str(curves), "--terms", "loss", "loss_voxel_sem",
                      "--results", f"pf={ROOT / 'docs/runs/hidden/shipped_perframe.results.json'}",
                      f"sge={ROOT / 'docs/runs/hidden/shipped_sge.results.json'}", "--bars", str(bars)]) == 0
    for path, min_colours in ((curves, 5), (bars, 5)):
        img = np.asarray(Image.open(path).convert("RGB"))
        assert img.shape[0] > 300 and len(np.unique(img.reshape(-1, 3), axis=0)) >= min_colours
    from sgetaichi import cli

    with pytest.raises(cli.CommandError, match="NAME=PATH"):
        tool.main(["--logs", "no-equals-sign", "--curves", str(curves)])
    assert json.loads((ROOT / "docs/runs/hidden/shipped_sge.results.json").read_text())["per_class_IoU_hidden"]
