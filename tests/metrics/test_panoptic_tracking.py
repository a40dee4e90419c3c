"""Hand-made cases for STQ / AQ / STQ_1 / AQ_1 / mIoU / IoU; every expected value is worked out in the comments.

Classes of these cases: 0 road (stuff), 1 car (thing), 2 ped (thing),
3 building (stuff), 4 free. A frame is a list of voxels; a voxel is
(gt class, gt id, pred class, pred id). Grids are (N, 1, 1).
"""
import math

import numpy as np
import pytest
import torch

from sgetaichi.metrics import PanopticTrackingMetrics, format_per_scene, format_table

R, CAR, PED, BLD, FREE = 0, 1, 2, 3, 4
IGN = 255
NAMES = ["road", "car", "ped", "building", "free"]


def metrics(protocol="lags", **kw):
    return PanopticTrackingMetrics(5, [CAR, PED], FREE, IGN, protocol=protocol, class_names=NAMES, **kw)


def arrays(voxels):
    a = np.array(voxels, dtype=np.int64).reshape(-1, 4)
    gs, gi, ps, pi = (a[:, k].reshape(-1, 1, 1) for k in range(4))
    return gs.astype(np.uint8), gi.astype(np.uint16), ps.astype(np.uint8), pi.astype(np.int32)


def feed(m, scene, voxels, valid=None):
    gs, gi, ps, pi = arrays(voxels)
    v = None if valid is None else np.array(valid, dtype=bool).reshape(-1, 1, 1)
    m.update(scene, ps, pi, gs, gi, v)


def run(scenes, protocol="lags", **kw):
    """scenes: {scene id: [frame voxels, ...]} in order."""
    m = metrics(protocol, **kw)
    for sid, frames in scenes.items():
        for f in frames:
            feed(m, sid, f)
    return m.compute()


def close(a, b):
    return a == pytest.approx(b, abs=1e-12)


# a frame: 2 road, a 2-voxel car (gt id 1), 1 free
def perfect_frame(pid=1):
    return [(R, 0, R, 0), (R, 0, R, 0), (CAR, 1, CAR, pid), (CAR, 1, CAR, pid), (FREE, 0, FREE, 0)]


@pytest.mark.parametrize("protocol", ["lags", "step"])
def test_perfect_prediction_is_all_one(protocol):
    r = run({"a": [perfect_frame(7)] * 3, "b": [perfect_frame(3)] * 2}, protocol)
    for k in ("STQ", "AQ", "SQ", "STQ_1", "AQ_1", "mIoU", "mIoU_things", "mIoU_stuff", "IoU"):
        assert r[k] == 1.0, k
    assert r["per_class_IoU"] == [1.0, 1.0, None, None, 1.0]   # ped / building have no gt
    assert r["num_gt_tracks"] == 2 and r["num_gt_tracks_1"] == 5
    assert r["num_frames"] == 5 and r["num_scenes"] == 2 and r["num_voxels"] == 25


@pytest.mark.parametrize("protocol", ["lags", "step"])
def test_identity_switch_halfway(protocol):
    # gt track of 4 frames x 2 voxels = 8; predicted id 5 on frames 0-1 and 6 on frames 2-3.
    # AQ = 1/8 * (4 * 4/8 + 4 * 4/8) = 0.5; each frame alone is perfect: AQ_1 = 1.
    frames = [perfect_frame(5), perfect_frame(5), perfect_frame(6), perfect_frame(6)]
    r = run({"s": frames}, protocol)
    assert close(r["AQ"], 0.5) and close(r["AQ_1"], 1.0)
    assert close(r["STQ"], math.sqrt(0.5)) and close(r["STQ_1"], 1.0) and r["SQ"] == 1.0


def test_track_split_in_two():
    # gt id 1 on 4 voxels; predicted ids 1 and 2 on two each.
    # AQ = 1/4 * (2 * 2/4 + 2 * 2/4) = 0.5
    f = [(CAR, 1, CAR, 1), (CAR, 1, CAR, 1), (CAR, 1, CAR, 2), (CAR, 1, CAR, 2)]
    r = run({"s": [f]})
    assert close(r["AQ"], 0.5) and close(r["AQ_1"], 0.5) and close(r["STQ"], math.sqrt(0.5))


def test_two_tracks_merged_into_one():
    # gt ids 1 and 2 (2 voxels each) both predicted as id 7 (4 voxels).
    # each g: 1/2 * 2 * 2/4 = 0.5; AQ = (0.5 + 0.5) / 2 = 0.5
    f = [(CAR, 1, CAR, 7), (CAR, 1, CAR, 7), (CAR, 2, CAR, 7), (CAR, 2, CAR, 7)]
    r = run({"s": [f]})
    assert close(r["AQ"], 0.5) and r["num_gt_tracks"] == 2


def test_extra_false_positive_voxels():
    # voxels: car1 car1 road road free free; prediction adds car id 1 on a road and a free voxel.
    f = [(CAR, 1, CAR, 1), (CAR, 1, CAR, 1), (R, 0, R, 0), (R, 0, CAR, 1), (FREE, 0, CAR, 1),
         (FREE, 0, FREE, 0)]
    r = run({"s": [f]})
    # car: TP 2, FP 2 -> 0.5; road: TP 1, FN 1 -> 0.5; free: TP 1, FN 1 -> 0.5 (not in the mean)
    assert r["per_class_IoU"] == [0.5, 0.5, None, None, 0.5]
    assert close(r["mIoU"], 0.5) and close(r["mIoU_things"], 0.5) and close(r["mIoU_stuff"], 0.5)
    # occupied vs free: TP 4, FP 1 (the free voxel predicted car), FN 0 -> 0.8
    assert close(r["IoU"], 0.8)
    # |g| = 2, |p| = 4, TPA = 2: AQ = 1/2 * 2 * 2/4 = 0.5; STQ = sqrt(0.5 * 0.5)
    assert close(r["AQ"], 0.5) and close(r["STQ"], 0.5)


@pytest.mark.parametrize("protocol", ["lags", "step"])
def test_all_empty_prediction_is_zero(protocol):
    f = [(R, 0, FREE, 0), (CAR, 1, FREE, 0), (CAR, 1, FREE, 0), (FREE, 0, FREE, 0)]
    r = run({"s": [f, f]}, protocol)
    for k in ("STQ", "AQ", "SQ", "STQ_1", "AQ_1", "mIoU", "mIoU_things", "mIoU_stuff", "IoU"):
        assert r[k] == 0.0, k
    assert close(r["per_class_IoU"][FREE], 1 / 4)   # TP 2, FN 0, FP 6


def test_scenes_sharing_ids_never_match():
    # scene a: gt 1 -> pred 3; scene b: gt 1 -> pred 4, and gt 2 -> pred 3.
    # Scored per scene every track is perfect: AQ = 1. Pooled across scenes it would be
    # g1: 1/4 (2*2/4 + 2*2/4) = 0.5, g2: 1/2 * 2 * 2/4 = 0.5 -> 0.5.
    a = [(CAR, 1, CAR, 3), (CAR, 1, CAR, 3)]
    b = [(CAR, 1, CAR, 4), (CAR, 1, CAR, 4), (CAR, 2, CAR, 3), (CAR, 2, CAR, 3)]
    r = run({"a": [a], "b": [b]}, per_scene=True)
    assert r["AQ"] == 1.0 and r["num_gt_tracks"] == 3
    assert [s["scene"] for s in r["per_scene"]] == ["a", "b"]
    assert [s["num_gt_tracks"] for s in r["per_scene"]] == [1, 2]


def test_per_scene_breakdown_finds_the_failing_scene():
    good = [perfect_frame(1)] * 2
    bad = [perfect_frame(1), perfect_frame(2)]    # identity switch: AQ 1/4 (2*2/4 + 2*2/4) = 0.5
    r = run({"good": good, "bad": bad}, per_scene=True)
    by = {s["scene"]: s for s in r["per_scene"]}
    assert by["good"]["AQ"] == 1.0 and close(by["bad"]["AQ"], 0.5)
    assert close(by["bad"]["STQ"], math.sqrt(0.5)) and by["bad"]["AQ_1"] == 1.0
    assert by["bad"]["frames"] == 2
    assert close(r["AQ"], 0.75)                   # (1 + 0.5) / 2 gt tracks
    text = format_per_scene(r)
    assert text.splitlines()[1].startswith("bad")  # worst first
    assert "per_scene" not in run({"good": good})


def test_valid_mask_and_ignore_label_leave_voxels_out():
    # The ignored voxel (gt 255) and the invalid voxel are predicted wrong (car id 1): left out.
    f = perfect_frame(1) + [(IGN, 0, CAR, 1), (R, 0, CAR, 1)]
    m = metrics()
    feed(m, "s", f, valid=[1, 1, 1, 1, 1, 1, 0])
    r = m.compute()
    for k in ("STQ", "AQ", "AQ_1", "mIoU", "IoU"):
        assert r[k] == 1.0, k
    assert r["num_voxels"] == 5
    # without the mask the road voxel counts: car FP 1 -> 2/3, road FN -> 2/3; p size 3 -> AQ 2/3
    m = metrics()
    feed(m, "s", f)
    r = m.compute()
    assert close(r["per_class_IoU"][CAR], 2 / 3) and close(r["AQ"], 2 / 3) and r["num_voxels"] == 6


def test_miou_leaves_out_classes_without_ground_truth():
    # ped is predicted on a road voxel but has no gt voxel: excluded from the means.
    f = [(R, 0, R, 0), (R, 0, PED, 9), (CAR, 1, CAR, 1), (CAR, 1, CAR, 1)]
    r = run({"s": [f]})
    assert r["per_class_IoU"] == [0.5, 1.0, None, None, None]
    assert close(r["mIoU"], 0.75) and r["mIoU_things"] == 1.0 and close(r["mIoU_stuff"], 0.5)
    assert r["AQ"] == 1.0    # the ped track overlaps no gt track


def test_things_and_stuff_means():
    # road 2 and building 2 perfect; car 2 perfect + 1 ped voxel predicted car; ped 1 right.
    f = [(R, 0, R, 0), (R, 0, R, 0), (BLD, 0, BLD, 0), (BLD, 0, BLD, 0),
         (CAR, 1, CAR, 1), (CAR, 1, CAR, 1), (PED, 2, PED, 2), (PED, 2, CAR, 2)]
    r = run({"s": [f]})
    # car: TP 2, FP 1 -> 2/3; ped: TP 1, FN 1 -> 1/2; road, building: 1
    assert close(r["mIoU_things"], (2 / 3 + 1 / 2) / 2)
    assert r["mIoU_stuff"] == 1.0
    assert close(r["mIoU"], (1 + 1 + 2 / 3 + 1 / 2) / 4)
    assert close(r["SQ"], r["mIoU"])


@pytest.mark.parametrize("protocol", ["lags", "step"])
def test_crowd_voxels_are_left_out_for_gt_and_prediction(protocol):
    # gt car id 0 (no instance) on two voxels; pred id 5 covers them and the real track.
    # Removing them: |p| = 2, AQ = 1. Had they counted, |p| = 4 and AQ = 0.5.
    f = [(CAR, 1, CAR, 5), (CAR, 1, CAR, 5), (CAR, 0, CAR, 5), (CAR, 0, CAR, 5)]
    r = run({"s": [f]}, protocol)
    assert r["AQ"] == 1.0 and r["num_gt_tracks"] == 1


def test_stuff_voxels_with_gt_ids_are_not_tracks():
    f = [(R, 4, R, 0), (CAR, 1, CAR, 1)]
    r = run({"s": [f]})
    assert r["num_gt_tracks"] == 1 and r["AQ"] == 1.0


def test_no_gt_tracks_gives_zero_aq():
    r = run({"s": [[(R, 0, R, 0), (FREE, 0, CAR, 1)]]})
    assert r["AQ"] == 0.0 and r["STQ"] == 0.0 and r["num_gt_tracks"] == 0


# --- where the protocols differ ------------------------------------------------------------

def test_protocols_id_on_stuff_prediction():
    # pred id 5 on a car voxel and on one predicted road.
    # lags: p = {both}, TPA 2 -> AQ 1. step: only the car-predicted voxel is a track:
    # |p| = 1, TPA 1, IoU 1/2 -> AQ = 1/2 * 1 * 1/2 = 0.25.
    f = [(CAR, 1, CAR, 5), (CAR, 1, R, 5)]
    assert run({"s": [f]}, "lags")["AQ"] == 1.0
    assert close(run({"s": [f]}, "step")["AQ"], 0.25)


def test_protocols_thing_prediction_without_id():
    # lags: id 0 is no track -> AQ 0. step: (car, 0) is a track -> AQ 1.
    f = [(CAR, 1, CAR, 0), (CAR, 1, CAR, 0)]
    assert run({"s": [f]}, "lags")["AQ"] == 0.0
    assert run({"s": [f]}, "step")["AQ"] == 1.0


def test_protocols_one_id_under_two_classes():
    # pred id 1 as car on one voxel and as ped on the other (gt: car 1 on both).
    # lags: one track -> AQ 1. step: (car,1) and (ped,1) of 1 voxel each:
    # 1/2 * (1 * 1/2 + 1 * 1/2) = 0.5.
    f = [(CAR, 1, CAR, 1), (CAR, 1, PED, 1)]
    assert run({"s": [f]}, "lags")["AQ"] == 1.0
    assert close(run({"s": [f]}, "step")["AQ"], 0.5)
    # gt id 3 under two classes: lags one track (AQ 1), step two tracks of 1 voxel each,
    # each matched to the 2-voxel predicted (car, 3): 1 * 1/2 each -> AQ 0.5
    g = [(CAR, 3, CAR, 3), (PED, 3, CAR, 3)]
    assert run({"s": [g]}, "lags")["AQ"] == 1.0
    r = run({"s": [g]}, "step")
    assert close(r["AQ"], 0.5) and r["num_gt_tracks"] == 2


# --- streaming, inputs ---------------------------------------------------------------------

def test_compute_mid_stream_does_not_disturb_state():
    frames = [perfect_frame(5), perfect_frame(6), perfect_frame(6)]
    m = metrics(per_scene=True)
    feed(m, "a", frames[0])
    mid = m.compute()
    assert mid["AQ"] == 1.0 and mid["num_scenes"] == 1
    for f in frames[1:]:
        feed(m, "a", f)
    feed(m, "b", perfect_frame(1))
    r = m.compute()
    # scene a: |g| 6, p5 2 (IoU 2/6), p6 4 (IoU 4/6): 1/6 (2*2/6 + 4*4/6) = 20/36; scene b: 1
    assert close(r["AQ"], (20 / 36 + 1) / 2)
    assert r == m.compute()


def test_memory_holds_only_the_open_scene_tracks():
    m = metrics()
    for s in range(5):
        for t in range(3):
            feed(m, s, perfect_frame(10 * s + t))
    assert len(m._scene.gt) == 1 and len(m._scene.pred) == 3 and len(m._scene.pairs) == 3


def test_torch_inputs_match_numpy():
    rng = np.random.default_rng(0)
    gs = rng.integers(0, 5, (6, 5, 4)).astype(np.uint8)
    gi = (rng.integers(0, 4, gs.shape) * np.isin(gs, [CAR, PED])).astype(np.int32)
    ps = rng.integers(0, 5, gs.shape).astype(np.uint8)
    pi = rng.integers(0, 4, gs.shape).astype(np.int32)
    valid = rng.random(gs.shape) < 0.7
    a, b = metrics(), metrics()
    a.update(0, ps, pi, gs, gi, valid)
    b.update(0, torch.from_numpy(ps), torch.from_numpy(pi), torch.from_numpy(gs), torch.from_numpy(gi),
             torch.from_numpy(valid))
    assert a.compute() == b.compute()


def _reference_aq(frames, protocol, things=(CAR, PED)):
    """Plain-dict reference straight from the definition: (sum_g 1/|g| sum_p TPA IoU, number of gt tracks).

    frames: [(scene, gs, gi, ps, pi)]."""
    tracks = {}
    for scene, gs, gi, ps, pi in frames:
        tg, tp, tpa = tracks.setdefault(scene, ({}, {}, {}))
        for g, a, p, b in zip(gs.ravel().tolist(), gi.ravel().tolist(), ps.ravel().tolist(),
                              pi.ravel().tolist()):
            if g == IGN:
                continue
            if g in things and a == 0:       # no instance known: out for both
                continue
            gk = None
            if g in things:
                gk = a if protocol == "lags" else (g, a)
            if protocol == "lags":
                pk = b if b != 0 else None
            else:
                pk = (p, b) if p in things else None
            if gk is not None:
                tg[gk] = tg.get(gk, 0) + 1
            if pk is not None:
                tp[pk] = tp.get(pk, 0) + 1
            if gk is not None and pk is not None:
                tpa[gk, pk] = tpa.get((gk, pk), 0) + 1
    total, n = 0.0, 0
    for tg, tp, tpa in tracks.values():
        n += len(tg)
        for (g, p), x in tpa.items():
            total += x * x / (tg[g] + tp[p] - x) / tg[g]
    return total, n


@pytest.mark.parametrize("protocol", ["lags", "step"])
def test_random_streams_match_the_definition(protocol):
    rng = np.random.default_rng(1)
    m = metrics(protocol)
    frames = []
    for scene in range(3):
        for _ in range(3):
            gs = rng.integers(0, 5, (5, 4, 3))
            gs[rng.random(gs.shape) < 0.1] = IGN
            gi = rng.integers(0, 3, gs.shape) * np.isin(gs, [CAR, PED])
            ps = rng.integers(0, 5, gs.shape)
            pi = rng.integers(0, 3, gs.shape)
            frames.append((scene, gs, gi, ps, pi))
            m.update(scene, ps, pi, gs, gi)
    r = m.compute()
    total, n = _reference_aq(frames, protocol)
    assert n > 0 and close(r["AQ"], total / n) and r["num_gt_tracks"] == n
    # AQ_1: every frame its own scene, numerators and gt-track counts pooled over frames
    per_frame = [_reference_aq([(i,) + f[1:]], protocol) for i, f in enumerate(frames)]
    assert close(r["AQ_1"], sum(t for t, _ in per_frame) / sum(k for _, k in per_frame))
    assert r["num_gt_tracks_1"] == sum(k for _, k in per_frame)
    assert r["AQ"] != r["AQ_1"]


# --- bad input -----------------------------------------------------------------------------

def test_bad_inputs_raise_clear_errors():
    gs, gi, ps, pi = arrays(perfect_frame())
    m = metrics()
    with pytest.raises(ValueError, match="shape"):
        m.update(0, ps[:3], pi, gs, gi)
    with pytest.raises(ValueError, match="valid has shape"):
        m.update(0, ps, pi, gs, gi, np.ones((2, 1, 1), bool))
    with pytest.raises(ValueError, match="pred_semantics"):
        m.update(0, np.full_like(ps, 5), pi, gs, gi)
    with pytest.raises(ValueError, match="gt_semantics"):
        m.update(0, ps, pi, np.full_like(gs, 9), gi)
    mixed = gs.copy()
    mixed[0], mixed[1] = 200, IGN            # the ignore label must not hide a bad id
    with pytest.raises(ValueError, match=r"gt_semantics has ids \[200\]"):
        m.update(0, ps, pi, mixed, gi)
    with pytest.raises(ValueError, match="negative"):
        m.update(0, ps, np.full_like(pi, -1), gs, gi)
    with pytest.raises(ValueError, match="gt_instances has ids up to"):
        m.update(0, ps, pi, gs, np.full(gs.shape, 2**33, np.int64))
    with pytest.raises(TypeError, match="integer"):
        m.update(0, ps.astype(np.float32), pi, gs, gi)
    with pytest.raises(TypeError, match="numpy array or torch tensor"):
        m.update(0, ps.tolist(), pi, gs, gi)
    m.update("a", ps, pi, gs, gi)
    m.update("b", ps, pi, gs, gi)
    with pytest.raises(ValueError, match="scene 'a' reappears"):
        m.update("a", ps, pi, gs, gi)
    with pytest.raises(ValueError, match="protocol"):
        metrics("stq")
    with pytest.raises(ValueError, match="ignore_index"):
        PanopticTrackingMetrics(5, [1], 4, ignore_index=2)
    with pytest.raises(ValueError, match="thing_classes"):
        PanopticTrackingMetrics(5, [4], 4)


def test_format_table_layout():
    r = run({"s": [perfect_frame(1)]})
    text = format_table(r, title="t")
    lines = text.splitlines()
    assert lines[0] == "t"
    assert lines[1].split("|")[0].strip() == "STQ" and "things" in lines[1] and "stuff" in lines[1]
    assert lines[2].split("|")[0].strip() == "100.00"
    # ped (a thing) has no gt: IoU and AQ "-", 0 gt tracks; car: IoU, AQ and its one track
    assert any(line.split() == ["ped", "-", "-", "0"] for line in lines), text
    assert any(line.split() == ["car", "100.00", "100.00", "1"] for line in lines), text
    assert any(line.split() == ["road", "100.00"] for line in lines), text


# Two scenes. Scene s, 2 frames: car gt 1 (2 voxels a frame) predicted id 5 throughout: AQ 1;
# car gt 2 (2 voxels a frame) predicted id 6 then id 7: 1/4 * (2 * 2/4 + 2 * 2/4) = 0.5;
# ped gt 3 (1 voxel a frame) predicted ped without an id. Scene t: ped gt 1 (2 voxels) predicted id 9: AQ 1.
def _per_class_scenes():
    def frame(id2):
        return [(CAR, 1, CAR, 5), (CAR, 1, CAR, 5), (CAR, 2, CAR, id2), (CAR, 2, CAR, id2), (PED, 3, PED, 0),
                (R, 0, R, 0)]

    return {"s": [frame(6), frame(7)], "t": [[(PED, 1, PED, 9), (PED, 1, PED, 9), (FREE, 0, FREE, 0)]]}


@pytest.mark.parametrize("protocol, ped_in_s", [("lags", 0.0), ("step", 1.0)])
def test_per_class_aq_hand_made(protocol, ped_in_s):
    # lags: the id-less ped prediction is no track, so ped gt 3 scores 0. step: predicted ped id 0 is
    # one track of class ped (2 voxels, TPA 2, IoU 1), so it scores 1.
    r = run(_per_class_scenes(), protocol)
    assert close(r["per_class_AQ"][CAR], (1 + 0.5) / 2)
    assert close(r["per_class_AQ"][PED], (ped_in_s + 1) / 2)
    assert r["per_class_AQ"][R] is None and r["per_class_AQ"][BLD] is None and r["per_class_AQ"][FREE] is None
    assert r["per_class_num_gt_tracks"] == [0, 2, 2, 0, 0]
    assert close(r["AQ"], (1 + 0.5 + ped_in_s + 1) / 4)      # the pooled AQ over the same 4 tracks
    text = format_table(r)
    car_aq = f"{100 * 0.75:.2f}"
    assert any(line.split()[:1] == ["car"] and line.split()[2:] == [car_aq, "2"] for line in text.splitlines())


def test_per_class_aq_takes_the_majority_class_of_a_gt_track():
    # gt id 4 on 3 car voxels and 1 ped voxel (lags keys tracks by id): one track, class car.
    r = run({"s": [[(CAR, 4, CAR, 8)] * 3 + [(PED, 4, PED, 8)]]})
    assert r["per_class_num_gt_tracks"][CAR] == 1 and r["per_class_num_gt_tracks"][PED] == 0
    assert close(r["per_class_AQ"][CAR], 1.0) and r["per_class_AQ"][PED] is None


def test_merge_of_disjoint_scenes_equals_one_stream():
    scenes = _per_class_scenes()
    one = run(scenes, per_scene=True)
    a, b = metrics(per_scene=True), metrics(per_scene=True)
    for f in scenes["s"]:
        feed(a, "s", f)
    for f in scenes["t"]:
        feed(b, "t", f)
    merged = a.merge(b).compute()
    for k, v in one.items():
        if isinstance(v, float):
            assert close(merged[k], v), k
        else:
            assert merged[k] == v, k
    with pytest.raises(ValueError, match="scored by both"):
        a.merge(b)
    with pytest.raises(ValueError, match="set up differently"):
        metrics().merge(metrics("step"))
    with pytest.raises(TypeError, match="PanopticTrackingMetrics"):
        metrics().merge({})
