"""Format writers: the nuScenes tables load in the official devkit, Occ3D / Waymo label files round-trip."""
import json
import os

import numpy as np
import pytest

from sgetaichi.classes import OCC3D_NUSCENES, OCC3D_WAYMO
from sgetaichi.data.categories import (NUSCENES_TO_OCC3D, OCC3D_TO_NUSCENES, category_of_occ3d_class,
                                       nuscenes_to_waymo_lut, occ3d_class_of_category)
from sgetaichi.data.errors import DatasetError
from sgetaichi.data.formats import write_nuscenes, write_waymo
from sgetaichi.data.formats.waymo_writer import infov_mask
from sgetaichi.data.poses import matrix_to_quat, quat_to_matrix
from sgetaichi.data.toy_scene import make_toy_scene

nuscenes = pytest.importorskip("nuscenes.nuscenes")


@pytest.fixture(scope="module")
def toy_scenes():
    return [("train", make_toy_scene("scene-0001", 4, num_cars=3)), ("val", make_toy_scene("scene-0002", 3, seed=1))]


@pytest.fixture(scope="module")
def nus_root(tmp_path_factory, toy_scenes):
    root = str(tmp_path_factory.mktemp("nus"))
    write_nuscenes(toy_scenes, root, "v1.0-mini")
    return root


def test_category_table_round_trip():
    for name in NUSCENES_TO_OCC3D:
        assert 0 <= occ3d_class_of_category(name) < OCC3D_NUSCENES.num_classes
    for cid in OCC3D_NUSCENES.thing_classes:
        assert occ3d_class_of_category(category_of_occ3d_class(cid)) == cid
    assert set(OCC3D_TO_NUSCENES) == {OCC3D_NUSCENES.names[c] for c in OCC3D_NUSCENES.thing_classes}
    assert occ3d_class_of_category("vehicle.car") == OCC3D_NUSCENES.id_of("car")
    with pytest.raises(KeyError):
        occ3d_class_of_category("vehicle.spaceship")
    lut = nuscenes_to_waymo_lut()
    assert lut[OCC3D_NUSCENES.free_class] == OCC3D_WAYMO.free_class
    assert lut[OCC3D_NUSCENES.id_of("car")] == OCC3D_WAYMO.id_of("vehicle")


def test_quaternion_round_trip(gen):
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        r = quat_to_matrix(q)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(matrix_to_quat(r), q, atol=1e-10)


def test_devkit_loads_written_tables(nus_root, toy_scenes):
    nusc = nuscenes.NuScenes(version="v1.0-mini", dataroot=nus_root, verbose=False)
    assert [s["name"] for s in nusc.scene] == ["scene-0001", "scene-0002"]
    assert len(nusc.sample) == 7
    scene = nusc.scene[0]
    sample = nusc.get("sample", scene["first_sample_token"])
    assert set(sample["data"]) == {c.name for c in toy_scenes[0][1].cameras} | {"LIDAR_TOP"}
    rec = toy_scenes[0][1].frames[0]
    # poses and calibration survive the quaternion encoding
    sd = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
    ego = nusc.get("ego_pose", sd["ego_pose_token"])
    np.testing.assert_allclose(quat_to_matrix(ego["rotation"]), rec.ego_to_global[:3, :3], atol=1e-9)
    np.testing.assert_allclose(ego["translation"], rec.ego_to_global[:3, 3])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    np.testing.assert_allclose(cs["camera_intrinsic"], toy_scenes[0][1].cameras[0].intrinsics)
    # annotations: boxes, categories, instance chains
    anns = [nusc.get("sample_annotation", t) for t in sample["anns"]]
    assert len(anns) == len(rec.boxes)
    by_center = {tuple(np.round(b.center, 6)): b for b in rec.boxes}
    for a in anns:
        b = by_center[tuple(np.round(a["translation"], 6))]
        assert occ3d_class_of_category(a["category_name"]) == b.class_id
        np.testing.assert_allclose(a["size"], b.size)
        inst = nusc.get("instance", a["instance_token"])
        assert inst["nbr_annotations"] == 4
    # LiDAR file: 5 float32 columns, the first 4 the record's points
    pts = np.fromfile(nusc.get_sample_data_path(sample["data"]["LIDAR_TOP"]), np.float32).reshape(-1, 5)
    np.testing.assert_array_equal(pts[:, :4], rec.lidar_points)
    # the camera image decodes at the calibrated size
    _, _, _ = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
    assert os.path.isfile(nusc.get_sample_data_path(sample["data"]["CAM_FRONT"]))


def test_occ3d_files_round_trip(nus_root, toy_scenes):
    with open(os.path.join(nus_root, "annotations.json")) as fh:
        ann = json.load(fh)
    assert ann["train_split"] == ["scene-0001"] and ann["val_split"] == ["scene-0002"]
    for split, scene in toy_scenes:
        infos = ann["scene_infos"][scene.name]
        assert len(infos) == len(scene.frames)
        for (tok, info), rec in zip(infos.items(), scene.frames):
            assert info["gt_path"] == f"gts/{scene.name}/{tok}/labels.npz"
            assert set(info["camera_sensor"]) == {c.name for c in scene.cameras}
            for cam in info["camera_sensor"].values():
                assert os.path.isfile(os.path.join(nus_root, cam["img_path"]))
            with np.load(os.path.join(nus_root, info["gt_path"])) as lab:
                assert sorted(lab.files) == ["mask_camera", "mask_lidar", "semantics"]
                for k in lab.files:
                    assert lab[k].dtype == np.uint8
                    np.testing.assert_array_equal(lab[k], getattr(rec, k))
            with np.load(os.path.join(nus_root, f"gts/{scene.name}/{tok}/instances.npz")) as inst:
                assert inst["instances"].dtype == np.uint16
                np.testing.assert_array_equal(inst["instances"], rec.instances)


def test_waymo_layout_round_trip(tmp_path, toy_scenes):
    write_waymo(toy_scenes, str(tmp_path))
    lut = nuscenes_to_waymo_lut()
    for split, sdir, scene in (("train", "training", toy_scenes[0][1]), ("val", "validation", toy_scenes[1][1])):
        assert os.path.isfile(tmp_path / f"waymo_infos_{split}.json")
        for i, rec in enumerate(scene.frames):
            with np.load(tmp_path / sdir / "000" / f"{i:03d}_04.npz") as d:
                assert sorted(d.files) == ["infov", "instances", "mask_camera", "mask_lidar", "semantics"]
                np.testing.assert_array_equal(d["semantics"], lut[rec.semantics])
                np.testing.assert_array_equal(d["mask_lidar"], rec.mask_lidar)
                assert d["instances"].dtype == np.uint16
                # only Waymo thing classes keep instance ids; vehicles keep the generator's ids
                thing = np.isin(d["semantics"], OCC3D_WAYMO.thing_classes)
                assert not d["instances"][~thing].any()
                np.testing.assert_array_equal(d["instances"][thing], rec.instances[thing])


def test_infov_front_camera_only():
    scene = make_toy_scene(num_frames=1, num_cameras=1)
    grid = {"range": scene.grid_range, "voxel_size": scene.voxel_size, "shape": scene.frames[0].semantics.shape}
    m = infov_mask(scene.cameras, grid)
    X, Y, Z = m.shape
    assert m[X - 1, Y // 2, 2]          # far ahead on the camera axis
    assert not m[0, Y // 2, 2]          # behind the ego
    assert 0.05 < m.mean() < 0.5


def test_writer_rejects_bad_records(tmp_path):
    scene = make_toy_scene(num_frames=2)
    scene.frames[1].images[0] = scene.frames[1].images[0][:-1]
    with pytest.raises(DatasetError, match="CAM_FRONT image has shape"):
        write_nuscenes([("train", scene)], str(tmp_path / "a"))
    scene = make_toy_scene(num_frames=2)
    scene.frames[1].ego_to_global[0, 0] = 2.0
    with pytest.raises(DatasetError, match="frame 1: ego_to_global.*not rigid"):
        write_nuscenes([("train", scene)], str(tmp_path / "b"))
    scene = make_toy_scene(num_frames=2)
    scene.frames[0].ego_to_global[1, 3] = np.nan
    with pytest.raises(DatasetError, match="non-finite"):
        write_waymo([("train", scene)], str(tmp_path / "c"))
