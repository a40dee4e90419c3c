"""Tracker, panoptic fusion, matching and loss terms on hand-made cases."""
import torch

from sgetaichi.models.labels import LabelSpace
from sgetaichi.models.losses import dice_loss, gaussian_semantic_loss
from sgetaichi.models.matching import build_segments, match_queries, sample_points
from sgetaichi.models.panoptic import panoptic_fusion, voxel_head_fusion
from sgetaichi.models.tracker import init_tracks, output_ids, reset_tracks, slots_to_instances, step_tracks, update_tracks

from synthetic import TABLE

LABELS = LabelSpace(TABLE)
CAR, ROAD = TABLE.id_of("car"), TABLE.id_of("driveable_surface")


def test_ids_kept_for_a_perfectly_detected_object():
    tr = init_tracks(1, 4)
    det = torch.tensor([[False, True, False, False]])
    ids = []
    for _ in range(5):
        tr = update_tracks(tr, det, max_missed=2)
        ids.append(int(tr.track_ids[0, 1]))
    assert ids == [1, 1, 1, 1, 1]
    # a second object appearing later gets a new id, the first keeps its own
    tr = update_tracks(tr, torch.tensor([[True, True, False, False]]), 2)
    assert tr.track_ids[0].tolist() == [2, 1, 0, 0]


def test_track_ends_after_max_missed_frames():
    tr = update_tracks(init_tracks(1, 2), torch.tensor([[True, False]]), max_missed=2)
    none = torch.tensor([[False, False]])
    for _ in range(2):  # missed twice: still alive
        tr = update_tracks(tr, none, 2)
        assert int(tr.track_ids[0, 0]) == 1
    tr = update_tracks(tr, none, 2)  # third miss: ended
    assert int(tr.track_ids[0, 0]) == 0
    tr = update_tracks(tr, torch.tensor([[True, False]]), 2)
    assert int(tr.track_ids[0, 0]) == 2  # a re-detection is a new track


def test_reset_starts_ids_again_per_sequence():
    tr = update_tracks(init_tracks(2, 2), torch.ones(2, 2, dtype=torch.bool), 1)
    tr = reset_tracks(tr, torch.tensor([True, False]))
    assert tr.track_ids.tolist() == [[0, 0], [1, 2]] and tr.next_id.tolist() == [1, 3]
    slot = torch.tensor([[[-1, 0], [1, 1]]])
    assert slots_to_instances(slot, torch.tensor([[7, 9]])).tolist() == [[[0, 7], [9, 9]]]


def _space(shape=(4, 4, 2)):
    sem = torch.full(shape, TABLE.free_class)
    inst = torch.zeros(shape, dtype=torch.long)
    sem[:, :, 0] = ROAD
    sem[1:3, 1:3, 1] = CAR
    inst[1:3, 1:3, 1] = 5
    return sem, inst


def test_segments_of_things_and_stuff():
    sem, inst = _space()
    segs = build_segments(sem, inst, LABELS)
    assert segs.is_thing.tolist() == [True, False]
    assert segs.instance_ids.tolist() == [5, 0]
    assert LABELS.to_class(segs.labels).tolist() == [CAR, ROAD]
    assert segs.masks.sum(1).tolist() == [4, 16]
    valid = torch.ones_like(sem, dtype=torch.bool)
    valid[0] = False
    assert build_segments(sem, inst, LABELS, valid).masks.sum(1).tolist() == [4, 12]


def test_matching_keeps_tracked_queries_and_matches_the_rest():
    sem, inst = _space()
    segs = build_segments(sem, inst, LABELS)
    pts = torch.arange(sem.numel())
    targets = segs.masks[:, pts]
    q, c = 5, LABELS.num_nonfree + 1  # 3 instance + 2 semantic queries
    logits = torch.zeros(q, c)
    point_logits = torch.full((q, len(pts)), -5.0)
    point_logits[0] = torch.where(targets[0], 5.0, -5.0)  # query 0 fits the car best...
    point_logits[3] = torch.where(targets[1], 5.0, -5.0)
    cfg = {"class": 2.0, "mask": 5.0, "dice": 5.0}
    free = torch.full((3,), -1)
    a = match_queries(logits, point_logits, targets, segs, 3, free, cfg)
    assert a.tolist() == [0, 3]
    # ...but slot 2 tracked instance 5 last frame, so it keeps it
    a = match_queries(logits, point_logits, targets, segs, 3, torch.tensor([-1, -1, 5]), cfg)
    assert a.tolist() == [2, 3]


def test_panoptic_fusion_assigns_voxels_to_confident_queries():
    d = 2
    feats = torch.zeros(1, d, 2, 2, 1)
    feats[0, 0, 0] = 1.0  # x = 0 row: channel 0
    feats[0, 1, 1, 0] = 1.0  # voxel (1, 0): channel 1
    embed = torch.tensor([[[10.0, -10.0], [-10.0, 10.0], [10.0, 10.0]]])
    c = LABELS.num_nonfree + 1
    logits = torch.full((1, 3, c), -10.0)
    logits[0, 0, LABELS.to_index(torch.tensor(CAR))] = 10.0   # instance query 0: car
    logits[0, 1, LABELS.to_index(torch.tensor(ROAD))] = 10.0  # instance query 1: road (stuff)
    logits[0, 2, -1] = 10.0                                   # query 2: no object
    sem, slot, det, score = panoptic_fusion(logits, embed, feats, LABELS, 2, {"score_threshold": 0.3,
                                                                               "mask_threshold": 0.5})
    assert sem[0, :, :, 0].tolist() == [[CAR, CAR], [ROAD, TABLE.free_class]]
    assert slot[0, :, :, 0].tolist() == [[0, 0], [-1, -1]]
    assert det.tolist() == [[True, False]]
    assert score.shape == (1, 2) and bool((score > 0.99).all())


def test_voxel_head_fusion_takes_classes_from_the_head_and_ids_from_thing_queries():
    """semantics: voxel_head: the head's argmax per voxel; its thing voxels go to the best thing query."""
    d, c = 2, LABELS.num_nonfree
    feats = torch.zeros(1, d, 3, 1, 1)
    feats[0, 0, 0], feats[0, 1, 1], feats[0, :, 2] = 1.0, 1.0, -1.0
    # query 0 (car) covers voxel 0 only; query 1 (car) voxel 1 only; query 2 is road (stuff);
    # both masks are at 0.5 on voxel 2 (none above the threshold), yet the head calls it car:
    # it still goes to a car query, the higher-scoring one
    embed = torch.tensor([[[4.0, -4.0], [-4.0, 4.0], [4.0, 4.0]]])
    logits = torch.full((1, 3, c + 1), -10.0)
    car_i, road_i = int(LABELS.to_index(torch.tensor(CAR))), int(LABELS.to_index(torch.tensor(ROAD)))
    logits[0, 0, car_i] = logits[0, 1, car_i] = logits[0, 2, road_i] = 10.0
    logits[0, 1, car_i] = 2.0                     # query 1: a car scoring a little below query 0
    vox = torch.full((1, c + 1, 3, 1, 1), -5.0)
    vox[0, car_i, 0], vox[0, car_i, 1], vox[0, car_i, 2] = 5.0, 5.0, 5.0
    cfg = {"score_threshold": 0.3, "mask_threshold": 0.5}
    sem, slot, det, score = voxel_head_fusion(vox, logits, embed, feats, LABELS, 3, cfg)
    assert sem[0, :, 0, 0].tolist() == [CAR, CAR, CAR]
    assert slot[0, :, 0, 0].tolist() == [0, 1, 0]
    assert det.tolist() == [[True, True, False]]    # the road query owns no thing voxel
    # a voxel the head calls road or free is that, with no instance, whatever the masks say
    vox[0, car_i, 1], vox[0, road_i, 1] = -5.0, 5.0
    vox[0, car_i, 2], vox[0, -1, 2] = -5.0, 5.0
    sem, slot, det, _ = voxel_head_fusion(vox, logits, embed, feats, LABELS, 3, cfg)
    assert sem[0, :, 0, 0].tolist() == [CAR, ROAD, TABLE.free_class]
    assert slot[0, :, 0, 0].tolist() == [0, -1, -1] and det.tolist() == [[True, False, False]]
    # no thing query above the threshold: the car voxel keeps its class and gets no instance
    sem, slot, det, _ = voxel_head_fusion(vox, logits, embed, feats, LABELS, 3, {**cfg, "score_threshold": 1.0})
    assert sem[0, 0, 0, 0] == CAR and slot[0, 0, 0, 0] == -1 and not bool(det.any())


def test_panoptic_fusion_stuff_label_sum_keeps_a_class_its_queries_lean_to():
    """One voxel. Query A (sidewalk 0.5, terrain 0.3, mask 0.95) owns it (0.475 against B's
    0.9 * 0.45 = 0.405); query B is terrain 0.9 with mask 0.45. "owner": sidewalk. "sum":
    terrain 0.3 * 0.95 + 0.9 * 0.45 = 0.69 beats sidewalk 0.5 * 0.95 + 0.05 * 0.45 = 0.50."""
    side, terr = TABLE.id_of("sidewalk"), TABLE.id_of("terrain")
    i_side, i_terr = int(LABELS.to_index(torch.tensor(side))), int(LABELS.to_index(torch.tensor(terr)))
    feats = torch.ones(1, 1, 1, 1, 1)
    embed = torch.logit(torch.tensor([[[0.95], [0.45]]]))  # mask logits of A and B at the voxel
    c = LABELS.num_nonfree + 1
    probs = torch.full((1, 2, c), 1e-4)
    probs[0, 0, i_side], probs[0, 0, i_terr], probs[0, 0, -1] = 0.5, 0.3, 0.2
    probs[0, 1, i_terr], probs[0, 1, i_side], probs[0, 1, -1] = 0.9, 0.05, 0.05
    logits = probs.log()
    cfg = {"score_threshold": 0.3, "mask_threshold": 0.5}
    owner = panoptic_fusion(logits, embed, feats, LABELS, 0, {**cfg, "stuff_label": "owner"})[0]
    summed = panoptic_fusion(logits, embed, feats, LABELS, 0, {**cfg, "stuff_label": "sum"})[0]
    assert owner.flatten().tolist() == [side]
    assert summed.flatten().tolist() == [terr]
    # below the mask threshold the voxel stays free in both modes
    weak = torch.logit(torch.tensor([[[0.4], [0.3]]]))
    for mode in ("owner", "sum"):
        sem = panoptic_fusion(logits, weak, feats, LABELS, 0, {**cfg, "stuff_label": mode})[0]
        assert sem.flatten().tolist() == [TABLE.free_class]
    try:
        panoptic_fusion(logits, embed, feats, LABELS, 0, {**cfg, "stuff_label": "vote"})
    except ValueError as e:
        assert "stuff_label" in str(e)
    else:
        raise AssertionError("an unknown stuff_label must raise")


def test_gaussian_semantic_loss_by_hand():
    c1 = LABELS.num_nonfree
    probs = torch.zeros(1, c1, 2, 1, 1)
    occ = torch.tensor([0.8, 0.1]).reshape(1, 2, 1, 1)
    probs[0, 3, 0] = 0.6  # alpha * p(class 3) at voxel 0
    target = torch.tensor([3, c1]).reshape(1, 2, 1, 1)  # voxel 1 is free
    got = gaussian_semantic_loss(probs, occ, target, None, 0.25)
    want = (-torch.log(torch.tensor(0.6)) - 0.25 * torch.log(torch.tensor(0.9))) / 1.25
    assert torch.allclose(got, want)


def test_dice_loss_perfect_and_opposite():
    t = torch.tensor([[1.0, 0.0, 1.0]])
    assert float(dice_loss(torch.tensor([[20.0, -20.0, 20.0]]), t)) < 1e-6
    assert float(dice_loss(torch.tensor([[-20.0, 20.0, -20.0]]), t)) > 0.7


def test_balanced_point_sampling_gives_small_segments_their_share():
    sem = torch.full((20, 20, 4), ROAD)
    sem[..., 1:] = TABLE.free_class
    inst = torch.zeros_like(sem)
    sem[2:4, 2:4, 1], inst[2:4, 2:4, 1] = CAR, 7  # a 4-voxel car beside 400 road voxels
    segs = build_segments(sem, inst, LABELS)
    car = segs.masks[segs.labels == LABELS.to_index(torch.tensor(CAR))][0]
    n = 4000
    def car_share(frac):
        g = torch.Generator().manual_seed(0)
        p = sample_points(sem, LABELS, None, n, g, 0.5, segs, frac)
        assert p.shape == (n,) and bool((p >= 0).all() & (p < sem.numel()).all())
        occ = p[:n // 2]
        assert bool((sem.reshape(-1)[occ] != TABLE.free_class).all())  # the occupied share stays occupied
        return float(car[occ].float().mean())
    assert car_share(0.0) < 0.03  # uniform: ~4/404 of the occupied points
    assert abs(car_share(1.0) - 0.5) < 0.05  # balanced over the 2 segments
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert torch.equal(sample_points(sem, LABELS, None, 100, g1, 0.5, segs, 0.5),
                       sample_points(sem, LABELS, None, 100, g2, 0.5, segs, 0.5))
    try:
        sample_points(sem, LABELS, None, 100, g1, 0.5, None, 0.5)
    except ValueError as e:
        assert "segments" in str(e)
    else:
        raise AssertionError("balanced sampling without segments must raise")


LAGS_TRACKER = {"max_missed": 7, "new_score": 0.4, "record_score": 0.4, "output_score": 0.2}


def test_tracker_life_cycle_with_the_lags_thresholds():
    """Born above 0.4, written out above 0.2, kept up to 7 unseen frames, then ended; ids never reused."""
    tr = init_tracks(1, 2)

    def step(s0, s1=0.0):
        nonlocal tr
        tr, shown = step_tracks(tr, torch.tensor([[s0, s1]]), LAGS_TRACKER)
        return int(tr.track_ids[0, 0]), int(shown[0, 0])

    assert step(0.39) == (0, 0)     # below the new-track score: no track
    assert step(0.41) == (1, 1)     # born
    assert step(0.30) == (1, 1)     # kept and written out (> 0.2) but not seen (< 0.4): miss 1
    assert int(tr.missed[0, 0]) == 1
    assert step(0.45) == (1, 1) and int(tr.missed[0, 0]) == 0  # seen again: misses reset
    for k in range(1, 8):           # 7 frames unseen and below the output score: alive, silent
        assert step(0.1 if k % 2 else 0.0) == (1, 0), k
        assert int(tr.missed[0, 0]) == k
    assert step(0.15) == (0, 0)     # the 8th unseen frame ends it
    assert step(0.19) == (0, 0)     # a free slot below 0.4 does not start one
    assert step(0.9, 0.9) == (2, 2)  # a new object in the same slot: id 2, never 1 again
    assert int(tr.track_ids[0, 1]) == 3 and int(tr.next_id[0]) == 4
    # thresholds are strict: exactly 0.4 starts nothing
    fresh = update_tracks(init_tracks(1, 1), torch.tensor([[0.4]]), 7, 0.4, 0.4)
    assert int(fresh.track_ids[0, 0]) == 0


def test_ids_are_never_reused_within_a_scene():
    g = torch.Generator().manual_seed(0)
    tr = init_tracks(2, 6)
    seen = [set(), set()]
    for t in range(60):
        tr, _ = step_tracks(tr, torch.rand(2, 6, generator=g) * 0.6, LAGS_TRACKER)
        for b in range(2):
            live = tr.track_ids[b]
            ids = live[live > 0].tolist()
            assert len(ids) == len(set(ids))  # one slot per id
            born = set(ids) - seen[b]
            assert all(i > max(seen[b], default=0) for i in born)  # new ids only ever grow
            seen[b] |= set(ids)
    assert min(len(s) for s in seen) > 6  # tracks did end and new ones start
    tr = reset_tracks(tr, torch.tensor([True, False]))
    assert int(tr.next_id[0]) == 1 and int(tr.next_id[1]) > 6  # a new scene starts again at 1


def test_output_ids_with_zero_thresholds_is_the_detected_or_not_cycle():
    det = torch.tensor([[True, False, True]])
    tr = update_tracks(init_tracks(1, 3), det, 3)
    assert output_ids(tr, det).tolist() == [[1, 0, 2]]
    tr2, shown = step_tracks(init_tracks(1, 3), torch.where(det, 0.31, 0.0),
                             {"max_missed": 3, "new_score": 0.0, "record_score": 0.0, "output_score": 0.0})
    assert torch.equal(tr2.track_ids, tr.track_ids) and shown.tolist() == [[1, 0, 2]]


def _one_hot_volume(n):
    """(1, n, n, 1, 1) features: voxel x reads channel x, so a query's mask logits are its embedding."""
    return torch.eye(n).reshape(1, n, n, 1, 1)


def _logits(probs_per_query, c_index, activation="sigmoid"):
    """(1, Q, C+1) class logits where query q has probability p of class c_index[q]."""
    c = LABELS.num_nonfree + 1
    if activation == "sigmoid":
        lg = torch.full((1, len(probs_per_query), c), -20.0)
        for q, (p, ci) in enumerate(zip(probs_per_query, c_index)):
            lg[0, q, ci] = torch.logit(torch.tensor(p))
        return lg
    raise AssertionError(activation)


def test_fusion_sigmoid_scores_and_class_threshold():
    car = int(LABELS.to_index(torch.tensor(CAR)))
    feats = _one_hot_volume(2)
    embed = torch.logit(torch.tensor([[[0.9, 0.9]]]))  # one query, both voxels at mask 0.9
    cfg = {"score_threshold": 0.2, "mask_threshold": 0.5, "class_activation": "sigmoid"}
    lg = _logits([0.25], [car])
    lg[0, 0, -1] = 20.0  # a confident "no object" logit: ignored by sigmoid scores...
    sem, slot, det, score = panoptic_fusion(lg, embed, feats, LABELS, 1, cfg)
    assert sem.flatten().tolist() == [CAR, CAR] and det.tolist() == [[True]]
    assert abs(float(score[0, 0]) - 0.25) < 1e-5
    # ...but it wins under softmax, where the car probability is tiny
    sem = panoptic_fusion(lg, embed, feats, LABELS, 1, {**cfg, "class_activation": "softmax"})[0]
    assert sem.flatten().tolist() == [TABLE.free_class] * 2
    # a score of 0.25 is dropped by a threshold of 0.3
    sem, _, det, _ = panoptic_fusion(lg, embed, feats, LABELS, 1, {**cfg, "score_threshold": 0.3})
    assert sem.flatten().tolist() == [TABLE.free_class] * 2 and det.tolist() == [[False]]
    try:
        panoptic_fusion(lg, embed, feats, LABELS, 1, {**cfg, "class_activation": "relu"})
    except ValueError as e:
        assert "class_activation" in str(e)
    else:
        raise AssertionError("an unknown class_activation must raise")


def test_fusion_argmax_of_class_times_mask_and_the_mask_threshold():
    car, truck = (int(LABELS.to_index(torch.tensor(TABLE.id_of(n)))) for n in ("car", "truck"))
    feats = _one_hot_volume(3)
    # voxel 0: A 0.9 * 0.6 = 0.54 beats B 0.5 * 0.99 = 0.495 although B's mask is larger;
    # voxel 1: B wins (0.5 * 0.9 against 0.9 * 0.3); voxel 2: A wins but its mask 0.45 < 0.5: free
    embed = torch.logit(torch.tensor([[[0.6, 0.3, 0.45], [0.99, 0.9, 0.1]]]))
    lg = _logits([0.9, 0.5], [car, truck])
    cfg = {"score_threshold": 0.2, "mask_threshold": 0.5, "class_activation": "sigmoid"}
    sem, slot, det, _ = panoptic_fusion(lg, embed, feats, LABELS, 2, cfg)
    assert sem.flatten().tolist() == [CAR, TABLE.id_of("truck"), TABLE.free_class]
    assert slot.flatten().tolist() == [0, 1, -1] and det.tolist() == [[True, True]]


def test_fusion_overlap_filter_drops_a_query_mostly_covered_by_another():
    car = int(LABELS.to_index(torch.tensor(CAR)))
    feats = _one_hot_volume(5)
    # A (score 0.9) occupies voxels 0-3; B (score 0.5) occupies voxels 1-4 and wins only voxel 4
    # (A's 0.9 * 0.8 beats B's 0.5 * 0.9 on 1-3): B's winning region is 1/4 of its occupied one
    a = [0.8, 0.8, 0.8, 0.8, 0.1]
    b = [0.1, 0.9, 0.9, 0.9, 0.9]
    embed = torch.logit(torch.tensor([[a, b]]))
    lg = _logits([0.9, 0.5], [car, car])
    base = {"score_threshold": 0.2, "mask_threshold": 0.5, "class_activation": "sigmoid"}
    sem, slot, det, _ = panoptic_fusion(lg, embed, feats, LABELS, 2, base)  # filter off
    assert slot.flatten().tolist() == [0, 0, 0, 0, 1] and det.tolist() == [[True, True]]
    for thr, kept in ((0.8, False), (0.25, False), (0.24, True)):  # 1/4 <= 0.25 drops it: "<=" is inclusive
        sem, slot, det, _ = panoptic_fusion(lg, embed, feats, LABELS, 2, {**base, "overlap_threshold": thr})
        assert slot.flatten().tolist()[:4] == [0, 0, 0, 0], thr
        assert slot.flatten().tolist()[4] == (1 if kept else -1), thr
        assert sem.flatten().tolist()[4] == (CAR if kept else TABLE.free_class), thr
        assert det.tolist() == [[True, kept]], thr
