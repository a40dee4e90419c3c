"""Atomic checkpoint writes and clear errors on bad checkpoint files."""
import pytest
import torch

from sgetaichi.training import checkpoint as ck


def test_atomic_save_round_trip_and_latest(tmp_path):
    d = ck.checkpoint_dir(tmp_path)
    for step in (5, 20, 10):
        ck.atomic_save({"model": {"w": torch.full((2,), float(step))}}, d / ck.checkpoint_name(step))
    assert ck.latest_checkpoint(tmp_path).name == "iter_0000020.pth"
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["iter_0000005.pth", "iter_0000010.pth",
                                                               "iter_0000020.pth"]
    assert torch.equal(ck.load_checkpoint(ck.latest_checkpoint(tmp_path))["model"]["w"], torch.full((2,), 20.0))
    ck.prune_checkpoints(tmp_path, keep=2)
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["iter_0000010.pth", "iter_0000020.pth"]


def test_crash_mid_write_keeps_previous_checkpoint(tmp_path, monkeypatch):
    d = ck.checkpoint_dir(tmp_path)
    good = {"model": {"w": torch.arange(1000.0)}}
    ck.atomic_save(good, d / ck.checkpoint_name(1))
    real_save = torch.save

    def dying_save(obj, f, *a, **k):
        real_save(obj, f, *a, **k)
        f.seek(0)
        f.truncate(37)            # half a file on disk, then the process "dies"
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        ck.atomic_save({"model": {"w": torch.zeros(1000)}}, d / ck.checkpoint_name(2))
    # Overwriting the same name must not damage it either.
    with pytest.raises(KeyboardInterrupt):
        ck.atomic_save({"model": {"w": torch.zeros(1000)}}, d / ck.checkpoint_name(1))
    monkeypatch.setattr(torch, "save", real_save)
    assert [p.name for p in d.iterdir()] == ["iter_0000001.pth"]   # no partial / temp file left
    assert ck.latest_checkpoint(tmp_path).name == "iter_0000001.pth"
    assert torch.equal(ck.load_checkpoint(d / "iter_0000001.pth")["model"]["w"], good["model"]["w"])


def test_temp_files_are_never_taken_for_checkpoints(tmp_path):
    d = ck.checkpoint_dir(tmp_path)
    d.mkdir(parents=True)
    (d / ".iter_0000009.pth.tmp-123").write_bytes(b"partial")
    assert ck.latest_checkpoint(tmp_path) is None


def test_bad_checkpoint_files_raise_naming_the_file(tmp_path):
    with pytest.raises(ck.CheckpointError, match="not found: .*missing.pth"):
        ck.load_checkpoint(tmp_path / "missing.pth")
    broken = tmp_path / "broken.pth"
    ck.atomic_save({"model": {"w": torch.ones(100)}}, broken)
    broken.write_bytes(broken.read_bytes()[:50])
    with pytest.raises(ck.CheckpointError, match="broken.pth is corrupt"):
        ck.load_checkpoint(broken)
    other = tmp_path / "other.pth"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(ck.CheckpointError, match="other.pth holds no 'model'"):
        ck.load_checkpoint(other)


def test_rng_state_round_trip():
    import random

    import numpy as np

    state = ck.rng_state()
    a = (random.random(), np.random.rand(), torch.rand(3))
    ck.set_rng_state(state)
    b = (random.random(), np.random.rand(), torch.rand(3))
    assert a[0] == b[0] and a[1] == b[1] and torch.equal(a[2], b[2])
