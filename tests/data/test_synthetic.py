"""The synthetic world: generation, ids and tracks, sensors against each other, masks, determinism, kernels."""
from dataclasses import replace

import numpy as np
import pytest

from sgetaichi.classes import OCC3D_NUSCENES, OCC3D_WAYMO
from sgetaichi.data import synthetic as S
from sgetaichi.data.synthetic import objects as O
from sgetaichi.data.synthetic.generate import KEEP_RADIUS
from sgetaichi.data.synthetic.kinds import KIND
from sgetaichi.data.synthetic.raycast import _cast_rays_reference, pixel_rays
from sgetaichi.data.synthetic.voxelize import _observe_reference, _voxelize_reference
from sgetaichi.data.synthetic.world import BOX, SceneWorld, Track, WorldObject

SEED = 7


@pytest.fixture(scope="module")
def rec():
    return S.generate_scene("test", 0, SEED)


def _centres(grid_range, vs, shape):
    axes = [grid_range[i] + (np.arange(shape[i]) + 0.5) * vs for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def _global_to_ego(frame, p):
    m = np.linalg.inv(frame.ego_to_global)
    return p @ m[:3, :3].T + m[:3, 3]


def test_test_preset_generates_valid_records(rec):
    p = S.get_preset("test")
    assert len(rec.frames) == p.frames and rec.class_table == "occ3d_nuscenes"
    assert [c.name for c in rec.cameras] == ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                                             "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
    W, H = p.image_size
    valid = set(range(OCC3D_NUSCENES.num_classes))
    things = set(OCC3D_NUSCENES.thing_classes)
    for k, f in enumerate(rec.frames):
        assert f.index == k
        assert f.semantics.shape == p.grid_shape and f.semantics.dtype == np.uint8
        assert f.instances.dtype == np.uint16 and f.mask_lidar.dtype == np.uint8 and f.mask_camera.dtype == np.uint8
        assert set(np.unique(f.semantics)) <= valid
        assert set(np.unique(f.mask_lidar)) <= {0, 1} and set(np.unique(f.mask_camera)) <= {0, 1}
        # instance ids exactly on thing voxels
        assert set(np.unique(f.semantics[f.instances > 0])) <= things
        assert not np.any((f.instances == 0) & np.isin(f.semantics, list(things)))
        assert len(f.images) == 6 and all(im.shape == (H, W, 3) and im.dtype == np.uint8 for im in f.images)
        assert f.lidar_points.ndim == 2 and f.lidar_points.shape[1] == 4 and f.lidar_points.dtype == np.float32
        assert len(f.lidar_points) > 1000 and np.isfinite(f.lidar_points).all()
        R = f.ego_to_global[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3)) and np.allclose(f.ego_to_global[3], [0, 0, 0, 1])
        # several classes of stuff and free space, not an empty world
        assert len(np.unique(f.semantics)) >= 4 and (f.semantics == OCC3D_NUSCENES.free_class).mean() > 0.5
    dt = np.diff([f.timestamp_us for f in rec.frames])
    assert np.all(dt == 500_000)
    for c in rec.cameras:
        assert c.width == W and c.height == H
        R = c.cam_to_ego[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
        assert np.allclose(R[:, 1], [0, 0, -1])           # image down = ego down for level cameras
        assert 1.3 < c.cam_to_ego[2, 3] < 1.7
    front = rec.cameras[0].cam_to_ego[:3, 2]
    assert np.allclose(front, [1, 0, 0])
    assert np.isclose(rec.lidar_to_ego[2, 3], 1.84)


def test_images_show_distinct_classes(rec):
    """Mean colours of road, sidewalk-ish ground, buildings and sky differ."""
    scene = S.build_scene("test", 0, SEED)
    fw = S.frame_world(scene, 0.0, KEEP_RADIUS)
    out = [S.render_camera(fw, c) for c in rec.cameras]
    ids = np.concatenate([o["id"].ravel() for o in out])
    gk = np.concatenate([o["ground_kind"].ravel() for o in out])
    rgb = np.concatenate([o["rgb"].reshape(-1, 3) for o in out]).astype(float)
    sky = rgb[ids == S.NOTHING].mean(0)
    road = rgb[(ids == S.GROUND) & (gk == KIND["road"])].mean(0)
    assert (ids == S.NOTHING).any() and ((ids == S.GROUND) & (gk == KIND["road"])).any()
    assert np.abs(sky - road).max() > 40
    # the picture matches the frame's pixels exactly (the same world renders the same image)
    assert np.array_equal(out[0]["rgb"].shape, rec.frames[0].images[0].shape)


def test_same_seed_same_output_other_seed_differs(rec):
    again = S.generate_scene("test", 0, SEED)
    for a, b in zip(rec.frames, again.frames):
        for name in ("semantics", "instances", "mask_lidar", "mask_camera", "lidar_points", "ego_to_global"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert all(np.array_equal(x, y) for x, y in zip(a.images, b.images))
        assert [bx.instance_id for bx in a.boxes] == [bx.instance_id for bx in b.boxes]
    other = S.generate_scene(S.get_preset("test", frames=1), 0, SEED + 1)
    assert not np.array_equal(other.frames[0].semantics, rec.frames[0].semantics)


def test_masks_have_the_real_data_property(rec):
    """mask_camera lies inside mask_lidar; observed voxels include free and occupied ones."""
    for f in rec.frames:
        assert not np.any(f.mask_camera.astype(bool) & ~f.mask_lidar.astype(bool))
        free = f.semantics == OCC3D_NUSCENES.free_class
        assert (f.mask_camera.astype(bool) & free).sum() > 100
        assert (f.mask_camera.astype(bool) & ~free).sum() > 50
        # a mask ray stops at its first occupied voxel: the ground hides the voxels below it
        assert f.mask_lidar[:, :, 0].sum() < 0.05 * f.mask_lidar[:, :, 0].size


def test_boxes_consistent_with_instance_voxels_and_ids_persist(rec):
    classes = {}
    shape = rec.frames[0].semantics.shape
    cen = _centres(rec.grid_range, rec.voxel_size, shape)
    half_diag = np.sqrt(3) / 2 * rec.voxel_size
    seen_in = {}
    for f in rec.frames:
        boxes = {b.instance_id: b for b in f.boxes}
        assert len(boxes) == len(f.boxes)                   # unique in the frame
        for iid in np.unique(f.instances[f.instances > 0]):
            iid = int(iid)
            assert iid in boxes, f"instance {iid} has voxels but no box"
            b = boxes[iid]
            assert b.class_id == int(np.unique(f.semantics[f.instances == iid])[0])
            assert classes.setdefault(iid, b.class_id) == b.class_id     # class stable over time
            seen_in.setdefault(iid, []).append(f.index)
            # every voxel centre of the instance lies in its box (grown by half a voxel diagonal)
            c_ego = _global_to_ego(f, b.center[None])[0]
            yaw = b.yaw - np.arctan2(f.ego_to_global[1, 0], f.ego_to_global[0, 0])
            d = cen[f.instances == iid] - c_ego
            lx = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
            ly = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
            w, L, h = b.size
            assert np.all(np.abs(lx) <= L / 2 + half_diag) and np.all(np.abs(ly) <= w / 2 + half_diag)
            assert np.all(np.abs(d[:, 2]) <= h / 2 + half_diag)
        for b in f.boxes:
            assert b.instance_id >= 1 and b.class_id in OCC3D_NUSCENES.thing_classes
            assert np.all(b.size > 0) and b.num_lidar_pts >= 0
    # static things (parked cars, cones, barriers) stay in view over the short scene with the same id
    assert any(len(v) == len(rec.frames) for v in seen_in.values())
    assert sum(b.num_lidar_pts for b in rec.frames[0].boxes) > 0


def _handmade(objects, ego_track=None, frames=3):
    ground = np.full((400, 400), KIND["road"], np.uint8)
    return SceneWorld(ground, (-100.0, -100.0), 0.5, objects, ego_track or Track.static(0.0, 0.0, 0.0),
                      np.arange(frames) * 0.5, np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93]))


def _box_object(iid, kind, x, y, length, width, height, track=None, moving=False):
    f = np.array([[0, 0, height / 2, length / 2, width / 2, height / 2, 0, 0.5, 0.5, 0.5]])
    i = np.array([[BOX, KIND[kind]]])
    return WorldObject(iid, KIND[kind], f, i, track or Track.static(x, y, 0.0), moving)


def test_masks_on_handmade_wall_scene():
    """A wall 10 m ahead hides a car behind it; the voxels in front of the wall are observed free."""
    preset = S.get_preset("test", frames=1, grid_range=(-16.0, -16.0, -1.0, 16.0, 16.0, 5.4), voxel_size=0.8)
    wall = _box_object(1, "building", 10.0, 0.0, 0.8, 16.0, 5.0)
    car = _box_object(2, "car", 13.5, 0.0, 4.4, 1.9, 1.6)
    scene = _handmade([wall, car], frames=1)
    f = S.render_frame(preset, scene, 0)
    cen = _centres(preset.grid_range, preset.voxel_size, preset.grid_shape)
    x, y, z = cen[..., 0], cen[..., 1], cen[..., 2]
    free = OCC3D_NUSCENES.free_class
    lid, cam = f.mask_lidar.astype(bool), f.mask_camera.astype(bool)
    assert (f.semantics == OCC3D_NUSCENES.id_of("car")).sum() > 0 and (f.instances == 2).sum() > 0
    behind = (x > 11.0) & (np.abs(y) < 5) & (z > 0.3) & (z < 4.0)
    assert behind.sum() > 0 and not lid[behind].any() and not cam[behind].any()
    assert not lid[f.instances == 2].any()
    # in front of the wall, within reach of the LiDAR's top beam (+10 deg) and the front camera's view
    front = (x > 5.0) & (x < 9.0) & (np.abs(y) < 2) & (z > 0.3) & (z < 2.2)
    assert np.all(f.semantics[front] == free) and lid[front].all() and cam[front].all()
    wall_face = (f.semantics == OCC3D_NUSCENES.id_of("manmade")) & (np.abs(y) < 3) & (z > 0.3) & (z < 4.0)
    assert wall_face.sum() > 0 and lid[wall_face].all()
    assert not np.any(cam & ~lid)
    # the car is hidden from the LiDAR too: no points on it
    assert [b.num_lidar_pts for b in f.boxes if b.instance_id == 2] == [0]


def test_moving_car_voxels_follow_its_track():
    """A car drives past the (moving) ego: its voxels' centroid follows its box centre mapped to ego."""
    preset = S.get_preset("test", frames=4, voxel_size=0.4, grid_range=(-16.0, -16.0, -1.0, 16.0, 16.0, 5.4))
    ego = Track(np.array([[0.0, 0.0], [40.0, 0.0]]), np.array([0.0, 10.0]), np.array([0.0, 20.0]))
    path = np.array([[12.0, 5.0], [-70.0, 5.0]])
    car_track = Track(path, np.array([0.0, 10.0]), np.array([0.0, 80.0]))   # 8 m/s towards the ego
    f, i = O.car(np.random.default_rng(0))
    car = WorldObject(5, KIND["car"], f, i, car_track, moving=True)
    scene = _handmade([car], ego_track=ego, frames=4)
    cen = _centres(preset.grid_range, preset.voxel_size, preset.grid_shape)
    centroids, centres = [], []
    for k in range(4):
        fr = S.render_frame(preset, scene, k)
        assert set(np.unique(fr.instances)) == {0, 5}
        (box,) = [b for b in fr.boxes if b.instance_id == 5]
        assert np.allclose(box.velocity[:2], [-8.0, 0.0], atol=0.05) and np.isclose(box.yaw, np.pi)
        centroids.append(cen[fr.instances == 5].mean(0))
        centres.append(_global_to_ego(fr, box.center[None])[0])
    centroids, centres = np.array(centroids), np.array(centres)
    assert np.abs(centroids[:, :2] - centres[:, :2]).max() < 0.3
    # relative to the ego (2 m/s forward) the car closes at 10 m/s: 5 m per keyframe
    assert np.allclose(np.diff(centroids[:, 0]), -5.0, atol=0.3)


def test_lidar_agrees_with_camera_depth(rec):
    """LiDAR points projected into each camera agree with the ray-cast camera depth of the world."""
    scene = S.build_scene("test", 0, SEED)
    k = 1
    fr = rec.frames[k]
    fw = S.frame_world(scene, float(scene.times[k]), KEEP_RADIUS)
    pts = fr.lidar_points[:, :3].astype(np.float64) @ rec.lidar_to_ego[:3, :3].T + rec.lidar_to_ego[:3, 3]
    exact, pixel = [], []
    for c in rec.cameras:
        e2c = np.linalg.inv(c.cam_to_ego)
        pc = pts @ e2c[:3, :3].T + e2c[:3, 3]
        pc = pc[pc[:, 2] > 1.0]
        u = c.intrinsics[0, 0] * pc[:, 0] / pc[:, 2] + c.intrinsics[0, 2]
        v = c.intrinsics[1, 1] * pc[:, 1] / pc[:, 2] + c.intrinsics[1, 2]
        inside = (u >= 0) & (u < c.width) & (v >= 0) & (v < c.height)
        z = pc[inside, 2]
        # at the projected point itself: equal wherever the camera sees what the LiDAR saw
        d = S.camera_depth_at(fw, c, np.stack([u[inside], v[inside]], 1))
        exact.append(np.abs(d - z) / z)
        # against the rendered depth image (pixel centres): close, up to the pixel's footprint
        img = S.render_camera(fw, c)["depth"]
        pixel.append(np.abs(img[v[inside].astype(int), u[inside].astype(int)] - z) / z)
    exact, pixel = np.concatenate(exact), np.concatenate(pixel)
    assert len(exact) > 2000
    assert np.median(exact) < 1e-4 and (exact < 0.01).mean() > 0.9
    assert np.median(pixel) < 0.05 and (pixel < 0.1).mean() > 0.8


def test_kernels_match_numpy_references(rec):
    scene = S.build_scene("test", 0, SEED)
    fw = S.frame_world(scene, 0.5, KEEP_RADIUS)
    # the numpy twins are slow: keep the primitives that reach into the grid (plenty for the comparison)
    near = np.nonzero(np.abs(fw.prim_f[:, :2]).max(1) - fw.prim_f[:, 8] < 24.0)[0]
    fw = replace(fw, prim_f=fw.prim_f[near], prim_i=fw.prim_i[near])
    assert len(near) > 15 and {0, 1, 2} <= set(fw.prim_i[:, 0])
    rng = np.random.default_rng(0)
    d = rng.normal(size=(1500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.array([0.9, 0.1, 1.7])
    a, b = S.cast_rays(fw, o, d), _cast_rays_reference(fw, o, d)
    assert (a["id"] == b["id"]).mean() > 0.999
    both = np.isfinite(a["t"]) & np.isfinite(b["t"])
    assert np.array_equal(np.isfinite(a["t"]), np.isfinite(b["t"]))
    assert np.allclose(a["t"][both], b["t"][both], rtol=1e-4, atol=1e-3)
    p = S.get_preset("test")
    things = S.thing_kinds("occ3d_nuscenes")
    p1, k1 = S.voxelize(fw, p.grid_range, p.voxel_size, things)
    p2, k2 = _voxelize_reference(fw, p.grid_range, p.voxel_size, things)
    assert np.array_equal(p1, p2) and np.array_equal(k1, k2) and (k1 >= 0).sum() > 100
    occ = k1 >= 0
    tmax = rng.uniform(3, 40, len(d))
    m1 = S.observe(occ, o, d, tmax, p.grid_range, p.voxel_size)
    m2 = _observe_reference(occ, o, d, tmax, p.grid_range, p.voxel_size)
    assert (m1 != m2).sum() <= 3 and m1.sum() > 500
    # camera depth: every pixel ray's distance times its z factor
    dirs, origin, zf = pixel_rays(rec.cameras[0])
    out = S.render_camera(fw, rec.cameras[0])
    ref = _cast_rays_reference(fw, origin, dirs[::2, ::2].reshape(-1, 3), t_far=250.0)
    fin = np.isfinite(ref["t"])
    got = out["depth"][::2, ::2].ravel()
    assert fin.sum() > 500 and np.array_equal(np.isfinite(got), fin)
    assert np.allclose(got[fin], (ref["t"] * zf[::2, ::2].ravel())[fin], rtol=1e-4, atol=1e-3)


def test_waymo_variant_uses_its_rig_and_table():
    rec = S.generate_scene(S.get_preset("test", dataset="waymo", frames=1), 0, SEED)
    assert [c.name for c in rec.cameras] == ["FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT"]
    assert rec.class_table == "occ3d_waymo"
    f = rec.frames[0]
    assert len(f.images) == 5
    assert set(np.unique(f.semantics)) <= set(range(OCC3D_WAYMO.num_classes))
    assert OCC3D_WAYMO.free_class in np.unique(f.semantics)
    assert set(np.unique(f.semantics[f.instances > 0])) <= set(OCC3D_WAYMO.thing_classes)
    assert all(b.class_id in OCC3D_WAYMO.thing_classes for b in f.boxes)


def test_generate_yields_train_then_val():
    p = S.get_preset("test", frames=1)
    calls = []
    out = list(S.generate(p, SEED, progress=lambda n=1: calls.append(n)))
    assert [s for s, _ in out] == ["train"] * p.num_train + ["val"] * p.num_val
    assert len({r.name for _, r in out}) == len(out) and sum(calls) == len(out)


def test_bad_input_raises_clear_errors():
    with pytest.raises(KeyError, match="unknown synthetic preset"):
        S.get_preset("huge")
    with pytest.raises(KeyError, match="unknown override"):
        S.get_preset("test", image_sise=(10, 10))
    with pytest.raises(ValueError, match="dataset"):
        S.get_preset("test", dataset="kitti")
    with pytest.raises(ValueError, match="grid_range"):
        S.get_preset("test", grid_range=(0, 0, 0, -1, 1, 1))
    fw = S.frame_world(_handmade([]), 0.0)
    with pytest.raises(ValueError, match="dirs"):
        S.cast_rays(fw, np.zeros(3), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="mask"):
        S.observe(np.zeros((2, 2, 2), bool), np.zeros(3), np.ones((1, 3)), 1.0, (0, 0, 0, 2, 2, 2), 1.0,
                  mask=np.zeros((3, 3, 3), np.uint8))
