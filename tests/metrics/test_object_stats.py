"""Per-thing-class ground-truth statistics and confusion rows (sgetaichi.metrics.object_stats and
tools/object_stats.py) on a hand-made (6, 4, 2) volume.

Three frames, free everywhere else, voxel 1 m, grid origin (-3, -2, 0):

- scene s, frame 1: car id 1 on (0,0,0) (1,0,0) (2,0,0), the first two seen by the cameras;
  pedestrian id 2 on (5,3,1), unseen. Predicted: (0,0,0) car, (1,0,0) free, (2,0,0) car (unseen,
  so not counted), the pedestrian voxel car (unseen, not counted).
- scene s, frame 2: car id 1 on (0,1,0) (1,1,0), both seen, both predicted driveable_surface;
  pedestrian id 2 on (4,3,1), seen, predicted pedestrian.
- scene t, frame 3: car id 1 (another track: ids are per scene) on (3,3,0), seen, predicted car
  with predicted instance id 5.

Car: 3 frames, 2 tracks, 3 occurrences of 3 / 2 / 1 voxels, 2 / 2 / 1 seen (5 of 6); the 5 seen
voxels are car 2, free 1, driveable 2; occurrences hit 2 of 3 (frames 1 and 3), tracks hit 2 of
2; 1 of 5 seen voxels holds an instance id. Pedestrian: 2 frames, 1 seen; 2 occurrences of 1 voxel,
1 seen; its seen voxel is right: hit 1 of 1; its centre (4.5, 3.5) voxels -> (1.5, 1.5) m, 2.12 m.
"""
import json
import math

import numpy as np
import pytest

from sgetaichi.classes import OCC3D_NUSCENES as T
from sgetaichi.metrics.object_stats import ObjectStats, format_object_stats, summary

SHAPE = (6, 4, 2)
FREE, CAR, PED, ROAD = T.free_class, T.id_of("car"), T.id_of("pedestrian"), T.id_of("driveable_surface")


def frames():
    out = []
    for scene, objs, cam_off, pred_vals, pred_ids in [
        ("s", [(CAR, 1, [(0, 0, 0), (1, 0, 0), (2, 0, 0)]), (PED, 2, [(5, 3, 1)])], [(2, 0, 0), (5, 3, 1)],
         {(0, 0, 0): CAR, (1, 0, 0): FREE, (2, 0, 0): CAR, (5, 3, 1): CAR}, {}),
        ("s", [(CAR, 1, [(0, 1, 0), (1, 1, 0)]), (PED, 2, [(4, 3, 1)])], [],
         {(0, 1, 0): ROAD, (1, 1, 0): ROAD, (4, 3, 1): PED}, {}),
        ("t", [(CAR, 1, [(3, 3, 0)])], [], {(3, 3, 0): CAR}, {(3, 3, 0): 5}),
    ]:
        sem = np.full(SHAPE, FREE, np.uint8)
        inst = np.zeros(SHAPE, np.uint16)
        cam = np.zeros(SHAPE, bool)
        for c, i, vox in objs:
            for v in vox:
                sem[v], inst[v], cam[v] = c, i, True
        for v in cam_off:
            cam[v] = False
        cam[0, 3, 1] = True                      # a seen free voxel: counts for no class
        psem = np.full(SHAPE, FREE, np.uint8)
        pinst = np.zeros(SHAPE, np.uint16)
        for v, c in pred_vals.items():
            psem[v] = c
        for v, i in pred_ids.items():
            pinst[v] = i
        out.append((scene, sem, inst, cam, psem, pinst))
    return out


def frame2_probs():
    p = np.zeros((T.num_classes,) + SHAPE, np.float32)
    p[FREE] = 1.0
    for v, row in {(0, 1, 0): {CAR: 0.3, FREE: 0.6, ROAD: 0.1}, (1, 1, 0): {CAR: 0.1, FREE: 0.5, ROAD: 0.4},
                   (4, 3, 1): {PED: 0.9, FREE: 0.1}}.items():
        p[(slice(None),) + v] = 0.0
        for c, x in row.items():
            p[(c,) + v] = x
    return p


def test_ground_truth_counts():
    st = ObjectStats(T, voxel_size=1.0, origin=(-3.0, -2.0, 0.0))
    for scene, sem, inst, cam, *_ in frames():
        st.update(scene, sem, inst, cam)
    r = st.compute()
    assert set(r) == {T.names[c] for c in T.thing_classes}
    car, ped, bar = r["car"], r["pedestrian"], r["barrier"]
    assert (car["frames"], car["frames_with_instance"], car["frames_with_visible_instance"]) == (3, 3, 3)
    assert (car["tracks"], car["tracks_visible"], car["occurrences"], car["occurrences_visible"]) == (2, 2, 3, 3)
    assert car["voxels_per_occurrence"] == {"n": 3, "mean": 2.0, "min": 1.0, "p10": pytest.approx(1.2), "median": 2.0,
                                            "p90": pytest.approx(2.8), "max": 3.0}
    v = car["visible_voxels_per_occurrence"]
    assert (v["min"], v["median"], v["max"]) == (1.0, 2.0, 2.0)
    assert car["visible_voxel_fraction"] == pytest.approx(5 / 6)
    assert (ped["frames_with_instance"], ped["frames_with_visible_instance"]) == (2, 1)
    assert (ped["tracks"], ped["tracks_visible"], ped["occurrences"], ped["occurrences_visible"]) == (1, 1, 2, 1)
    assert ped["visible_voxel_fraction"] == 0.5
    assert ped["distance_m"]["median"] == pytest.approx(math.hypot(1.5, 1.5))
    assert bar["occurrences"] == 0 and bar["voxels_per_occurrence"] is None and bar["visible_voxel_fraction"] is None
    assert "confusion" not in car and "p_true" not in car


def test_confusion_rows_and_probabilities():
    st = ObjectStats(T)
    for k, (scene, sem, inst, cam, psem, pinst) in enumerate(frames()):
        st.update(scene, sem, inst, cam, psem, pinst, frame2_probs() if k == 1 else None)
    r = st.compute()
    car, ped = r["car"], r["pedestrian"]
    assert "distance_m" not in car                       # no grid given
    assert car["visible_voxels"] == 5
    assert car["confusion"] == {"car": 0.4, "driveable_surface": 0.4, "free": 0.2}
    assert list(car["confusion"]) == ["car", "driveable_surface", "free"]   # largest first, ties in id order
    assert (car["predicted_free"], car["predicted_true"]) == (0.2, 0.4)
    assert car["predicted_other"] == pytest.approx(0.4)
    assert car["occurrences_hit"] == pytest.approx(2 / 3) and car["tracks_hit"] == 1.0
    assert car["with_instance_id"] == 0.2 and car["true_class_with_instance_id"] == 0.2
    # car occurrences: 2 seen voxels (1 right, 1 free), 2 (both road), 1 (right)
    assert car["by_visible_voxels"] == [
        {"bin": "1", "occurrences": 1, "visible_voxels": 1, "predicted_true": 1.0, "predicted_free": 0.0,
         "occurrences_hit": 1.0},
        {"bin": "2", "occurrences": 2, "visible_voxels": 4, "predicted_true": 0.25, "predicted_free": 0.25,
         "occurrences_hit": 0.5}]
    assert ped["confusion"] == {"pedestrian": 1.0} and ped["occurrences_hit"] == 1.0 and ped["tracks_hit"] == 1.0
    # probabilities: frame 2's seen car voxels (0.3 / 0.1 car, 0.6 / 0.5 free), its pedestrian voxel
    assert car["p_true"]["mean"] == pytest.approx(0.2) and car["p_free"]["mean"] == pytest.approx(0.55)
    assert car["nonfree_argmax_true"] == 0.5             # (0,1,0) car over road; (1,1,0) road over car
    assert car["nonfree_argmax"] == {"car": 0.5, "driveable_surface": 0.5}
    assert ped["p_true"]["mean"] == pytest.approx(0.9) and ped["nonfree_argmax_true"] == 1.0
    assert r["truck"]["visible_voxels"] == 0 and r["truck"]["predicted_free"] is None
    text = format_object_stats(r)
    assert "pedestrian" in text and "free%" in text


def test_bad_shapes_and_summary():
    st = ObjectStats(T)
    z = np.zeros(SHAPE, np.uint8)
    with pytest.raises(ValueError, match="shapes differ"):
        st.update("s", z, z[:1], z)
    with pytest.raises(ValueError, match="pred_semantics"):
        st.update("s", z, z, z, z[:1])
    with pytest.raises(ValueError, match="probs"):
        st.update("s", z, z, z, z, z, np.zeros((3,) + SHAPE))
    assert summary([]) is None and summary([4])["median"] == 4.0


def test_tool_on_files(tmp_path):
    """tools/object_stats.py: the frames written as an Occ3D-nuScenes split, with saved predictions."""
    import importlib.util
    from pathlib import Path

    from sgetaichi.metrics import prediction_path, save_prediction

    root, preds = tmp_path / "data", tmp_path / "preds"
    scenes = {}
    for k, (scene, sem, inst, cam, psem, pinst) in enumerate(frames()):
        tok = f"tok{k}"
        d = root / "gts" / scene / tok
        d.mkdir(parents=True)
        np.savez(d / "labels.npz", semantics=sem, mask_lidar=cam.astype(np.uint8), mask_camera=cam.astype(np.uint8))
        np.savez(d / "instances.npz", instances=inst)
        save_prediction(prediction_path(preds, scene, tok), psem, pinst)
        scenes.setdefault(scene, {})[tok] = {"timestamp": k}
    (root / "annotations.json").write_text(json.dumps({
        "val_split": ["s", "t"], "scene_infos": scenes,
        "grid": {"range": [-3.0, -2.0, 0.0, 3.0, 2.0, 2.0], "voxel_size": 1.0, "shape": list(SHAPE)}}))
    path = Path(__file__).resolve().parents[2] / "tools" / "object_stats.py"
    spec = importlib.util.spec_from_file_location("object_stats_tool", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    out = tmp_path / "stats.json"
    assert tool.main(["--root", str(root), "--split", "val", "--pred-dir", str(preds), "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["frames"] == 3 and res["source"]["split"] == "val"
    car, ped = res["classes"]["car"], res["classes"]["pedestrian"]
    assert car["tracks"] == 2 and car["confusion"] == {"car": 0.4, "driveable_surface": 0.4, "free": 0.2}
    assert ped["distance_m"]["median"] == pytest.approx(math.hypot(1.5, 1.5))
    assert [b["bin"] for b in ped["by_distance_m"]] == ["0-10"] and ped["by_distance_m"][0]["occurrences_hit"] == 1.0
    assert "by_distance_m" in car and "by_visible_voxels" in car
