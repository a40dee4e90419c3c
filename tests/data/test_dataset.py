"""FrameDataset / ClipDataset / collate / build_dataset, on hand-made scenes written to disk."""
import inspect

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from sgetaichi.data import FRAME_KEYS, ClipDataset, DatasetError, build_dataset, collate
from sgetaichi.data.formats import write_nuscenes, write_waymo
from sgetaichi.data.lidar_depth import depth_map
from sgetaichi.data.transforms import apply_image, apply_intrinsics, plan_resize_crop
from sgetaichi.data.toy_scene import make_toy_scene

pytest.importorskip("nuscenes.nuscenes")


@pytest.fixture(scope="module")
def scenes():
    return [("train", make_toy_scene("scene-0001", 5, num_cars=2)), ("train", make_toy_scene("scene-0004", 2, seed=4)),
            ("val", make_toy_scene("scene-0002", 3, seed=1))]


@pytest.fixture(scope="module")
def nus_root(tmp_path_factory, scenes):
    root = str(tmp_path_factory.mktemp("nus"))
    write_nuscenes(scenes, root, "v1.0-mini")
    return root


@pytest.fixture(scope="module")
def frames(nus_root):
    return build_dataset("nuscenes", nus_root, "train", version="v1.0-mini", image_size=(24, 40))


def test_frame_item_contract(frames, scenes):
    assert len(frames) == 7
    assert frames.grid["shape"] == [20, 20, 8] and frames.grid["voxel_size"] == 0.8
    it = frames[3]
    assert tuple(it) == FRAME_KEYS
    assert it["images"].shape == (6, 3, 24, 40) and it["images"].dtype == torch.float32
    assert 0.0 <= it["images"].min() and it["images"].max() <= 1.0
    assert it["intrinsics"].shape == (6, 3, 3) and it["intrinsics"].dtype == torch.float32
    assert it["cam_to_ego"].shape == (6, 4, 4) and it["cam_to_ego"].dtype == torch.float32
    assert it["ego_to_global"].dtype == torch.float64 and it["ego_motion"].dtype == torch.float64
    assert it["lidar_depth"].shape == (6, 24, 40) and it["lidar_depth"].dtype == torch.float32
    for k in ("semantics", "instances"):
        assert it[k].shape == (20, 20, 8) and it[k].dtype == torch.int64
    for k in ("mask_camera", "mask_lidar"):
        assert it[k].dtype == torch.bool
    assert (it["scene"], it["scene_index"], it["frame_index"], it["is_first"]) == ("scene-0001", 0, 3, False)
    rec = scenes[0][1].frames[3]
    np.testing.assert_array_equal(it["semantics"].numpy(), rec.semantics)
    np.testing.assert_array_equal(it["instances"].numpy(), rec.instances)
    np.testing.assert_array_equal(it["mask_camera"].numpy(), rec.mask_camera.astype(bool))
    np.testing.assert_allclose(it["ego_to_global"].numpy(), rec.ego_to_global, atol=1e-12)


def test_ego_motion_composes_ego_poses(frames, scenes):
    recs = scenes[0][1].frames
    assert frames[0]["is_first"] and torch.equal(frames[0]["ego_motion"], torch.eye(4, dtype=torch.float64))
    assert frames[5]["is_first"] and frames[5]["scene_index"] == 1
    total = np.eye(4)
    for t in range(1, 5):
        m = frames[t]["ego_motion"].numpy()
        np.testing.assert_allclose(m, np.linalg.inv(recs[t].ego_to_global) @ recs[t - 1].ego_to_global, atol=1e-12)
        total = m @ total
    # chaining the per-frame motions maps frame 0's ego frame into frame 4's
    np.testing.assert_allclose(total, np.linalg.inv(recs[4].ego_to_global) @ recs[0].ego_to_global, atol=1e-9)
    p0 = np.array([3.0, -2.0, 1.0, 1.0])                  # a static world point seen from frame 0
    world = recs[0].ego_to_global @ p0
    np.testing.assert_allclose(total @ p0, np.linalg.inv(recs[4].ego_to_global) @ world, atol=1e-9)


def test_resize_crop_keeps_intrinsics_consistent():
    h, w = 60, 100
    img = np.zeros((h, w, 3), np.uint8)
    img[40:44, 70:74] = 255                                   # a bright block centred at (72, 42)
    k = np.array([[80.0, 0, 50], [0, 80.0, 30], [0, 0, 1]])
    plan = plan_resize_crop(w, h, (30, 40))                   # scale 0.5 then crop 50x30 -> 40x30
    out = apply_image(img, plan)
    assert out.shape == (30, 40, 3)
    k2 = apply_intrinsics(k, plan)
    # a camera ray hitting the block centre lands on the block in the new image too
    ray = np.linalg.inv(k) @ np.array([72.0, 42.0, 1.0])
    u, v, _ = k2 @ ray
    ys, xs = np.nonzero(out[..., 0] > 60)
    assert abs(xs.mean() + 0.5 - u) < 0.6 and abs(ys.mean() + 0.5 - v) < 0.6
    np.testing.assert_allclose(k2, [[40.0, 0, 20], [0, 40.0, 15], [0, 0, 1]])


def test_lidar_depth_matches_per_point_reference():
    rng = np.random.default_rng(0)
    pts = rng.uniform([-5, -5, -1], [30, 5, 3], (4000, 3))
    cam_to_ego = np.array([[0, 0, 1, 1.0], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]])
    k = np.array([[20.0, 0, 16], [0, 20.0, 12], [0, 0, 1]])
    d = depth_map(pts, cam_to_ego, k, 24, 32)
    ref = np.zeros((24, 32))
    e2c = np.linalg.inv(cam_to_ego)
    for p in pts:
        c = e2c[:3, :3] @ p + e2c[:3, 3]
        if c[2] <= 0.1:
            continue
        x, y = (k @ c)[:2] / c[2]
        u, v = int(np.floor(x)), int(np.floor(y))
        if 0 <= u < 32 and 0 <= v < 24 and (ref[v, u] == 0 or c[2] < ref[v, u]):
            ref[v, u] = c[2]
    assert (ref > 0).sum() > 100
    np.testing.assert_allclose(d, ref, rtol=1e-6)


def test_lidar_depth_in_item_projects_voxel_centres(frames, scenes):
    # the toy LiDAR returns are the occupied voxel centres: every depth pixel must be the camera-z of a
    # voxel centre projecting into that pixel (checks LiDAR file -> lidar_to_ego -> cam_to_ego -> resized K)
    rec, scene = scenes[0][1].frames[0], scenes[0][1]
    it = frames[0]
    axes = [scene.grid_range[d] + (np.arange(rec.semantics.shape[d]) + 0.5) * scene.voxel_size for d in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1)[(rec.semantics != 17) & (rec.mask_lidar > 0)]
    checked = 0
    for c in range(6):
        d = it["lidar_depth"][c].numpy()
        e2c = np.linalg.inv(it["cam_to_ego"][c].double().numpy())
        pc = centres @ e2c[:3, :3].T + e2c[:3, 3]
        uv = pc @ it["intrinsics"][c].double().numpy().T
        u, v = np.floor(uv[:, 0] / uv[:, 2]), np.floor(uv[:, 1] / uv[:, 2])
        for y, x in zip(*np.nonzero(d)):
            hit = (u == x) & (v == y) & (pc[:, 2] > 0)
            assert np.isclose(pc[hit, 2].min(), d[y, x], atol=1e-4), (c, y, x)
            checked += 1
    assert checked > 50


def test_clips_and_collate(frames):
    clips = ClipDataset(frames, clip_len=3)
    assert len(clips) == 3 and clips.skipped_scenes == ["scene-0004"] and clips.grid == frames.grid
    c = clips[1]
    assert c["images"].shape == (3, 6, 3, 24, 40) and c["semantics"].shape == (3, 20, 20, 8)
    assert c["frame_index"].tolist() == [1, 2, 3] and c["scene"] == "scene-0001"
    assert c["is_first"].tolist() == [False, False, False] and clips[0]["is_first"].tolist() == [True, False, False]
    assert len(c["sample_token"]) == 3
    b = collate([clips[0], clips[2]])
    assert b["images"].shape == (2, 3, 6, 3, 24, 40) and b["ego_motion"].shape == (2, 3, 4, 4)
    assert b["scene"] == ["scene-0001", "scene-0001"] and len(b["sample_token"]) == 2
    with pytest.raises(DatasetError, match="no scene has 9 frames"):
        ClipDataset(frames, clip_len=9)
    strided = ClipDataset(frames, clip_len=2, stride=2)
    assert [strided[i]["frame_index"].tolist() for i in range(len(strided))] == [[0, 1], [2, 3], [0, 1]]


def test_dataloader_with_workers(nus_root):
    ds = build_dataset("nuscenes", nus_root, "train", version="v1.0-mini", clip_len=2, lidar_depth=False)
    loader = DataLoader(ds, batch_size=2, num_workers=2, collate_fn=collate, shuffle=False)
    batches = list(loader)
    assert sum(b["images"].shape[0] for b in batches) == len(ds)
    assert batches[0]["images"].shape[1:3] == (2, 6)
    assert batches[0]["frame_index"].tolist() == [[0, 1], [1, 2]]


def test_streaming_order_and_scenes(frames):
    sc = frames.scenes()
    assert [s for s, _ in sc] == ["scene-0001", "scene-0004"] and sc[1][1] == [5, 6]
    loader = DataLoader(frames, batch_size=1, collate_fn=collate)
    firsts = [bool(b["is_first"][0]) for b in loader]
    assert firsts == [True, False, False, False, False, True, False]


def test_build_dataset_options_are_plain_keywords(nus_root, tmp_path, scenes):
    sig = inspect.signature(build_dataset)
    for name, p in list(sig.parameters.items())[2:]:
        assert p.default is not inspect.Parameter.empty, name
        assert p.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD, name
    cfg = {"split": "val", "image_size": [16, 24], "clip_len": 2, "version": "v1.0-mini", "lidar_depth": False}
    ds = build_dataset("nuscenes", nus_root, **cfg)
    assert len(ds) == 2 and ds[0]["images"].shape == (2, 6, 3, 16, 24)
    with pytest.raises(TypeError):
        build_dataset("nuscenes", nus_root, **{**cfg, "colour": "red"})
    with pytest.raises(ValueError, match="unknown dataset format"):
        build_dataset("kitti", nus_root)
    write_waymo(scenes, str(tmp_path / "w"))
    w = build_dataset("waymo", str(tmp_path / "w"), "train", image_size=(16, 24))
    assert len(w) == 7 and w[6]["images"].shape == (6, 3, 16, 24) and w.table.name == "occ3d_waymo"
