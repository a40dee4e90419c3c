"""Atomic checkpoint writes and clear errors on bad checkpoint files."""
import pytest
import torch

from sgetaichi.training import checkpoint as ck


def test_atomic_save_round_trip_and_latest(tmp_path):
    d = ck.checkpoint_dir(tmp_path)
    for step in (5, 20, 10):
        ck.save_checkpoint({"model": {"w": torch.full((2,), float(step))}}, d / ck.checkpoint_name(step))
    assert ck.latest_checkpoint(tmp_path).name == "iter_0000020.pth"
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["iter_0000005.pth", "iter_0000010.pth",
                                                               "iter_0000020.pth"]
    assert torch.equal(ck.load_checkpoint(ck.latest_checkpoint(tmp_path))["model"]["w"], torch.full((2,), 20.0))
    ck.prune_checkpoints(tmp_path, keep=2)
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["iter_0000010.pth", "iter_0000020.pth"]


def test_crash_mid_write_keeps_previous_checkpoint(tmp_path, monkeypatch):
    d = ck.checkpoint_dir(tmp_path)
    good = {"model": {"w": torch.arange(1000.0)}}
    ck.save_checkpoint(good, d / ck.checkpoint_name(1))
    real_save = torch.save

    def dying_save(obj, f, *a, **k):
        real_save(obj, f, *a, **k)
        f.seek(0)
        f.truncate(37)            # half a file on disk, then the process "dies"
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint({"model": {"w": torch.zeros(1000)}}, d / ck.checkpoint_name(2))
    # Overwriting the same name must not damage it either.
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint({"model": {"w": torch.zeros(1000)}}, d / ck.checkpoint_name(1))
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


# ---------------------------------------------------------------- content hashes
import shutil  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

SHIPPED = Path(__file__).resolve().parents[2] / "checkpoints" / "cpu_tiny.pth"
# content_hash(model state dict) of checkpoints/cpu_tiny.pth as shipped (seed 0 of the CPU recipe
# that trains SGE's state, docs/results_state.md): the file must hold exactly those weights.
SHIPPED_MODEL_SHA256 = "5af33bd67c9ebf96966983116ad87de4846a9c811845c3fe7dac71983d3c20dc"


def flip_tensor_byte(path, tensor: torch.Tensor, at: int) -> None:
    """Flip one byte of ``tensor``'s data inside the torch file (where torch.load does not look)."""
    raw = bytearray(path.read_bytes())
    start = raw.find(tensor.numpy().tobytes())
    assert start > 0
    raw[start + at] ^= 0xFF
    path.write_bytes(bytes(raw))


def test_hash_is_stored_and_verified(tmp_path):
    w = torch.arange(1000, dtype=torch.float32)
    path = ck.save_checkpoint({"model": {"w": w}, "position": {"global_step": 1}}, tmp_path / "a.pth")
    ckpt = ck.load_checkpoint(path)
    assert ckpt[ck.HASH_KEY] == ck.content_hash(ckpt) and torch.equal(ckpt["model"]["w"], w)
    assert torch.load(path, weights_only=False)["model"]["w"][100] == 100.0
    flip_tensor_byte(path, w, 400)
    bad = torch.load(path, weights_only=False)["model"]["w"]
    assert not torch.equal(bad, w)   # torch itself loads the damaged tensor without complaint
    with pytest.raises(ck.CheckpointError, match=r"a.pth fails its content hash"):
        ck.load_checkpoint(path)


def test_hash_covers_names_dtypes_and_nested_arrays():
    import numpy as np

    a = {"model": {"x": torch.zeros(4), "y": torch.ones(4)}, "rng": [{"numpy": ("MT", np.arange(3))}]}
    h = ck.content_hash(a)
    assert ck.content_hash({"rng": a["rng"], "model": {"y": a["model"]["y"], "x": a["model"]["x"]}}) == h
    assert ck.content_hash({**a, "model": {"x": torch.ones(4), "y": torch.zeros(4)}}) != h
    assert ck.content_hash({**a, "model": {"x": torch.zeros(4, dtype=torch.float64), "y": torch.ones(4)}}) != h
    assert ck.content_hash({**a, "rng": [{"numpy": ("MT", np.arange(3) + 1)}]}) != h
    assert ck.content_hash({**a, ck.HASH_KEY: "whatever"}) == h


def test_non_finite_tensor_is_never_written(tmp_path):
    path = ck.checkpoint_dir(tmp_path) / ck.checkpoint_name(1)
    ck.save_checkpoint({"model": {"w": torch.ones(3)}}, path)
    before = path.read_bytes()
    state = {"model": {"w": torch.ones(3)}, "optimizer": {"state": {0: {"exp_avg": torch.tensor([1.0, float("nan")])}}}}
    with pytest.raises(ck.NonFiniteError, match=r"optimizer.state.0.exp_avg holds a non-finite value"):
        ck.save_checkpoint(state, path)
    assert path.read_bytes() == before and sorted(p.name for p in path.parent.iterdir()) == [path.name]


def test_loading_non_finite_weights_is_an_error(tmp_path):
    path = tmp_path / "nan.pth"
    ck.atomic_save({"model": {"head.weight": torch.tensor([float("inf")])}}, path)   # no hash, no check
    with pytest.warns(ck.CheckpointWarning), pytest.raises(ck.CheckpointError, match="nan.pth: model.head.weight"):
        ck.load_checkpoint(path)


def test_hashless_file_loads_with_a_warning(tmp_path):
    path = ck.atomic_save({"model": {"w": torch.ones(2)}}, tmp_path / "old.pth")
    with pytest.warns(ck.CheckpointWarning, match="old.pth carries no content hash"):
        assert torch.equal(ck.load_checkpoint(path)["model"]["w"], torch.ones(2))


def test_shipped_checkpoint_is_hashed_and_holds_the_shipped_weights():
    with warnings.catch_warnings():
        warnings.simplefilter("error", ck.CheckpointWarning)   # verified, not loaded blind
        ckpt = ck.load_checkpoint(SHIPPED)
    assert ck.HASH_KEY in ckpt
    assert ck.content_hash(ckpt["model"]) == SHIPPED_MODEL_SHA256


def test_zeroed_bytes_in_the_shipped_checkpoint_name_the_file(tmp_path):
    copy = tmp_path / "cpu_tiny_damaged.pth"
    shutil.copyfile(SHIPPED, copy)
    raw = bytearray(copy.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 200_000] = bytes(200_000)   # 200 KB zeroed inside the weights
    copy.write_bytes(bytes(raw))
    with pytest.raises(ck.CheckpointError, match=r"cpu_tiny_damaged.pth fails its content hash"):
        ck.load_checkpoint(copy)


def test_pruning_never_deletes_the_last_intact_checkpoint(tmp_path):
    d = ck.checkpoint_dir(tmp_path)
    for step in (1, 2, 3):
        ck.save_checkpoint({"model": {"w": torch.full((1000,), float(step))}}, d / ck.checkpoint_name(step))
    newest = d / ck.checkpoint_name(3)
    flip_tensor_byte(newest, torch.full((1000,), 3.0), 10)
    deleted = ck.prune_checkpoints(tmp_path, keep=1)
    # The damaged newest does not count: the intact step 2 stays, step 1 goes.
    assert [p.name for p in deleted] == [ck.checkpoint_name(1)]
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == [ck.checkpoint_name(2), ck.checkpoint_name(3)]
    path, ckpt, notes = ck.find_resumable(tmp_path)
    assert path.name == ck.checkpoint_name(2) and float(ckpt["model"]["w"][0]) == 2.0
    assert "skipping iter_0000003.pth" in notes[0] and "content hash" in notes[0]


def test_stale_temp_files_are_removed(tmp_path):
    d = ck.checkpoint_dir(tmp_path)
    d.mkdir(parents=True)
    (d / ".iter_0000009.pth.tmp-123").write_bytes(b"partial")
    (tmp_path / ".model_final.pth.tmp-77").write_bytes(b"partial")
    (d / "notes.txt").write_text("kept")
    removed = ck.remove_stale_temp_files(tmp_path)
    assert sorted(p.name for p in removed) == [".iter_0000009.pth.tmp-123", ".model_final.pth.tmp-77"]
    assert [p.name for p in d.iterdir()] == ["notes.txt"]


def test_an_encoder_type_mismatch_is_named(tmp_path):
    from sgetaichi.training.checkpoint import CheckpointError, check_encoder_type

    sge = {"config": {"model": {"encoder": {"type": "streaming"}}}}
    with pytest.raises(CheckpointError, match=r"sge\.pth.*model\.encoder\.type='streaming'.*'per_frame'"):
        check_encoder_type(sge, {"encoder": {"type": "per_frame"}}, tmp_path / "sge.pth")
    per_frame = {"config": {"model": {"encoder": {"type": "per_frame"}}}}
    with pytest.raises(CheckpointError, match="model.encoder.type='per_frame'"):
        check_encoder_type(per_frame, {"encoder": {"type": "streaming"}}, "pf.pth")
    check_encoder_type(sge, {"encoder": {"type": "streaming"}}, "ok.pth")   # same type: no error
    check_encoder_type({"model": {}}, {"encoder": {"type": "streaming"}}, "old.pth")   # no saved config
