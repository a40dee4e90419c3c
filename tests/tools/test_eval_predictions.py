"""tools/eval_predictions.py on tiny hand-made datasets in both Occ3D layouts.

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
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
import eval_predictions  # noqa: E402

from sgetaichi.classes import OCC3D_NUSCENES, OCC3D_WAYMO  # noqa: E402
from sgetaichi.metrics import save_prediction  # noqa: E402
from sgetaichi.metrics.gt_files import list_samples  # noqa: E402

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


def run_tool(tmp_path, argv):
    out = tmp_path / "results.json"
    assert eval_predictions.main(argv + ["--out", str(out)]) == 0
    return json.loads(out.read_text())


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
    r = run_tool(tmp_path, ["--format", "occ3d_nuscenes", "--root", str(root), "--split", "val",
                            "--pred-dir", str(preds), "--per-scene"])
    check_masked(r)
    assert [s["scene"] for s in r["per_scene"]] == ["scene-b", "scene-a"]   # the split's order
    by = {s["scene"]: s for s in r["per_scene"]}
    assert by["scene-a"]["AQ"] == 1.0 and by["scene-b"]["AQ"] == pytest.approx(0.5)
    assert r["config"]["mask"] == "camera" and r["protocol"] == "lags"
    assert r["config"]["unscored_prediction_scenes"] == []
    printed = capsys.readouterr().out
    assert "STQ" in printed and "86.60" in printed and "scene-b" in printed
    r = run_tool(tmp_path, ["--format", "occ3d_nuscenes", "--root", str(root), "--split", "val",
                            "--pred-dir", str(preds), "--mask", "none"])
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


def test_nuscenes_layout_scenes_from_prediction_folder(tmp_path):
    root, preds = write_nuscenes(tmp_path, with_annotations=False)
    r = run_tool(tmp_path, ["--format", "occ3d_nuscenes", "--root", str(root), "--pred-dir", str(preds),
                            "--protocol", "step"])
    check_masked(r)
    assert r["protocol"] == "step"


def test_waymo_layout_masks(tmp_path):
    root, preds = write_waymo(tmp_path)
    base = ["--format", "occ3d_waymo", "--root", str(root), "--split", "validation", "--pred-dir", str(preds)]
    check_masked(run_tool(tmp_path, base))                       # mask_camera & infov
    check_unmasked(run_tool(tmp_path, base + ["--mask", "lidar"]))
    check_unmasked(run_tool(tmp_path, base + ["--mask", "none"]))


def test_missing_and_corrupt_predictions_name_the_file(tmp_path):
    root, preds = write_waymo(tmp_path)
    base = ["--format", "occ3d_waymo", "--root", str(root), "--split", "validation", "--pred-dir", str(preds)]
    victim = preds / "scene-b" / "001.npz"
    victim.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="001.npz"):
        eval_predictions.main(base)
    victim.unlink()
    with pytest.raises(FileNotFoundError, match="001.npz"):
        eval_predictions.main(base)
    with pytest.raises(FileNotFoundError, match="split folder"):
        eval_predictions.main(base[:-3] + ["test", "--pred-dir", str(preds)])
