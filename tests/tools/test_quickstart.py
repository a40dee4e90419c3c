"""tools/quickstart.py end to end on the 'test' preset, run as its docstring says, and the README's
show_sample command."""
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def run(args, timeout=600):
    return subprocess.run([sys.executable, *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_quickstart_preset_test_checkpoint_none(tmp_path):
    """The docstring's "seconds" example (it once crashed: the model kept cpu_tiny's 100x100x8 grid on the
    test world's 40x40x8): only the folders are moved into tmp_path, and the training shortened."""
    cv2 = pytest.importorskip("cv2")
    data, out = tmp_path / "world", tmp_path / "qs"
    r = run(["tools/quickstart.py", "--preset", "test", "--checkpoint", "none", "--data", data, "--out", out,
             "--train-iters", "2"])
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "[quickstart] val: STQ" in r.stdout and "mIoU" in r.stdout
    assert (data / "synthetic_meta.json").is_file()
    assert (out / "train" / "model_final.pth").is_file() and (out / "train" / "log.csv").is_file()
    results = json.loads((out / "results.json").read_text())
    assert results["num_samples"] == len(list((out / "preds").glob("*/*.npz"))) > 0
    pictures = sorted((out / "pictures").glob("*.png"))
    assert pictures, "no picture written"
    img = cv2.imread(str(pictures[0]))
    assert img is not None and img.shape[0] > 200 and img.shape[1] >= 4 * 200
    # A second run reuses the world. The shipped model (cpu_tiny's 80 m grid) does not fit the test
    # world's 32 m grid: one line naming model.grid, exit 2.
    r = run(["tools/quickstart.py", "--preset", "test", "--data", data, "--out", tmp_path / "qs2",
             "--train-iters", "0"])
    assert "using the synthetic world already in" in r.stdout
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "test.py: error: checkpoint" in r.stderr and "model.grid" in r.stderr, r.stderr[-3000:]


def test_quickstart_notes_a_world_of_an_older_preset(tmp_path):
    """A world generated before the preset changed (the tiny preset was 256x112 until it moved to
    384x168) is named field by field; a world of today's preset is not."""
    import importlib.util
    from dataclasses import asdict

    from sgetaichi.data.synthetic import get_preset

    spec = importlib.util.spec_from_file_location("quickstart", ROOT / "tools" / "quickstart.py")
    qs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(qs)
    meta = {"preset": json.loads(json.dumps(asdict(get_preset("tiny"))))}
    (tmp_path / "synthetic_meta.json").write_text(json.dumps(meta))
    assert qs.preset_drift(tmp_path, "tiny") == []
    meta["preset"]["image_size"], meta["preset"]["frames"] = [256, 112], 4
    (tmp_path / "synthetic_meta.json").write_text(json.dumps(meta))
    assert qs.preset_drift(tmp_path, "tiny") == ["frames", "image_size"]
    assert qs.preset_drift(tmp_path / "missing", "tiny") == []


def readme_command(tool: str) -> list[str]:
    lines = [ln.strip() for ln in (ROOT / "README.md").read_text().splitlines()
             if ln.strip().startswith(f"python tools/{tool}")]
    assert len(lines) == 1, lines
    return shlex.split(lines[0].split("#")[0])


def test_readme_show_sample_command_runs(tmp_path):
    """The README's command (that draws docs/synthetic_sample.png from the tiny world) on a world of the
    test preset with enough val frames for its --index; only --root and --out are replaced."""
    from sgetaichi.data.synthetic.dataset_writer import write_synthetic_dataset

    argv = readme_command("show_sample.py")
    index = int(argv[argv.index("--index") + 1])
    root = tmp_path / "world"
    write_synthetic_dataset("test", "nuscenes", str(root), 0, {"frames": index + 1, "num_train": 0, "num_val": 1},
                            write_info=False, quiet=True)
    argv[argv.index("--root") + 1] = str(root)
    argv[argv.index("--out") + 1] = str(tmp_path / "sample.png")
    r = run(argv[1:])
    assert r.returncode == 0, r.stderr[-3000:]
    import cv2

    img = cv2.imread(str(tmp_path / "sample.png"))
    assert img is not None and img.shape[1] > 400
    docs = cv2.imread(str(ROOT / "docs" / "synthetic_sample.png"))
    assert docs is not None and docs.shape[1] > 400
