"""Hand-made cases for the hidden-voxel figures (PanopticTrackingMetrics(hidden=True), sgetaichi.metrics.hidden).

Classes: 0 road (stuff), 1 car (thing), 2 building (stuff), 3 free. Grids are small, 1 m voxels,
origin (0, 0, 0) unless a case says otherwise, so the voxel [i, j, k] spans [i, i+1) x [j, j+1) x [k, k+1)
and has its centre at (i + 0.5, j + 0.5, k + 0.5). Every expected value is worked out in the comments.
"""
import math

import numpy as np
import pytest

from sgetaichi.metrics import PanopticTrackingMetrics, format_hidden
from sgetaichi.metrics.hidden import SceneVisibility, age_bin, voxels_containing

R, CAR, BLD, FREE = 0, 1, 2, 3
IGN = 255
SHAPE = (6, 3, 2)
GRID = {"range": [0.0, 0.0, 0.0, 6.0, 3.0, 2.0], "voxel_size": 1.0}


def metrics(hidden=True, grid=GRID, **kw):
    return PanopticTrackingMetrics(4, [CAR], FREE, IGN, hidden=hidden, grid=grid, **kw)


def pose(x=0.0, y=0.0, yaw=0.0):
    """ego_to_global of an ego at (x, y) heading ``yaw`` radians."""
    t = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = x, y
    return t


def cam(*voxels, shape=SHAPE):
    m = np.zeros(shape, bool)
    for v in voxels:
        m[v] = True
    return m


def feed(m, scene, gt, pred, camera, ego, valid=None):
    zeros = np.zeros(gt.shape, np.int64)
    m.update(scene, pred, zeros, gt, zeros, valid, camera_mask=camera, ego_to_global=ego)


def free(shape=SHAPE):
    return np.full(shape, FREE, np.uint8)


def close(a, b):
    return a == pytest.approx(b, abs=1e-12)


def test_seen_then_occluded_counts_never_seen_does_not():
    gt, pred = free(), free()
    gt[1, 0, 0] = R                     # seen in frame 0, hidden in frame 1, predicted right
    pred[1, 0, 0] = R
    pred[2, 0, 0] = R                   # seen in frame 0 (gt free), hidden in frame 1, predicted road: a FP
    gt[5, 2, 1], pred[5, 2, 1] = BLD, R  # never seen by any camera: wrong, and must not count
    m = metrics()
    feed(m, "a", gt, pred, cam((0, 0, 0), (1, 0, 0), (2, 0, 0)), pose())
    r0 = m.compute()
    assert r0["num_hidden_voxels"] == 0 and r0["mIoU_hidden"] == 0.0   # the first frame has no past
    feed(m, "a", gt, pred, cam((0, 0, 0)), pose())   # (0, 0, 0) is visible again: not hidden
    r = m.compute()
    # hidden: (1,0,0) gt road -> road, (2,0,0) gt free -> road; road IoU 1 / (1 + 1) = 0.5
    assert r["num_hidden_voxels"] == 2
    assert close(r["mIoU_hidden"], 0.5) and r["per_class_IoU_hidden"] == [0.5, None, None, 0.0]
    assert close(r["IoU_hidden"], 0.5)            # occupied vs free: TP 1, FP 1
    assert r["mIoU_hidden_by_age"]["1-2"] == {"mIoU": 0.5, "IoU": 0.5, "num_voxels": 2}
    assert r["mIoU_hidden_by_age"]["3-5"]["num_voxels"] == 0 and r["mIoU_hidden_by_age"]["6+"]["mIoU"] == 0.0
    # the never-seen building is scored by the main figures (no valid mask) but not by the hidden ones
    assert r["per_class_IoU"][BLD] == 0.0
    # the option changes none of the other figures
    plain = metrics(hidden=False)
    feed(plain, "a", gt, pred, None, None)
    feed(plain, "a", gt, pred, None, None)
    p = plain.compute()
    assert "mIoU_hidden" not in p and {k: r[k] for k in p} == p
    assert "hidden voxels" in format_hidden(r) and "50.00" in format_hidden(r)


def test_a_new_scene_forgets_what_the_last_one_saw():
    gt = free()
    gt[1, 0, 0] = R
    m = metrics()
    feed(m, "a", gt, gt, cam((1, 0, 0)), pose())
    feed(m, "b", gt, gt, cam(), pose())          # scene b's first frame: nothing is hidden
    assert m.compute()["num_hidden_voxels"] == 0
    feed(m, "b", gt, gt, cam(), pose())
    assert m.compute()["num_hidden_voxels"] == 0


def test_hidden_voxels_ignore_the_valid_mask_but_not_ignore_labels():
    gt, pred = free(), free()
    gt[1, 0, 0] = pred[1, 0, 0] = R
    gt[2, 0, 0] = IGN                             # seen, then hidden, but labelled ignore: left out
    m = metrics()
    seen = cam((1, 0, 0), (2, 0, 0))
    feed(m, "a", gt, pred, seen, pose(), valid=seen)
    feed(m, "a", gt, pred, cam(), pose(), valid=cam())   # the camera protocol: valid = camera mask
    r = m.compute()
    assert r["num_hidden_voxels"] == 1 and r["mIoU_hidden"] == 1.0
    # the main figures count frame 0's valid non-ignore voxel (1, 0, 0) only (frame 1 has no valid voxel)
    assert r["num_voxels"] == 1


def test_ego_motion_moves_the_mask():
    # frame 0 sees voxel (2, 1, 0), centre (2.5, 1.5, 0.5); the ego then moves 1 m forward (+x), so in
    # frame 1 that point sits at (1.5, 1.5, 0.5): voxel (1, 1, 0) is hidden, (2, 1, 0) is not
    gt = free()
    gt[1, 1, 0], gt[2, 1, 0] = R, BLD
    pred = np.full(SHAPE, R, np.uint8)
    m = metrics()
    feed(m, "a", gt, pred, cam((2, 1, 0)), pose())
    feed(m, "a", gt, pred, cam(), pose(x=1.0))
    r = m.compute()
    assert r["num_hidden_voxels"] == 1
    assert r["per_class_IoU_hidden"][R] == 1.0 and r["per_class_IoU_hidden"][BLD] is None
    # without the motion the hidden voxel is (2, 1, 0): gt building predicted road
    still = metrics()
    feed(still, "a", gt, pred, cam((2, 1, 0)), pose())
    feed(still, "a", gt, pred, cam(), pose())
    s = still.compute()
    assert s["num_hidden_voxels"] == 1 and s["per_class_IoU_hidden"][BLD] == 0.0 and s["mIoU_hidden"] == 0.0
    # a seen voxel moved out of the grid is dropped: the ego moves 1 m forward past voxel (0, 0, 0)
    out = metrics()
    feed(out, "a", gt, pred, cam((0, 0, 0)), pose())
    feed(out, "a", gt, pred, cam(), pose(x=1.0))
    assert out.compute()["num_hidden_voxels"] == 0


def test_rotation_and_the_poses_product_by_hand():
    # grid origin (-3, -3, 0), 6 x 6 x 2; the ego turns 90 degrees left in place: a global point (x, y)
    # is at (y, -x) in the new ego frame. Voxel (4, 3, 0) has centre (1.5, 0.5, 0.5) -> (0.5, -1.5, 0.5)
    # -> voxel (3, 1, 0).
    shape = (6, 6, 2)
    grid = ((-3.0, -3.0, 0.0), 1.0)
    vis = SceneVisibility()
    vis.add(0, cam((4, 3, 0), shape=shape), pose(), np.array(grid[0]), grid[1])
    last = vis.last_seen(pose(yaw=math.pi / 2), np.array(grid[0]), grid[1], shape)
    assert np.argwhere(last >= 0).tolist() == [[3, 1, 0]] and last[3, 1, 0] == 0
    # both egos moved by the same global motion: only the relative pose matters
    g = pose(x=7.0, y=-2.0, yaw=0.3)
    vis = SceneVisibility()
    vis.add(0, cam((4, 3, 0), shape=shape), g, np.array(grid[0]), grid[1])
    last = vis.last_seen(g @ pose(yaw=math.pi / 2), np.array(grid[0]), grid[1], shape)
    assert np.argwhere(last >= 0).tolist() == [[3, 1, 0]]


def test_direct_warp_keeps_sub_voxel_motion_a_running_volume_would_lose():
    # the ego creeps 0.3 m (0.3 voxel) forward a frame; frame 0 saw voxel (3, 0, 0), centre x = 3.5.
    # In frame t that centre is at 3.5 - 0.3 t: t = 1 -> 3.2 (voxel 3), t = 2 -> 2.9 (voxel 2), ...,
    # t = 5 -> 2.0 (voxel 2, a point on the boundary belongs to the upper voxel), t = 6 -> 1.7 (voxel 1).
    # A volume warped frame to frame and re-voxelised would move 3.5 -> 3.2 -> back to 3.5 at every step
    # and stay in voxel 3 for ever.
    origin = np.zeros(3)
    vis = SceneVisibility()
    vis.add(0, cam((3, 0, 0)), pose(), origin, 1.0)
    want = {1: 3, 2: 2, 3: 2, 4: 2, 6: 1}
    for t, x in want.items():
        last = vis.last_seen(pose(x=0.3 * t), origin, 1.0, SHAPE)
        assert np.argwhere(last >= 0).tolist() == [[x, 0, 0]], t


def test_voxel_containment_is_floor_and_drops_points_outside():
    pts = np.array([[0.0, 0, 0], [0.999, 0.5, 0.5], [1.0, 0, 0], [-1e-9, 0, 0], [5.9, 2.9, 1.9], [6.0, 0, 0],
                    [0, 3.0, 0], [0, 0, -0.1]])
    flat = voxels_containing(pts, np.zeros(3), 1.0, SHAPE)
    assert [np.unravel_index(f, SHAPE) for f in flat.tolist()] == [(0, 0, 0), (0, 0, 0), (1, 0, 0), (5, 2, 1)]


def test_age_split_uses_the_latest_earlier_frame():
    # A = (0, 0, 0) seen in frames 0 and 3; B = (1, 0, 0) seen in frame 1; identity poses; frames 0..8.
    # A hidden at t = 1, 2 (ages 1, 2), visible at 3, hidden at 4..8 (ages 1..5):
    #   bins 1-2: t 1, 2, 4, 5 -> 4; 3-5: t 6, 7, 8 -> 3; 6+: none.
    # B hidden at t = 2..8 (ages 1..7): 1-2: t 2, 3 -> 2; 3-5: t 4, 5, 6 -> 3; 6+: t 7, 8 -> 2.
    # A is road, predicted right; B is a building, predicted right until t = 6 and as road from t = 7.
    A, B = (0, 0, 0), (1, 0, 0)
    gt = free()
    gt[A], gt[B] = R, BLD
    seen = {0: [A], 1: [B], 3: [A]}
    m = metrics()
    for t in range(9):
        pred = gt.copy()
        if t >= 7:
            pred[B] = R
        feed(m, "s", gt, pred, cam(*seen.get(t, [])), pose())
    r = m.compute()
    by = r["mIoU_hidden_by_age"]
    assert [by[k]["num_voxels"] for k in ("1-2", "3-5", "6+")] == [6, 6, 2]
    assert r["num_hidden_voxels"] == 14
    assert by["1-2"]["mIoU"] == 1.0 and by["3-5"]["mIoU"] == 1.0
    assert by["6+"]["mIoU"] == 0.0 and by["6+"]["IoU"] == 1.0     # B as road: wrong class, right occupancy
    # in all: road 7 right + 2 false positives -> 7/9; building 5 right of 7 -> 5/7
    assert close(r["mIoU_hidden"], (7 / 9 + 5 / 7) / 2) and r["IoU_hidden"] == 1.0
    assert age_bin(np.array([1, 2, 3, 5, 6, 40])).tolist() == [0, 0, 1, 1, 2, 2]


def test_merge_adds_the_hidden_counts():
    gt = free()
    gt[1, 0, 0] = R
    one, a, b = metrics(), metrics(), metrics()
    for m, scenes in ((one, "xy"), (a, "x"), (b, "y")):
        for s in scenes:
            feed(m, s, gt, gt, cam((1, 0, 0)), pose())
            feed(m, s, gt, gt, cam(), pose())
    merged = a.merge(b).compute()
    assert merged["num_hidden_voxels"] == one.compute()["num_hidden_voxels"] == 2
    with pytest.raises(ValueError, match="hidden"):
        metrics().merge(metrics(hidden=False))


def test_missing_or_bad_inputs_are_named_and_change_nothing():
    gt = free()
    m = metrics()
    feed(m, "a", gt, gt, cam((1, 0, 0)), pose())
    nan = pose()
    nan[0, 3] = float("nan")
    zeros = np.zeros(SHAPE, np.int64)
    cases = [(dict(camera_mask=cam(), ego_to_global=None), "ego_to_global is missing"),
             (dict(camera_mask=cam(), ego_to_global=nan), "ego_to_global has non-finite"),
             (dict(camera_mask=cam(), ego_to_global=np.eye(3)), r"ego_to_global must be a \(4, 4\)"),
             (dict(camera_mask=None, ego_to_global=pose()), "camera_mask is missing"),
             (dict(camera_mask=np.zeros((6, 3, 1), bool), ego_to_global=pose()), "camera_mask has shape")]
    for kw, msg in cases:
        with pytest.raises(ValueError, match=msg):
            m.update("a", gt, zeros, gt, zeros, **kw)
        assert m.compute()["num_frames"] == 1        # the bad frame was not counted
    with pytest.raises(ValueError, match="scene 'a' frame 1"):
        m.update("a", gt, zeros, gt, zeros, camera_mask=cam(), ego_to_global=nan)
    no_grid = metrics(grid=None)
    with pytest.raises(ValueError, match="no grid"):
        feed(no_grid, "a", gt, gt, cam(), pose())
    no_grid.update("a", gt, zeros, gt, zeros, camera_mask=cam(), ego_to_global=pose(), grid=GRID)  # per frame
    with pytest.raises(ValueError, match="voxel_size"):
        metrics(grid={"range": [0, 0, 0, 1, 1, 1], "voxel_size": 0})
