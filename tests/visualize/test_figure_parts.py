"""The pieces behind tools/make_figures.py: PCA colours, hidden voxels, frame choices, slot tracks."""
import numpy as np
import pytest

from sgetaichi.visualize.hidden import best_window, hidden_voxels, voxel_centres
from sgetaichi.visualize.make import figure_frames, parse_frames, strip_frames
from sgetaichi.visualize.pca import FeaturePCA


# ------------------------------------------------------------------------- PCA colours
def _features(seed=0, n=200, d=8):
    rng = np.random.default_rng(seed)
    # strong variance along e0, less along e1, little along e2, noise elsewhere; offset from 0
    x = rng.normal(size=(n, d)) * np.array([5.0, 2.0, 1.0] + [0.05] * (d - 3)) + 10.0
    return x


def test_pca_is_deterministic_and_its_components_are_sign_fixed():
    frames = [_features(0), _features(1)]
    a, b = FeaturePCA(normalize=False).fit(frames), FeaturePCA(normalize=False).fit(frames)
    np.testing.assert_array_equal(a.colors(frames[0]), b.colors(frames[0]))
    # the first component is the direction of largest variance, its largest loading positive
    assert abs(a.components[0, 0]) > 0.99 and a.components[0, 0] > 0
    # flipping the data's sign flips the projections, not the components' orientation rule
    c = FeaturePCA(normalize=False).fit([-f for f in frames])
    assert np.all(c.components[np.arange(3), np.argmax(np.abs(c.components), axis=1)] > 0)
    rgb = a.colors(frames[1])
    assert rgb.shape == (200, 3) and rgb.min() >= 0.0 and rgb.max() <= 1.0
    assert rgb.std(axis=0).min() > 0.1          # three channels in use


def test_pca_colours_compare_across_frames():
    """One fit over all frames: a feature has the same colour in whichever frame it appears, and the
    colours of one frame do not depend on the order of the frames nor on a frame's row order."""
    f0, f1 = _features(0), _features(1)
    f1[:10] = f0[:10]                                          # ten features present in both frames
    pca = FeaturePCA().fit([f0, f1])
    np.testing.assert_array_equal(pca.colors(f0)[:10], pca.colors(f1)[:10])
    swapped = FeaturePCA().fit([f1, f0[::-1]])
    np.testing.assert_allclose(swapped.colors(f0), pca.colors(f0), atol=1e-9)
    # a fit on one frame alone scales the colours differently: the joint fit is what makes them comparable
    alone = FeaturePCA().fit([f1 * np.array([1.0] * 4 + [30.0] * 4)])
    assert not np.allclose(alone.colors(f0), pca.colors(f0))


def test_pca_normalises_feature_norms_by_default():
    x = _features(2)
    pca = FeaturePCA().fit([x])
    scaled = x * np.linspace(1.0, 50.0, len(x))[:, None]      # norms grow, directions stay
    np.testing.assert_allclose(pca.colors(scaled), pca.colors(x), atol=1e-9)
    assert not np.allclose(FeaturePCA(normalize=False).fit([x]).colors(scaled), pca.colors(x))


def test_pca_rejects_too_few_features():
    with pytest.raises(ValueError, match="N >= 2"):
        FeaturePCA().fit([np.zeros((1, 4))])
    with pytest.raises(RuntimeError, match="before fit"):
        FeaturePCA().colors(np.zeros((2, 4)))


# ------------------------------------------------------------------------- hidden voxels
SHAPE = (6, 5, 2)
ORIGIN = (-3.0, -2.5, 0.0)   # voxel 1 m: x index i covers [-3 + i, -2 + i)


def _pose(tx=0.0, yaw=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[0, 3] = tx
    return m


def _masks(*sets):
    out = np.zeros((len(sets),) + SHAPE, bool)
    for t, vox in enumerate(sets):
        for v in vox:
            out[(t,) + v] = True
    return out


def test_seen_then_occluded_voxels_are_hidden_never_seen_ones_are_not():
    a, b, c = (1, 1, 0), (4, 3, 1), (2, 2, 0)
    masks = _masks({a, c}, {c}, {c})      # a seen at frame 0 only; b never; c always visible
    hid = hidden_voxels(masks, np.stack([_pose()] * 3), ORIGIN, 1.0)
    assert hid.dtype == bool and hid.shape == (3,) + SHAPE
    assert not hid[0].any()                              # nothing earlier than the first frame
    assert hid[1][a] and hid[2][a]                       # seen at some earlier frame, not visible now
    assert not hid[1][b] and not hid[2][b]               # never seen
    assert not hid[1][c]                                 # visible now: not hidden
    assert hid[1].sum() == 1 and hid[2].sum() == 1


def test_hidden_voxels_follow_ego_motion_and_drop_what_leaves_the_grid():
    a, edge = (3, 2, 0), (0, 2, 0)
    masks = _masks({a, edge}, set())
    # the ego drives 1 m forward (+x): a point fixed in the world is 1 m further back in the new ego frame
    hid = hidden_voxels(masks, np.stack([_pose(), _pose(tx=1.0)]), ORIGIN, 1.0)
    assert hid[1][(2, 2, 0)] and not hid[1][a]
    assert hid[1].sum() == 1                             # `edge` went to x index -1: dropped
    # a quarter turn to the left, on a grid whose centres are half-integers on both axes: the point
    # ahead-left at (1.5, 0.5) is then ahead-right, at (0.5, -1.5)
    origin = (-3.0, -3.0, 0.0)
    m = np.zeros((2, 6, 6, 2), bool)
    m[0, 4, 3, 0] = True
    hid = hidden_voxels(m, np.stack([_pose(), _pose(yaw=np.pi / 2)]), origin, 1.0)
    assert [tuple(v) for v in np.argwhere(hid[1])] == [(3, 1, 0)]
    np.testing.assert_allclose(voxel_centres([[3, 1, 0]], origin, 1.0), [[0.5, -1.5, 0.5]])


def test_a_voxel_seen_at_any_earlier_frame_stays_hidden_and_floor_indexing_is_used():
    a = (2, 2, 1)
    masks = _masks({a}, {a}, set())          # seen at frames 0 and 1, occluded at 2
    poses = np.stack([_pose(), _pose(), _pose(tx=0.49)])   # centre 0.5 -> 0.01 along x: the same voxel?
    hid = hidden_voxels(masks, poses, ORIGIN, 1.0)
    # centre x = -3 + 2.5 = -0.5; in frame 2 it is at -0.99: floor((-0.99 + 3) / 1) = 2, the same voxel
    assert hid[2][a] and hid[2].sum() == 1
    with pytest.raises(ValueError, match="ego_to_global"):
        hidden_voxels(masks, poses[:2], ORIGIN, 1.0)


def test_best_window_and_strip_frames():
    counts = [0, 5, 1, 9, 9, 0, 2]
    assert best_window(counts, 2) == 3 and best_window(counts, 3) == 2 and best_window(counts, 10) == 0
    assert strip_frames(counts, 2) == [3, 4]
    assert strip_frames(counts, 2, step=2) == [1, 3]      # 5 + 9 beats 1 + 9 and 9 + 2
    assert strip_frames([0, 1], 4) == [0, 1]


def test_figure_frames_and_parsing():
    assert figure_frames(40) == [0, 4, 8, 12]
    assert figure_frames(6, every=2, num_frames=5) == [0, 2, 4]
    assert figure_frames(40, frames=[8, 0, 8]) == [0, 8]
    with pytest.raises(ValueError, match="outside"):
        figure_frames(5, frames=[5])
    assert parse_frames("0, 4,8") == [0, 4, 8] and parse_frames(None) is None
    with pytest.raises(ValueError, match="integers"):
        parse_frames("0,a")


# ------------------------------------------------------------------------- slot tracks
def test_slot_tracks_use_the_first_frame_and_a_static_slot_does_not_move():
    from sgetaichi.visualize.figures import sample_tracks, slot_tracks, step_lengths
    from sgetaichi.visualize.scene_run import FrameGaussians, FrameRecord

    world = np.array([[10.0, 2.0, 0.5], [5.0, -3.0, 1.0]])   # two points fixed in the world
    recs = []
    for t in range(3):
        pose = _pose(tx=2.0 * t, yaw=0.1 * t)
        inv = np.linalg.inv(pose)
        pts = world + [[0.0, 0.0, 0.0], [0.0, 1.0 * t, 0.0]]   # slot 1 drifts 1 m per frame (world y)
        ego = pts @ inv[:3, :3].T + inv[:3, 3]
        g = FrameGaussians(means=ego.astype(np.float32), scales=np.ones((2, 3)), opacities=np.ones(2),
                           feats=np.eye(2), classes=np.array([4, 11]), rho=np.array([0.5, 0.2]),
                           slot_id=np.array([7, 8]))
        z = np.zeros((2, 2, 2))
        recs.append(FrameRecord("s", t, f"tok{t}", pose, z, z, z.astype(bool), z, z, g, z))
    tracks = slot_tracks(recs, 0, 2)
    assert sorted(tracks) == [7, 8] and [f for f, *_ in tracks[7]] == [0, 1, 2]
    np.testing.assert_allclose([p for _, p, _, _ in tracks[7]], [world[0]] * 3, atol=1e-5)
    steps = step_lengths(tracks)
    assert np.allclose(np.sort(steps)[:2], 0.0, atol=1e-5) and np.allclose(np.sort(steps)[2:], 1.0, atol=1e-5)
    assert sample_tracks(tracks, 1, seed=0) == sample_tracks(tracks, 1, seed=0)
    assert sample_tracks(tracks, 5) == [7, 8]
    recs[0].gaussians.slot_id = None
    with pytest.raises(ValueError, match="streaming"):
        slot_tracks(recs, 0, 2)


def test_hidden_scores_count_only_the_hidden_voxels():
    from sgetaichi.visualize.figures import hidden_scores

    free, car, road = 17, 4, 11
    gt = np.full((4, 1, 1), free)
    gt[0], gt[1], gt[2] = car, road, road          # voxel 3 free
    pred = np.array([car, free, car, road]).reshape(4, 1, 1)
    hidden = np.array([True, True, True, True]).reshape(4, 1, 1)
    s = hidden_scores(pred, gt, hidden, free, [car])
    # occupied GT {0, 1, 2}, predicted {0, 2, 3}: IoU 2 / 4; classes right on 0 only: 1 / 3; the car: 1 / 1
    assert s == {"hidden": 4, "gt_occupied": 3, "gt_things": 1, "iou": 0.5, "accuracy": pytest.approx(1 / 3),
                 "thing_accuracy": 1.0}
    hidden[0] = False                               # the visible car is not scored
    s = hidden_scores(pred, gt, hidden, free, [car])
    assert s["gt_things"] == 0 and np.isnan(s["thing_accuracy"]) and s["iou"] == pytest.approx(1 / 3)
