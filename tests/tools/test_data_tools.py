"""End to end: the synthetic "test" preset through what tools/make_synthetic.py runs, read back
through the nuScenes path (with the devkit) and the Waymo path; the nuScenes info preparation (boxes
to instances, and its check of boxes that miss their voxels); the sample picture; the Waymo conversion."""
import json
import os

import cv2
import numpy as np
import pytest

from sgetaichi.classes import OCC3D_NUSCENES
from sgetaichi.data import Occ3DNuScenes, build_dataset
from sgetaichi.data.box_instances import voxel_centers

from sgetaichi.data import synthetic  # noqa: E402  (part of the project: an import error must fail, not skip)
nuscenes = pytest.importorskip("nuscenes.nuscenes")
from sgetaichi.data.errors import DatasetError  # noqa: E402
from sgetaichi.data.nuscenes_infos import prepare_nuscenes  # noqa: E402
from sgetaichi.data.synthetic.dataset_writer import write_synthetic_dataset  # noqa: E402

SEED = 3


@pytest.fixture(scope="module")
def nus(tmp_path_factory):
    """(root, records) of the test preset: written by the CLI, regenerated in-process to compare."""
    root = str(tmp_path_factory.mktemp("synth") / "nus")
    meta = write_synthetic_dataset("test", "nuscenes", root, SEED, version="v1.0-mini", write_info=True, quiet=True)
    assert meta["scenes"] == {"train": 1, "val": 1}
    records = list(synthetic.generate(synthetic.get_preset("test", dataset="nuscenes"), SEED))
    return root, records


def test_nuscenes_round_trip_through_devkit(nus):
    root, records = nus
    nusc = nuscenes.NuScenes(version="v1.0-mini", dataroot=root, verbose=False)
    assert sorted(s["name"] for s in nusc.scene) == sorted(r.name for _, r in records)
    for split, rec in records:
        reader = Occ3DNuScenes(root, split, version="v1.0-mini", nusc=nusc)
        assert [f.scene for f in reader.frames] == [rec.name] * len(rec.frames)
        ds = build_dataset("nuscenes", root, split, version="v1.0-mini", lidar_depth=False)
        no_devkit = build_dataset("nuscenes", root, split, info_file=os.path.join(root, f"sgetaichi_infos_{split}.json"),
                                  lidar_depth=False)
        assert [f.token for f in no_devkit.frames] == [f.token for f in ds.frames]
        total = np.eye(4)
        for i, fr in enumerate(rec.frames):
            lab = reader.load_labels(reader.frames[i])
            for k in ("semantics", "instances", "mask_lidar", "mask_camera"):
                np.testing.assert_array_equal(lab[k], getattr(fr, k).astype(lab[k].dtype), err_msg=k)
            item = ds[i]
            np.testing.assert_allclose(item["ego_to_global"].numpy(), fr.ego_to_global, atol=1e-9)
            total = item["ego_motion"].numpy() @ total
            np.testing.assert_allclose(total, np.linalg.inv(fr.ego_to_global) @ rec.frames[0].ego_to_global,
                                       atol=1e-7)
            np.testing.assert_allclose(item["intrinsics"].numpy(), np.stack([c.intrinsics for c in rec.cameras]),
                                       rtol=1e-6)
        # the masks keep the Occ3D property: every camera-observed voxel is LiDAR-observed
        assert all(not (f.mask_camera.astype(bool) & ~f.mask_lidar.astype(bool)).any() for f in rec.frames)


def test_instances_persist_and_move_with_their_track(nus):
    _, records = nus
    for _, rec in records:
        cls_of = {}
        for fr in rec.frames:
            for iid in np.unique(fr.instances[fr.instances > 0]):
                classes = np.unique(fr.semantics[fr.instances == iid])
                assert len(classes) == 1 and OCC3D_NUSCENES.classes[int(classes[0])].thing
                assert cls_of.setdefault(int(iid), int(classes[0])) == int(classes[0])   # same class in every frame
    # the test preset's 32 m grid rarely holds a moving car: one 4-frame scene on the 80 m grid does
    rec = synthetic.generate_scene(synthetic.get_preset("test", dataset="nuscenes", frames=4, num_val=0,
                                                        grid_range=(-40, -40, -1, 40, 40, 5.4)), 0, SEED)
    grid = {"range": rec.grid_range, "voxel_size": rec.voxel_size, "shape": rec.frames[0].semantics.shape}
    centres = voxel_centers(grid)
    moved = 0
    for t in range(1, len(rec.frames)):
        a, b = rec.frames[t - 1], rec.frames[t]
        boxes_a = {bx.instance_id: bx for bx in a.boxes}
        for bx in b.boxes:
            if bx.instance_id not in boxes_a or np.linalg.norm(bx.velocity) < 2.0:
                continue
            cents = []
            for fr, box in ((a, boxes_a[bx.instance_id]), (b, bx)):
                sel = fr.instances == bx.instance_id
                in_ego = np.linalg.inv(fr.ego_to_global) @ np.r_[box.center, 1.0]
                if sel.sum() < 10 or np.abs(in_ego[:2]).max() > 30:
                    break
                p = centres[sel] @ fr.ego_to_global[:3, :3].T + fr.ego_to_global[:3, 3]
                cents.append((p.mean(0), box.center))
            if len(cents) != 2:
                continue
            # the voxels' centroid moves with the box centre (global frame), to a voxel
            step_vox = cents[1][0][:2] - cents[0][0][:2]
            step_box = cents[1][1][:2] - cents[0][1][:2]
            assert np.linalg.norm(step_box) > 1.0
            assert np.linalg.norm(step_vox - step_box) < rec.voxel_size, (bx.instance_id, step_vox, step_box)
            moved += 1
    assert moved >= 1, moved


def test_lidar_depth_agrees_with_ray_cast_depth(nus):
    root, records = nus
    split, rec = records[0]
    ds = build_dataset("nuscenes", root, split, version="v1.0-mini")
    preset = synthetic.get_preset("test", dataset="nuscenes")
    world = synthetic.build_scene(preset, 0, SEED)
    idx = 1
    fw = synthetic.frame_world(world, float(world.times[idx]), keep_radius=130.0)
    item = ds[idx]
    errs = []
    order = [f for f in ds.frames[idx].cam_names]
    for cam in rec.cameras:
        c = order.index(cam.name)
        ref = synthetic.render_camera(fw, cam, seed=0)["depth"]
        d = item["lidar_depth"][c].numpy()
        hit = (d > 0) & np.isfinite(ref) & (ref > 0)
        errs.append(np.abs(d[hit] - ref[hit]) / ref[hit])
    err = np.concatenate(errs)
    assert len(err) > 500
    print(f"LiDAR depth vs ray-cast camera depth: {np.mean(err < 0.05):.3f} of {len(err)} returns within 5 %, "
          f"median relative error {np.median(err):.4f}")
    # LiDAR points and camera rays hit the same surfaces: most returns agree to 5 %
    # (misses are depth edges, where a pixel's centre ray and a LiDAR ray through its footprint part ways)
    assert np.mean(err < 0.05) > 0.85, np.mean(err < 0.05)


def test_prepare_nuscenes_reproduces_generator_instances(nus, tmp_path):
    root, records = nus
    rep = prepare_nuscenes(root, "v1.0-mini", str(tmp_path / "info_{split}.json"),
                           instances_root=str(tmp_path / "prep"), quiet=True)
    agree = total = 0
    for split, rec in records:
        built = build_dataset("nuscenes", root, split, info_file=str(tmp_path / f"info_{split}.json"),
                              lidar_depth=False)
        for i, fr in enumerate(rec.frames):
            assert built.frames[i].instances_path.startswith(str(tmp_path / "prep"))
            got = built.reader.load_labels(built.frames[i])["instances"].astype(np.int64)
            thing = np.isin(fr.semantics, OCC3D_NUSCENES.thing_classes)
            # prepared ids number instances by first appearance; map each to the generator id it covers most
            g, p = fr.instances[thing].astype(np.int64), got[thing]
            for pid in np.unique(p):
                vals, counts = np.unique(g[p == pid], return_counts=True)
                agree += int(counts.max()) if pid else int((g[p == 0] == 0).sum())
            total += int(thing.sum())
    frac = agree / total
    print(f"prepare_nuscenes instance agreement on thing voxels: {frac:.4f} ({agree}/{total}); {rep}")
    assert total > 100 and frac > 0.95
    for st in rep.values():    # boxes that fit: few thing voxels outside every box, well under the limit
        assert 0 <= st["outside_fraction"] < 0.2 and st["built"] == st["samples"]


def test_prepare_nuscenes_fails_when_boxes_miss_their_voxels(nus, tmp_path, capsys):
    """Boxes shifted 6 m: most thing voxels lie in no box (once all assigned "nearest" with exit 0)."""
    import shutil

    root = str(tmp_path / "shifted")
    shutil.copytree(nus[0], root)
    table = os.path.join(root, "v1.0-mini", "sample_annotation.json")
    anns = json.load(open(table))
    for a in anns:
        a["translation"][0] += 6.0
    json.dump(anns, open(table, "w"))
    out = str(tmp_path / "info_{split}.json")
    with pytest.raises(DatasetError, match=r"thing voxels .* lie in no box .*--max-outside-fraction"):
        prepare_nuscenes(root, "v1.0-mini", out, instances_root=str(tmp_path / "p1"), quiet=True)
    assert not os.path.exists(out.format(split="train"))         # no info file over guessed instances
    rep = prepare_nuscenes(root, "v1.0-mini", out, instances_root=str(tmp_path / "p2"), quiet=True,
                           max_outside_fraction=1.0)
    assert all(st["outside_fraction"] > 0.5 for st in rep.values())
    assert "warning: split train:" in capsys.readouterr().err
    with pytest.raises(DatasetError, match=r"no split\(s\) \['vall'\]; its splits"):
        prepare_nuscenes(root, "v1.0-mini", out, splits=["vall"], quiet=True)


def test_waymo_round_trip(tmp_path):
    root = str(tmp_path / "w")
    write_synthetic_dataset("test", "waymo", root, SEED, {"frames": 2, "num_val": 0}, quiet=True)
    rec = synthetic.generate_scene(synthetic.get_preset("test", dataset="waymo", frames=2, num_val=0), 0, SEED)
    ds = build_dataset("waymo", root, "train", lidar_depth=True)
    assert len(ds) == 2 and ds.table.name == "occ3d_waymo"
    for i, fr in enumerate(rec.frames):
        assert os.path.isfile(os.path.join(root, "training", "000", f"{i:03d}_04.npz"))
        item = ds[i]
        assert item["images"].shape[0] == 5
        np.testing.assert_array_equal(item["semantics"].numpy(), fr.semantics)
        np.testing.assert_array_equal(item["instances"].numpy(), fr.instances)
        np.testing.assert_array_equal(item["mask_lidar"].numpy(), fr.mask_lidar.astype(bool))
        assert (item["lidar_depth"] > 0).sum() > 100


def test_sample_picture_writes_png(nus, tmp_path):
    from sgetaichi.data.visualize import dataset_sample_picture, write_png

    root, _ = nus
    out = str(tmp_path / "s.png")
    ds = build_dataset("nuscenes", root, "val", version="v1.0-mini")
    write_png(out, dataset_sample_picture(ds, 1, "nuscenes val"))
    img = cv2.imread(out)
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 400
    assert img.reshape(-1, 3).std(0).min() > 10          # not a blank picture
    with pytest.raises(DatasetError, match=f"index {len(ds)} is outside the {len(ds)} frames"):
        dataset_sample_picture(ds, len(ds))


def test_prepare_waymo_converts_mmdet3d_infos(tmp_path):
    """A TrackOcc-style (mmdet3d v1.1) info pickle over the same files gives the same items as the
    writer's own info file."""
    import pickle

    from sgetaichi.data import waymo_infos
    from sgetaichi.data.formats import write_waymo
    from sgetaichi.data.frame_info import load_info
    from sgetaichi.data.toy_scene import make_toy_scene

    occ_root, data_root = tmp_path / "occ", tmp_path / "kitti"
    scene = make_toy_scene("seg", 3, num_cameras=5, class_table="occ3d_waymo")
    write_waymo([("train", scene)], str(occ_root))
    _, ours = load_info(str(occ_root / "waymo_infos_train.json"), str(occ_root))
    data_list = []
    for f in ours:
        idx = f.frame_index                               # split 0, sequence 0
        images = {}
        for k, (cam, path) in enumerate(zip(waymo_infos.WAYMO_CAMS, f.image_paths)):
            os.makedirs(data_root / "training" / f"image_{k}", exist_ok=True)
            img = cv2.imread(path)
            cv2.imwrite(str(data_root / "training" / f"image_{k}" / f"{idx:07d}.jpg"), img,
                        [cv2.IMWRITE_JPEG_QUALITY, 100])
            images[cam] = {"img_path": f"{idx:07d}.jpg", "cam2img": f.intrinsics[k].tolist(),
                           "lidar2cam": np.linalg.inv(f.cam_to_ego[k]).tolist()}
        pts = np.fromfile(f.lidar_path, np.float32).reshape(-1, 4)
        pts[:, :3] = pts[:, :3] @ f.lidar_to_ego[:3, :3].T.astype(np.float32) + f.lidar_to_ego[:3, 3].astype(np.float32)
        os.makedirs(data_root / "training" / "velodyne", exist_ok=True)
        pts.tofile(data_root / "training" / "velodyne" / f"{idx:07d}.bin")
        data_list.append({"sample_idx": idx, "timestamp": f.timestamp_us, "ego2global": f.ego_to_global.tolist(),
                          "images": images, "lidar_points": {"lidar_path": f"{idx:07d}.bin", "num_pts_feats": 4}})
    with open(tmp_path / "infos.pkl", "wb") as fh:
        pickle.dump({"metainfo": {"version": "1.1"}, "data_list": data_list[::-1]}, fh)
    out = str(tmp_path / "converted.json")
    grid = {"range": list(scene.grid_range), "voxel_size": scene.voxel_size,
            "shape": list(scene.frames[0].semantics.shape)}
    assert waymo_infos.convert_waymo_infos(str(tmp_path / "infos.pkl"), str(data_root), str(occ_root), "train",
                                           out, grid=grid) == 3
    a = build_dataset("waymo", str(occ_root), "train")
    b = build_dataset("waymo", str(occ_root), "train", info_file=out)
    assert [f.frame_index for f in b.frames] == [0, 1, 2] and b.frames[1].prev == b.frames[0].token
    for i in range(3):
        x, y = a[i], b[i]
        for k in ("semantics", "instances", "mask_camera", "mask_lidar", "intrinsics", "cam_to_ego", "ego_motion"):
            assert torch_equal(x[k], y[k]), k
        # same returns, now stored in the ego frame: same depth maps (float32 rounding aside)
        np.testing.assert_allclose(x["lidar_depth"].numpy(), y["lidar_depth"].numpy(), atol=1e-4)


def torch_equal(a, b):
    import torch
    return bool(torch.allclose(a.double(), b.double(), atol=1e-6)) if a.is_floating_point() else bool(torch.equal(a, b))
