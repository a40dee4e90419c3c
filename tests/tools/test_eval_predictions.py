"""The offline evaluation (sgetaichi.metrics.offline, what tools/eval_predictions.py runs) on tiny
hand-made datasets in both Occ3D layouts.

Each frame is a (4, 2, 2) grid: free everywhere, road on [0, :, 0] (2 voxels),
a car of gt id 1 on [1, :, 0] (2 voxels). Two scenes of two frames:
scene A predicted perfectly (car id 9); scene B with an identity switch
(id 3 then id 4). One free voxel [3, 0, 1] of scene A's first frame is
predicted as car id 9 and lies outside the valid mask.

With the mask: mIoU 1; AQ = (1 + 1/4 (2*2/4 + 2*2/4)) / 2 = 0.75; AQ_1 = 1.
Without it: car IoU 8/9, mIoU (8/9 + 1) / 2 = 17/18; scene A's track |p| = 5,
AQ_A = 1/4 * 4 * 4/5 = 0.8, AQ = (0.8 + 0.5) / 2 = 0.65; AQ_1 = (2/3 + 1 + 1 + 1) / 4.
"""
import json
import math

import numpy as np
import pytest

from sgetaichi.classes import OCC3D_NUSCENES, OCC3D_WAYMO
from sgetaichi.data.errors import DatasetError
from sgetaichi.metrics import format_per_scene, format_table, save_prediction
from sgetaichi.metrics.gt_files import list_samples
from sgetaichi.metrics.offline import evaluate_predictions

SHAPE = (4, 2, 2)
BAD = (3, 0, 1)


def gt_frame(table):
    road, car = table.id_of("driveable_surface" if table is OCC3D_NUSCENES else "road"), \
        table.id_of("car" if table is OCC3D_NUSCENES else "vehicle")
    sem = np.full(SHAPE, table.free_class, np.uint8)
    inst = np.zeros(SHAPE, np.uint16)
    sem[0, :, 0] = road
    sem[1, :, 0] = car
    inst[1, :, 0] = 1
    return sem, inst, car


def scenes(table):
    """{scene: [(token, gt sem, gt inst, pred sem, pred inst, bad voxel?)]}"""
    sem, inst, car = gt_frame(table)
    out = {}
    for scene, ids in (("scene-a", (9, 9)), ("scene-b", (3, 4))):
        frames = []
        for k, pid in enumerate(ids):
            ps, pi = sem.copy(), inst.astype(np.int32) * pid
            bad = scene == "scene-a" and k == 0
            if bad:
                ps[BAD], pi[BAD] = car, pid
            frames.append((f"{scene[-1]}{k:03d}", sem, inst, ps, pi, bad))
        out[scene] = frames
    return out


def write_nuscenes(tmp_path, with_annotations=True):
    root, preds = tmp_path / "nusc", tmp_path / "pred_nusc"
    infos = {}
    data = scenes(OCC3D_NUSCENES)
    # an extra gt scene outside the val split, with no predictions
    data["scene-c"] = [("c000",) + data["scene-a"][1][1:]]
    for scene, frames in data.items():
        infos[scene] = {}
        for k, (tok, sem, inst, ps, pi, bad) in enumerate(frames):
            d = root / "gts" / scene / tok
            d.mkdir(parents=True)
            mask = np.ones(SHAPE, np.uint8)
            if bad:
                mask[BAD] = 0
            np.savez_compressed(d / "labels.npz", semantics=sem, mask_lidar=np.ones(SHAPE, np.uint8),
                                mask_camera=mask)
            np.savez_compressed(d / "instances.npz", instances=inst)
            infos[scene][tok] = {"timestamp": 1000 * (len(frames) - k)}   # reverse of name order
            if scene != "scene-c":
                save_prediction(preds / scene / f"{tok}.npz", ps, pi)
    if with_annotations:
        ann = {"train_split": ["scene-c"], "val_split": ["scene-b", "scene-a"], "scene_infos": infos}
        (root / "annotations.json").write_text(json.dumps(ann))
    return root, preds


def write_waymo(tmp_path):
    root, preds = tmp_path / "waymo", tmp_path / "pred_waymo"
    for scene, frames in scenes(OCC3D_WAYMO).items():
        d = root / "validation" / scene
        d.mkdir(parents=True)
        for k, (_, sem, inst, ps, pi, bad) in enumerate(frames):
            infov = np.ones(SHAPE, np.uint8)
            if bad:
                infov[BAD] = 0      # camera-visible but outside the field of view
            np.savez_compressed(d / f"{k:03d}_04.npz", semantics=sem, instances=inst,
                                mask_camera=np.ones(SHAPE, np.uint8), mask_lidar=np.ones(SHAPE, np.uint8),
                                infov=infov)
            save_prediction(preds / scene / f"{k:03d}.npz", ps, pi)
    return root, preds


def run_eval(fmt, root, preds, split=None, **kw):
    """The results as the tool writes them (through json)."""
    return json.loads(json.dumps(evaluate_predictions(fmt, root, preds, split, **kw), default=str))


def check_masked(r):
    assert r["mIoU"] == 1.0 and r["IoU"] == 1.0
    assert r["AQ"] == pytest.approx(0.75) and r["AQ_1"] == 1.0
    assert r["STQ"] == pytest.approx(math.sqrt(0.75)) and r["STQ_1"] == 1.0
    assert r["num_frames"] == 4 and r["num_scenes"] == 2 and r["num_gt_tracks"] == 2


def check_unmasked(r):
    assert r["mIoU"] == pytest.approx(17 / 18)
    assert r["AQ"] == pytest.approx(0.65)
    assert r["AQ_1"] == pytest.approx((2 / 3 + 3) / 4)


def test_nuscenes_layout_with_annotations(tmp_path, capsys):
    root, preds = write_nuscenes(tmp_path)
    r = run_eval("occ3d_nuscenes", root, preds, "val", per_scene=True)
    check_masked(r)
    assert [s["scene"] for s in r["per_scene"]] == ["scene-b", "scene-a"]   # the split's order
    by = {s["scene"]: s for s in r["per_scene"]}
    assert by["scene-a"]["AQ"] == 1.0 and by["scene-b"]["AQ"] == pytest.approx(0.5)
    assert r["config"]["mask"] == "camera" and r["protocol"] == "lags"
    assert r["config"]["unscored_prediction_scenes"] == []
    printed = format_table(r) + format_per_scene(r)
    assert "STQ" in printed and "86.60" in printed and "scene-b" in printed
    r = run_eval("occ3d_nuscenes", root, preds, "val", mask="none")
    check_unmasked(r)


def test_nuscenes_frames_follow_timestamps_else_names(tmp_path):
    root, _ = write_nuscenes(tmp_path)
    tokens = [s.token for s in list_samples("occ3d_nuscenes", root, "val")]
    assert tokens == ["b001", "b000", "a001", "a000"]          # timestamps run backwards
    (root / "annotations.json").unlink()
    tokens = [s.token for s in list_samples("occ3d_nuscenes", root, "val", scenes=["scene-a"])]
    assert tokens == ["a000", "a001"]
    order = {"scene-a": ["a001", "a000"]}
    assert [s.token for s in list_samples("occ3d_nuscenes", root, order=order)] == ["a001", "a000"]


def test_nuscenes_layout_with_an_order_instead_of_annotations(tmp_path):
    root, preds = write_nuscenes(tmp_path, with_annotations=False)
    order = tmp_path / "order.json"
    order.write_text(json.dumps({"scene-a": ["a000", "a001"], "scene-b": ["b000", "b001"]}))
    r = run_eval("occ3d_nuscenes", root, preds, order=str(order), protocol="step")
    check_masked(r)
    assert r["protocol"] == "step"


def test_a_split_that_does_not_exist_lists_those_there_are(tmp_path):
    """Never scores whatever the prediction folder holds (it once did, exit 0)."""
    root, preds = write_nuscenes(tmp_path)
    with pytest.raises(DatasetError, match=r"no split 'vall'; its splits: \['train', 'val'\]"):
        evaluate_predictions("occ3d_nuscenes", root, preds, "vall")
    with pytest.raises(DatasetError, match=r"name the split.*\['train', 'val'\]"):
        evaluate_predictions("occ3d_nuscenes", root, preds)
    (root / "annotations.json").unlink()
    with pytest.raises(DatasetError, match="annotations.json"):
        evaluate_predictions("occ3d_nuscenes", root, preds, "val")
    wroot, wpreds = write_waymo(tmp_path)
    with pytest.raises(DatasetError, match=r"split folder .*vall does not exist.*\['validation'\]"):
        evaluate_predictions("occ3d_waymo", wroot, wpreds, "vall")


def test_waymo_layout_masks(tmp_path):
    root, preds = write_waymo(tmp_path)
    check_masked(run_eval("occ3d_waymo", root, preds, "validation"))          # mask_camera & infov
    check_unmasked(run_eval("occ3d_waymo", root, preds, "validation", mask="lidar"))
    check_unmasked(run_eval("occ3d_waymo", root, preds, "validation", mask="none"))


def test_missing_and_corrupt_predictions_name_the_file(tmp_path):
    root, preds = write_waymo(tmp_path)
    victim = preds / "scene-b" / "001.npz"
    victim.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="001.npz"):
        evaluate_predictions("occ3d_waymo", root, preds, "validation")
    victim.unlink()
    with pytest.raises(FileNotFoundError, match="001.npz"):
        evaluate_predictions("occ3d_waymo", root, preds, "validation")
    with pytest.raises(DatasetError, match="split folder"):
        evaluate_predictions("occ3d_waymo", root, preds, "test")
    with pytest.raises(DatasetError, match="prediction folder"):
        evaluate_predictions("occ3d_waymo", root, tmp_path / "nowhere", "validation")


# ------------------------------------------------------- hidden voxels (--hidden)
# One scene of 3 frames on a (4, 2, 2) grid of 1 m voxels at the origin. Frame 0 (ego at x = 0) sees
# the voxels x = 0 and 1; the ego then moves 1 m forward (+x) and the cameras see nothing in frames 1
# and 2. Frame 0's centres x = 1.5 land at x = 0.5 (voxels x = 0: 4 voxels hidden in frames 1 and 2,
# ages 1 and 2); its centres x = 0.5 land at -0.5, outside the grid. gt at x = 0: road at z = 0, free
# at z = 1. Frame 1 is predicted right; frame 2 predicts the road as building:
# road TP 2, FN 2 -> IoU 1/2 = mIoU_hidden (building has no gt there); occupancy all right -> IoU 1.
H_SHAPE = (4, 2, 2)
H_GRID = {"range": [0.0, 0.0, 0.0, 4.0, 2.0, 2.0], "voxel_size": 1.0, "shape": list(H_SHAPE)}


def write_hidden_world(tmp_path, pose_of=lambda k: {"translation": [float(min(k, 1)), 0.0, 0.0],
                                                    "rotation": [1.0, 0.0, 0.0, 0.0]}):
    t = OCC3D_NUSCENES
    road, bld = t.id_of("driveable_surface"), t.id_of("manmade")
    root, preds = tmp_path / "hid", tmp_path / "pred_hid"
    sem = np.full(H_SHAPE, t.free_class, np.uint8)
    sem[:, :, 0] = road
    infos = {}
    for k in range(3):
        tok = f"h{k:03d}"
        d = root / "gts" / "scene-h" / tok
        d.mkdir(parents=True)
        cam = np.zeros(H_SHAPE, np.uint8)
        if k == 0:
            cam[:2] = 1
        np.savez_compressed(d / "labels.npz", semantics=sem, mask_lidar=np.ones(H_SHAPE, np.uint8), mask_camera=cam)
        np.savez_compressed(d / "instances.npz", instances=np.zeros(H_SHAPE, np.uint16))
        pred = sem.copy()
        if k == 2:
            pred[0, :, 0] = bld
        save_prediction(preds / "scene-h" / f"{tok}.npz", pred, np.zeros(H_SHAPE, np.int32))
        infos[tok] = {"timestamp": 1000 * k, "ego_pose": pose_of(k)}
    ann = {"val_split": ["scene-h"], "scene_infos": {"scene-h": infos}, "grid": H_GRID}
    (root / "annotations.json").write_text(json.dumps(ann))
    return root, preds


def _eval_tool():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "tools" / "eval_predictions.py"
    spec = importlib.util.spec_from_file_location("eval_predictions_tool", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_hidden_figures_by_hand(tmp_path):
    root, preds = write_hidden_world(tmp_path)
    r = run_eval("occ3d_nuscenes", root, preds, "val", hidden=True)
    assert r["num_hidden_voxels"] == 8 and r["mIoU_hidden"] == pytest.approx(0.5) and r["IoU_hidden"] == 1.0
    assert r["mIoU_hidden_by_age"]["1-2"] == {"mIoU": 0.5, "IoU": 1.0, "num_voxels": 8}
    assert r["config"]["hidden"] is True
    # the visible figures are those of the run without --hidden, which has no hidden keys
    plain = run_eval("occ3d_nuscenes", root, preds, "val")
    assert "mIoU_hidden" not in plain and all(r[k] == v for k, v in plain.items() if k != "config")


def test_eval_predictions_tool_prints_and_writes_the_hidden_figures(tmp_path, capsys):
    root, preds = write_hidden_world(tmp_path)
    out = tmp_path / "res.json"
    tool = _eval_tool()
    assert tool.main(["--format", "occ3d_nuscenes", "--root", str(root), "--split", "val", "--pred-dir", str(preds),
                      "--hidden", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "hidden voxels (seen earlier, not now): mIoU 50.00, IoU 100.00, 8 voxels" in printed
    assert "last seen 1-2 frames ago" in printed
    written = json.loads(out.read_text())
    assert written["mIoU_hidden"] == 0.5 and written["mIoU_hidden_by_age"]["6+"]["num_voxels"] == 0
    assert tool.main(["--format", "occ3d_nuscenes", "--root", str(root), "--split", "val",
                      "--pred-dir", str(preds)]) == 0
    assert "hidden voxels" not in capsys.readouterr().out


def test_hidden_needs_finite_poses_named_by_file_and_sample(tmp_path):
    def nan_pose(k):
        return {"translation": [float("nan") if k == 1 else 0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}

    root, preds = write_hidden_world(tmp_path / "nan", nan_pose)
    with pytest.raises(DatasetError, match=r"annotations.json: scene_infos\['scene-h'\]\['h001'\].*finite"):
        evaluate_predictions("occ3d_nuscenes", root, preds, "val", hidden=True)
    evaluate_predictions("occ3d_nuscenes", root, preds, "val")   # the poses are read only for --hidden
    root, preds = write_nuscenes(tmp_path)                          # annotations.json without ego poses
    with pytest.raises(DatasetError, match=r"annotations.json: scene_infos\['scene-b'\]\['b001'\]\['ego_pose'\] "
                                           "is missing"):
        evaluate_predictions("occ3d_nuscenes", root, preds, "val", hidden=True)
    wroot, wpreds = write_waymo(tmp_path)
    with pytest.raises(DatasetError, match="carry none"):
        evaluate_predictions("occ3d_waymo", wroot, wpreds, "validation", hidden=True)


def test_the_tool_lists_scenes_by_name_with_per_scene(tmp_path, capsys):
    """eval_predictions.py --per-scene: the table and the JSON list scenes in name order (the split
    lists scene-b first, and scene-b's AQ is the lower), and the JSON carries its provenance."""
    import importlib.util
    from pathlib import Path

    from sgetaichi.metrics.report import scene_sort_key

    spec = importlib.util.spec_from_file_location(
        "eval_predictions_tool", Path(__file__).resolve().parents[2] / "tools" / "eval_predictions.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    root, preds = write_nuscenes(tmp_path)
    out = tmp_path / "res.json"
    assert tool.main(["--format", "occ3d_nuscenes", "--root", str(root), "--split", "val", "--pred-dir", str(preds),
                      "--per-scene", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("scene ") and "frames" in line)
    assert [line.split()[0] for line in lines[head + 1:head + 3]] == ["scene-a", "scene-b"]
    res = json.loads(out.read_text())
    assert [s["scene"] for s in res["per_scene"]] == ["scene-a", "scene-b"]
    assert res["provenance"]["command"][:2] == ["tools/eval_predictions.py", "--format"]
    names = ["scene-10", "scene-2", "scene-1", "val-0002", "val-0001"]
    assert sorted(names, key=scene_sort_key) == ["scene-1", "scene-2", "scene-10", "val-0001", "val-0002"]
