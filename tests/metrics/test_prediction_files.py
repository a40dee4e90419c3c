"""The prediction file format and the ground-truth file iterator: round trips and bad files."""
import numpy as np
import pytest
import torch

from sgetaichi.metrics import load_prediction, prediction_path, save_prediction
from sgetaichi.metrics.gt_files import GTSample, list_samples, read_sample


def test_prediction_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    sem = rng.integers(0, 18, (5, 4, 3)).astype(np.uint8)
    inst = rng.integers(0, 70000, (5, 4, 3)).astype(np.int64)
    inst[0, 0, 0] = 70000
    p = save_prediction(prediction_path(tmp_path, "scene-1", "tok"), torch.from_numpy(sem), inst)
    assert p == tmp_path / "scene-1" / "tok.npz"
    s2, i2 = load_prediction(p)
    assert s2.dtype == np.uint8 and np.array_equal(s2, sem)
    assert i2.dtype == np.int32 and np.array_equal(i2, inst)      # > 65535: stored int32
    save_prediction(p, sem, inst % 100)
    assert load_prediction(p)[1].dtype == np.uint16
    assert sorted(x.name for x in p.parent.iterdir()) == ["tok.npz"]  # no temporary left behind


def test_bad_predictions(tmp_path):
    sem = np.zeros((2, 2, 2), np.uint8)
    with pytest.raises(ValueError, match="shape"):
        save_prediction(tmp_path / "a.npz", sem, np.zeros((2, 2, 1), np.int32))
    with pytest.raises(ValueError, match="negative"):
        save_prediction(tmp_path / "a.npz", sem, np.full((2, 2, 2), -1, np.int32))
    with pytest.raises(ValueError, match=r"\(X, Y, Z\)"):
        save_prediction(tmp_path / "a.npz", sem[0], sem[0])
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        load_prediction(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"\x00" * 10)
    with pytest.raises(ValueError, match="junk.npz"):
        load_prediction(tmp_path / "junk.npz")
    np.savez(tmp_path / "nokey.npz", semantics=sem)
    with pytest.raises(ValueError, match=r"nokey.npz lacks key\(s\) \['instances'\]"):
        load_prediction(tmp_path / "nokey.npz")
    np.savez(tmp_path / "float.npz", semantics=sem.astype(np.float32), instances=sem)
    with pytest.raises(ValueError, match="float.npz"):
        load_prediction(tmp_path / "float.npz")
    good = save_prediction(tmp_path / "good.npz", sem, sem)
    data = good.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.npz"):
        load_prediction(tmp_path / "cut.npz")


def _nusc_sample(tmp_path, labels=True, instances=True, inst_shape=(2, 2, 2)):
    d = tmp_path / "gts" / "scene-1" / "tok"
    d.mkdir(parents=True)
    z = np.zeros((2, 2, 2), np.uint8)
    if labels:
        np.savez(d / "labels.npz", semantics=z + 17, mask_lidar=z + 1, mask_camera=z)
    if instances:
        np.savez(d / "instances.npz", instances=np.zeros(inst_shape, np.uint16))
    return GTSample("scene-1", "tok", (d / "labels.npz", d / "instances.npz"))


def test_gt_reader_masks(tmp_path):
    s = _nusc_sample(tmp_path)
    assert list_samples("occ3d_nuscenes", tmp_path) == [s]
    assert not read_sample("occ3d_nuscenes", s, "camera").valid.any()
    assert read_sample("occ3d_nuscenes", s, "lidar").valid.all()
    assert read_sample("occ3d_nuscenes", s, "none").valid.all()
    with pytest.raises(ValueError, match="mask"):
        read_sample("occ3d_nuscenes", s, "radar")


def test_gt_reader_bad_files(tmp_path):
    s = _nusc_sample(tmp_path / "a", instances=False)
    with pytest.raises(FileNotFoundError, match="instances.npz"):
        read_sample("occ3d_nuscenes", s)
    s = _nusc_sample(tmp_path / "b", inst_shape=(2, 2, 1))
    with pytest.raises(ValueError, match="instances has shape"):
        read_sample("occ3d_nuscenes", s)
    s = _nusc_sample(tmp_path / "c")
    s.files[0].write_bytes(b"garbage")
    with pytest.raises(ValueError, match="labels.npz is corrupt"):
        read_sample("occ3d_nuscenes", s)
    with pytest.raises(FileNotFoundError, match="gts"):
        list_samples("occ3d_nuscenes", tmp_path / "nowhere")
    with pytest.raises(ValueError, match="needs a split"):
        list_samples("occ3d_waymo", tmp_path)
    with pytest.raises(ValueError, match="unknown ground-truth format"):
        list_samples("kitti", tmp_path)
    (tmp_path / "order.json").write_text("{broken")
    with pytest.raises(ValueError, match="order.json"):
        list_samples("occ3d_nuscenes", tmp_path / "a", order=tmp_path / "order.json")
