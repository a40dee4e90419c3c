"""sgetaichi.metrics.seed_stats and tools/compare_seeds.py: Welch's t against scipy's, figures by path."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from sgetaichi.metrics.seed_stats import compare_groups, figure, welch

ROOT = Path(__file__).resolve().parents[2]


def test_welch_matches_scipys_unequal_variance_t():
    rng = np.random.default_rng(0)
    for n_a, n_b in ((3, 3), (2, 4), (5, 3)):
        a, b = rng.normal(20, 1.0, n_a), rng.normal(22, 3.0, n_b)
        ref = stats.ttest_ind(b, a, equal_var=False)
        got = welch(a, b)
        assert got["t"] == pytest.approx(ref.statistic, rel=1e-12)
        assert got["p"] == pytest.approx(ref.pvalue, rel=1e-10)
        assert got["diff"] == pytest.approx(b.mean() - a.mean())
        assert got["range_a"] == pytest.approx(a.max() - a.min())
        # Welch-Satterthwaite by hand
        va, vb = a.var(ddof=1) / n_a, b.var(ddof=1) / n_b
        assert got["df"] == pytest.approx((va + vb) ** 2 / (va ** 2 / (n_a - 1) + vb ** 2 / (n_b - 1)))


def test_welch_without_spread_or_seeds():
    assert math.isnan(welch([1.0], [2.0, 3.0])["t"])             # one seed: no variance to compare against
    assert math.isnan(welch([1.0, 1.0], [1.0, 1.0])["p"])        # no spread, no difference
    flat = welch([1.0, 1.0], [2.0, 2.0])                          # no spread, a difference
    assert flat["t"] == math.inf and flat["p"] == 0.0
    with pytest.raises(ValueError, match="both groups"):
        welch([], [1.0])


def _results(miou, hidden_12, car):
    return {"mIoU": miou, "mIoU_hidden_by_age": {"1-2": {"mIoU": hidden_12}},
            "class_names": ["car", "road", "free"], "free_class": 2,
            "per_class_IoU": [car, 0.5, None]}


def test_figures_by_dotted_path_and_class_name():
    r = _results(0.25, 0.2, 0.1)
    assert figure(r, "mIoU") == pytest.approx(25.0)
    assert figure(r, "mIoU_hidden_by_age.1-2.mIoU") == pytest.approx(20.0)
    assert figure(r, "per_class_IoU:car") == pytest.approx(10.0)
    with pytest.raises(KeyError, match="mIoU_hidden"):
        figure(r, "mIoU_hidden")
    with pytest.raises(KeyError, match="bus"):
        figure(r, "per_class_IoU:bus")
    with pytest.raises(KeyError, match="null"):
        figure(r, "per_class_IoU:free")
    rows = compare_groups([_results(0.2, 0.1, 0.1), _results(0.22, 0.12, 0.1)],
                          [_results(0.3, 0.2, 0.1), _results(0.28, 0.22, 0.1)], ["mIoU", "per_class_IoU:car"])
    assert rows[0]["figure"] == "mIoU" and rows[0]["diff"] == pytest.approx(8.0)
    assert rows[0]["a"] == pytest.approx([20.0, 22.0])
    assert rows[1]["diff"] == pytest.approx(0.0) and math.isnan(rows[1]["t"])


def _run(*args):
    return subprocess.run([sys.executable, str(ROOT / "tools" / "compare_seeds.py"), *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT)


def test_compare_seeds_tool_prints_the_table_and_names_a_missing_file(tmp_path):
    files = []
    for i, (m, h, c) in enumerate(((0.2, 0.1, 0.1), (0.22, 0.12, 0.12), (0.3, 0.2, 0.2), (0.28, 0.22, 0.22))):
        files.append(tmp_path / f"r{i}.json")
        files[-1].write_text(json.dumps(_results(m, h, c)))
    out = tmp_path / "cmp.json"
    res = _run("--a", files[0], files[1], "--b", files[2], files[3], "--label-a", "PF", "--label-b", "SGE",
               "--figures", "mIoU", "--per-class", "--json", out)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines[0].startswith("| figure | PF: mean (range) | SGE: mean (range) | SGE - PF")
    assert "| mIoU | 21.0 (2.0) | 29.0 (2.0) | +8.0 |" in res.stdout
    # per-class rows: car and road, never the free class (null IoU)
    assert any(line.startswith("| per_class_IoU:car |") for line in lines)
    assert not any("per_class_IoU:free" in line for line in lines)
    saved = json.loads(out.read_text())
    assert saved["a"]["label"] == "PF" and saved["rows"][0]["figure"] == "mIoU"
    missing = _run("--a", tmp_path / "nope.json", "--b", files[2])
    assert missing.returncode != 0 and "nope.json" in missing.stderr
