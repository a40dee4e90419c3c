"""Every tool, run as a user runs it, on a bad input: one line naming the file or key, exit status 2,
no traceback (sgetaichi.cli.run_main); --debug gives the traceback."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def run_tool(name, *args, timeout=300):
    return subprocess.run([sys.executable, str(ROOT / "tools" / name), *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "SGETAICHI_DEBUG": ""})


def nuscenes_root_with_splits(tmp_path):
    root = tmp_path / "occ"
    (root / "gts").mkdir(parents=True)
    (root / "annotations.json").write_text(json.dumps({"train_split": ["scene-1"], "val_split": ["scene-2"]}))
    return root


CASES = {
    "train.py": lambda t: (["configs/cpu_tiny.yaml", "--ti-arch", "cpu", "train.lrr=1"], ["'train.lrr'"]),
    "test.py": lambda t: (["configs/cpu_tiny.yaml", t / "nope.pth", "--ti-arch", "cpu"], [str(t / "nope.pth")]),
    "pretrain_image.py": lambda t: (["configs/cpu_tiny.yaml", f"data.root={t / 'no_data'}", "--out", t / "img.pth",
                                     "--iters", "1", "--ti-arch", "cpu"], [str(t / "no_data")]),
    "profile_step.py": lambda t: (["configs/cpu_tiny.yaml", f"data.root={t / 'no_data'}", "--iters", "1",
                                   "--ti-arch", "cpu"], [str(t / "no_data")]),
    "readouts.py": lambda t: (["configs/cpu_tiny.yaml", t / "nope.pth", "--ti-arch", "cpu"], [str(t / "nope.pth")]),
    "stream.py": lambda t: (["configs/cpu_tiny_sge.yaml", t / "nope.pth", "--root", t / "no_data", "--out", t / "s",
                             "--ti-arch", "cpu"], [str(t / "no_data")]),
    "eval_predictions.py": lambda t: (["--format", "occ3d_nuscenes", "--root", nuscenes_root_with_splits(t),
                                       "--split", "vall", "--pred-dir", t], ["'vall'", "['train', 'val']"]),
    "show_sample.py": lambda t: (["--format", "waymo", "--root", t / "nowhere", "--split", "val", "--out",
                                  t / "s.png"], [str(t / "nowhere" / "waymo_infos_val.json")]),
    "show_predictions.py": lambda t: (["--format", "nuscenes", "--root", t, "--pred-dir", t / "no_preds",
                                       "--out", t / "pics"], [str(t / "no_preds")]),
    "make_synthetic.py": lambda t: (["--preset", "test", "--format", "nuscenes", "--out", t, "--quiet"],
                                    [f"{t} is not an empty folder"]),
    "prepare_nuscenes.py": lambda t: ([t], [str(t / "annotations.json")]),
    "prepare_waymo.py": lambda t: ([t / "infos.pkl", "--data-root", t, "--occ-root", t, "--split", "train",
                                    "--out", t / "o.json"], [str(t / "infos.pkl")]),
    "object_stats.py": lambda t: (["--root", t / "nowhere", "--split", "val"], [str(t / "nowhere")]),
    "make_figures.py": lambda t: (["configs/cpu_tiny_sge.yaml", t / "nope.pth", "--out", t / "f", "--ti-arch", "cpu"],
                                  [str(t / "nope.pth")]),
    "state_stats.py": lambda t: (["configs/cpu_tiny_sge.yaml", t / "nope.pth", "--ti-arch", "cpu"],
                                 [str(t / "nope.pth")]),
    "compare_seeds.py": lambda t: (["--a", t / "nope.json", "--b", t / "nope.json"], [str(t / "nope.json")]),
    "plot_results.py": lambda t: (["--logs", f"pf={t / 'nope.csv'}", "--curves", t / "c.png"], [str(t / "nope.csv")]),
    "quickstart.py": lambda t: (["--preset", "test", "--data", t, "--out", t / "qs"], [f"{t} exists but holds"]),
}


@pytest.mark.parametrize("tool", sorted(CASES))
def test_bad_input_is_one_line_with_exit_2(tool, tmp_path):
    (tmp_path / "infos.pkl").write_bytes(b"\x80\x04not a pickle")   # also makes tmp_path non-empty
    args, named = CASES[tool](tmp_path)
    r = run_tool(tool, *args)
    assert r.returncode == 2, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    errors = [line for line in r.stderr.splitlines() if f"{tool}: error:" in line]
    assert len(errors) == 1, r.stderr[-3000:]
    for text in named:
        assert text in errors[0], (text, errors[0])


def test_every_entry_point_is_covered():
    """A new tool gets a row above (benchmarks and the engine demo are not user-data tools)."""
    skip = {"engine_demo.py"}
    tools = {p.name for p in (ROOT / "tools").glob("*.py") if not p.name.startswith("bench_") and p.name not in skip}
    assert tools - set(CASES) == set(), "tools without a bad-input case"
    for p in (ROOT / "tools").glob("*.py"):
        text = p.read_text()
        assert "sys.path.insert" not in text, p.name
        if p.name in CASES:
            assert "cli.run_main(main)" in text, p.name


def test_debug_shows_the_traceback(tmp_path):
    r = run_tool("prepare_nuscenes.py", tmp_path, "--debug")
    assert r.returncode == 1 and "Traceback" in r.stderr and "annotations.json" in r.stderr
