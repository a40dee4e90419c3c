"""Readers: the real Occ3D fixture, devkit vs info file, Waymo, and every bad input raising DatasetError."""
import json
import os
import shutil

import numpy as np
import pytest

from sgetaichi.data import DatasetError, Occ3DNuScenes, Occ3DWaymo, build_dataset
from sgetaichi.data.formats import write_nuscenes, write_waymo
from sgetaichi.data.frame_info import load_info
from sgetaichi.data.labels_io import read_instances, read_occ3d_labels, read_waymo_labels
from sgetaichi.data.toy_scene import make_toy_scene

from sgetaichi.data.nuscenes_infos import prepare_nuscenes as prepare

FIXTURE = os.path.join(os.path.dirname(__file__), "..", "fixtures", "occ3d_nusc_sample_labels.npz")
pytest.importorskip("nuscenes.nuscenes")


def test_real_occ3d_frame_reads_exactly():
    lab = read_occ3d_labels(FIXTURE, (200, 200, 16))
    with np.load(FIXTURE) as raw:
        for k in ("semantics", "mask_lidar", "mask_camera"):
            assert raw[k].dtype == np.uint8 and raw[k].shape == (200, 200, 16)
            np.testing.assert_array_equal(lab[k].astype(np.uint8), raw[k])
    assert lab["semantics"].dtype == np.uint8
    assert lab["mask_camera"].sum() == 100_520 and lab["mask_lidar"].sum() == 107_649
    # every camera-visible voxel is LiDAR-observed
    assert not (lab["mask_camera"] & ~lab["mask_lidar"]).any()


@pytest.fixture(scope="module")
def nus_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("nus"))
    write_nuscenes([("train", make_toy_scene("scene-0001", 4)), ("train", make_toy_scene("scene-0003", 2, seed=3)),
                    ("val", make_toy_scene("scene-0002", 3, seed=1))], root, "v1.0-mini")
    prepare(root, "v1.0-mini", os.path.join(root, "info_{split}.json"), quiet=True)
    return root


def _fresh_copy(src, dst):
    shutil.copytree(src, dst)
    return str(dst)


def test_devkit_and_info_file_agree(nus_root):
    a = Occ3DNuScenes(nus_root, "train", version="v1.0-mini")
    b = Occ3DNuScenes(nus_root, "train", info_file=os.path.join(nus_root, "info_train.json"))
    assert len(a) == len(b) == 6
    assert [f.scene for f in a.frames] == ["scene-0001"] * 4 + ["scene-0003"] * 2
    assert [f.scene_index for f in a.frames] == [0] * 4 + [1] * 2
    for fa, fb in zip(a.frames, b.frames):
        assert (fa.token, fa.prev, fa.next, fa.timestamp_us) == (fb.token, fb.prev, fb.next, fb.timestamp_us)
        assert fa.cam_names == fb.cam_names and fa.image_paths == fb.image_paths
        np.testing.assert_allclose(fa.cam_to_ego, fb.cam_to_ego, atol=1e-12)
        np.testing.assert_allclose(fa.intrinsics, fb.intrinsics)
        np.testing.assert_allclose(fa.ego_to_global, fb.ego_to_global, atol=1e-12)
        la, lb = a.load_labels(fa), b.load_labels(fb)
        for k in la:
            np.testing.assert_array_equal(la[k], lb[k])


def test_info_file_split_must_match(nus_root):
    with pytest.raises(DatasetError, match="split 'train', asked for 'val'"):
        Occ3DNuScenes(nus_root, "val", info_file=os.path.join(nus_root, "info_train.json"))


def test_waymo_reader(tmp_path):
    scene = make_toy_scene("seg-a", 3, class_table="occ3d_waymo", num_cameras=5)
    write_waymo([("train", scene)], str(tmp_path))
    r = Occ3DWaymo(str(tmp_path), "train")
    assert len(r) == 3 and len(r.frames[0].cam_names) == 5
    lab = r.load_labels(r.frames[2])
    np.testing.assert_array_equal(lab["semantics"], scene.frames[2].semantics)
    np.testing.assert_array_equal(lab["instances"], scene.frames[2].instances)
    np.testing.assert_array_equal(lab["mask_camera"], scene.frames[2].mask_camera.astype(bool) & lab["infov"])
    with pytest.raises(DatasetError, match="waymo_infos_val.json: info file not found"):
        Occ3DWaymo(str(tmp_path), "val")


# ---------------------------------------------------------------- bad input
def _npz_path(root):
    r = Occ3DNuScenes(root, "train", info_file=os.path.join(root, "info_train.json"))
    return r, r.frames[1]


def test_missing_image(nus_root, tmp_path):
    root = _fresh_copy(nus_root, tmp_path / "d")
    ds = build_dataset("nuscenes", root, "train", info_file=os.path.join(root, "info_train.json"))
    os.remove(ds.frames[1].image_paths[2])
    with pytest.raises(DatasetError, match=r"CAM_FRONT_LEFT.*\.jpg: image file not found"):
        ds[1]
    with open(ds.frames[2].image_paths[0], "wb") as fh:
        fh.write(b"not a jpeg")
    with pytest.raises(DatasetError, match="corrupt or not an image"):
        ds[2]


def test_truncated_image_is_an_error_naming_the_file(nus_root, tmp_path, capfd):
    """A JPEG cut short once decoded with grey rows and only libjpeg's "Premature end of JPEG file"."""
    import cv2

    root = _fresh_copy(nus_root, tmp_path / "d")
    ds = build_dataset("nuscenes", root, "train", info_file=os.path.join(root, "info_train.json"))
    path = ds.frames[1].image_paths[3]
    data = open(path, "rb").read()
    with open(path, "wb") as fh:
        fh.write(data[: len(data) * 2 // 3])
    assert cv2.imread(path) is not None            # what the reader used: a picture, grey where data stops
    capfd.readouterr()
    with pytest.raises(DatasetError, match=rf"{path}: JPEG file is truncated"):
        ds[1]
    assert "Premature end of JPEG" not in capfd.readouterr().err      # caught before libjpeg decodes it
    png = os.path.join(root, "x.png")
    cv2.imwrite(png, np.zeros((8, 8, 3), np.uint8))
    data = open(png, "rb").read()
    with open(png, "wb") as fh:
        fh.write(data[:-12])
    from sgetaichi.data.sensor_io import read_image

    with pytest.raises(DatasetError, match=r"x.png: PNG file is truncated"):
        read_image(png)
    ds[2]                                                               # intact frames still read


def test_truncated_and_corrupt_npz(nus_root, tmp_path):
    root = _fresh_copy(nus_root, tmp_path / "d")
    r, f = _npz_path(root)
    data = open(f.labels_path, "rb").read()
    with open(f.labels_path, "wb") as fh:
        fh.write(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"labels.npz: corrupt or truncated npz"):
        r.load_labels(f)
    with open(f.instances_path, "wb") as fh:
        fh.write(os.urandom(300))
    with pytest.raises(DatasetError, match=r"instances.npz: corrupt or truncated npz"):
        read_instances(f.instances_path)
    os.remove(f.instances_path)
    with pytest.raises(DatasetError, match="label file not found"):
        read_instances(f.instances_path)


def test_wrong_shape_dtype_key(tmp_path):
    p = str(tmp_path / "labels.npz")
    good = {"semantics": np.zeros((4, 4, 2), np.uint8), "mask_lidar": np.ones((4, 4, 2), np.uint8),
            "mask_camera": np.ones((4, 4, 2), np.uint8)}
    np.savez(p, **good)
    assert read_occ3d_labels(p, (4, 4, 2))["mask_lidar"].all()
    with pytest.raises(DatasetError, match=r"'semantics' has shape \(4, 4, 2\), expected \(200, 200, 16\)"):
        read_occ3d_labels(p, (200, 200, 16))
    np.savez(p, **{**good, "mask_camera": np.ones((4, 4, 3), np.uint8)})
    with pytest.raises(DatasetError, match="'mask_camera' has shape"):
        read_occ3d_labels(p)
    np.savez(p, **{**good, "semantics": np.zeros((4, 4, 2), np.float32)})
    with pytest.raises(DatasetError, match="'semantics' has dtype float32"):
        read_occ3d_labels(p)
    np.savez(p, **{**good, "semantics": np.full((4, 4, 2), 30, np.uint8)})
    with pytest.raises(DatasetError, match="class id 30 >= 18"):
        read_occ3d_labels(p)
    np.savez(p, **{**good, "mask_lidar": np.full((4, 4, 2), 3, np.uint8)})
    with pytest.raises(DatasetError, match="'mask_lidar' must hold 0/1"):
        read_occ3d_labels(p)
    np.savez(p, semantics=good["semantics"], mask_lidar=good["mask_lidar"])
    with pytest.raises(DatasetError, match=r"missing key\(s\) \['mask_camera'\]"):
        read_occ3d_labels(p)
    np.savez(p, semantics=good["semantics"], instances=np.zeros((4, 4, 2), np.int32) - 1,
             mask_lidar=good["mask_lidar"], mask_camera=good["mask_camera"], infov=good["mask_camera"])
    with pytest.raises(DatasetError, match="negative id"):
        read_waymo_labels(p)


def _edit_json(path, fn):
    with open(path) as fh:
        t = json.load(fh)
    fn(t)
    with open(path, "w") as fh:
        json.dump(t, fh)


def test_broken_chain_devkit(nus_root, tmp_path):
    root = _fresh_copy(nus_root, tmp_path / "d")
    r = Occ3DNuScenes(root, "train", version="v1.0-mini")
    victim = r.frames[2].token

    def cut(samples):
        for s in samples:
            if s["token"] == victim:
                s["prev"] = ""
    _edit_json(os.path.join(root, "v1.0-mini", "sample.json"), cut)
    with pytest.raises(DatasetError, match=f"scene scene-0001, sample {victim}.*broken prev/next chain"):
        Occ3DNuScenes(root, "train", version="v1.0-mini")


def test_broken_chain_info_file(nus_root, tmp_path):
    p = str(tmp_path / "info.json")
    shutil.copy(os.path.join(nus_root, "info_train.json"), p)
    _edit_json(p, lambda t: t["scenes"][0]["frames"][1].__setitem__("next", "deadbeef"))
    with pytest.raises(DatasetError, match="scene scene-0001, sample .* broken prev/next chain: next is 'deadbeef'"):
        load_info(p, nus_root)
    shutil.copy(os.path.join(nus_root, "info_train.json"), p)
    _edit_json(p, lambda t: t["scenes"][0]["frames"].pop(2))
    with pytest.raises(DatasetError, match="broken prev/next chain"):
        load_info(p, nus_root)


def test_non_finite_and_non_rigid_poses(nus_root, tmp_path):
    root = _fresh_copy(nus_root, tmp_path / "d")
    path = os.path.join(root, "v1.0-mini", "ego_pose.json")
    _edit_json(path, lambda t: t[5].__setitem__("translation", [float("nan"), 0.0, 0.0]))
    with pytest.raises(DatasetError, match="ego_pose: translation must be 3 finite numbers"):
        Occ3DNuScenes(root, "train", version="v1.0-mini")
    shutil.copy(os.path.join(nus_root, "v1.0-mini", "ego_pose.json"), path)
    _edit_json(path, lambda t: t[3].__setitem__("rotation", [2.0, 0.0, 0.0, 0.0]))
    with pytest.raises(DatasetError, match="norm 2.000000, not 1 .non-rigid pose"):
        Occ3DNuScenes(root, "train", version="v1.0-mini")
    p = str(tmp_path / "info.json")
    shutil.copy(os.path.join(nus_root, "info_train.json"), p)
    _edit_json(p, lambda t: t["scenes"][0]["frames"][0]["ego_to_global"][0].__setitem__(0, 1.5))
    with pytest.raises(DatasetError, match="ego_to_global: transform is not rigid"):
        load_info(p, nus_root)
    shutil.copy(os.path.join(nus_root, "info_train.json"), p)
    _edit_json(p, lambda t: t["scenes"][0]["frames"][1]["cameras"][0]["cam_to_ego"][2].__setitem__(3, float("inf")))
    with pytest.raises(DatasetError, match="CAM_FRONT cam_to_ego: transform holds non-finite"):
        load_info(p, nus_root)


def test_missing_instances_is_an_error_unless_allowed(nus_root, tmp_path):
    root = _fresh_copy(nus_root, tmp_path / "d")
    f = Occ3DNuScenes(root, "train", version="v1.0-mini").frames[0]
    os.remove(os.path.join(root, "gts", f.scene, f.token, "instances.npz"))
    r = Occ3DNuScenes(root, "train", version="v1.0-mini")
    with pytest.raises(DatasetError, match="no instances.npz.*prepare_nuscenes"):
        r.load_labels(r.frames[0])
    r = Occ3DNuScenes(root, "train", version="v1.0-mini", require_instances=False)
    assert not r.load_labels(r.frames[0])["instances"].any()
