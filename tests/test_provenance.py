"""sgetaichi.provenance: what every results JSON records of its run."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sgetaichi import provenance

ROOT = Path(__file__).resolve().parents[1]


def test_the_record_names_config_overrides_command_commit_versions_and_threads():
    rec = provenance.collect("configs/cpu_tiny.yaml", ["train.seed=1", "data.root=x"],
                             argv=["tools/train.py", "configs/cpu_tiny.yaml", "--seed", "1"])
    assert rec["config"] == "configs/cpu_tiny.yaml"
    assert rec["overrides"] == ["train.seed=1", "data.root=x"]
    assert rec["command"] == ["tools/train.py", "configs/cpu_tiny.yaml", "--seed", "1"]
    assert set(rec["versions"]) >= {"python", "torch", "taichi", "numpy"}
    assert rec["versions"]["torch"] and rec["versions"]["taichi"]
    assert rec["host"]["cpu_count"] >= 1 and rec["host"]["usable_cpus"] >= 1
    json.dumps(rec)                                   # it is plain JSON
    if (ROOT / ".git").exists():
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        assert rec["commit"] == head and isinstance(rec["dirty"], bool)


def test_torch_threads_are_read_once_torch_is_loaded():
    import torch

    assert provenance.collect()["host"]["torch_num_threads"] == torch.get_num_threads()


def test_outside_a_git_checkout_commit_and_dirty_are_none(tmp_path):
    assert provenance.git_state(tmp_path) == (None, None)


def test_without_git_installed_commit_is_none(monkeypatch):
    monkeypatch.setenv("PATH", "")
    assert provenance.git_state(ROOT) == (None, None)


def test_dirty_flag_follows_tracked_changes(tmp_path):
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    try:
        subprocess.run([*git, "init", "-q", str(tmp_path)], check=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("git is not available")
    (tmp_path / "f.txt").write_text("a")
    subprocess.run([*git, "add", "f.txt"], cwd=tmp_path, check=True)
    subprocess.run([*git, "commit", "-qm", "x"], cwd=tmp_path, check=True)
    commit, dirty = provenance.git_state(tmp_path)
    assert len(commit) == 40 and dirty is False
    (tmp_path / "f.txt").write_text("b")
    assert provenance.git_state(tmp_path)[1] is True


def test_stamp_adds_the_record_and_keeps_the_results():
    res = {"mIoU": 0.25}
    out = provenance.stamp(res, "c.yaml", ["a=1"])
    assert out["mIoU"] == 0.25 and out["provenance"]["overrides"] == ["a=1"] and "provenance" not in res


def test_importing_it_loads_neither_torch_nor_taichi():
    code = ("import sys; import sgetaichi.provenance as p; p.collect(); "
            "print('torch' in sys.modules, 'taichi' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert r.stdout.split() == ["False", "False"]
