"""The single-frame stage's 3D flip / rotation keeps images, geometry and voxel labels consistent."""
import math

import numpy as np
import pytest
import torch

from sgetaichi.training.augment import SceneAugment, apply_transform, scene_transform

ORIGIN = (-4.0, -4.0, -1.0)
VS = 0.5
SHAPE = (16, 16, 3)
FREE = 17


def centre(ix, iy, iz):
    return torch.tensor([ORIGIN[0] + (ix + 0.5) * VS, ORIGIN[1] + (iy + 0.5) * VS, ORIGIN[2] + (iz + 0.5) * VS])


def make_item(gen):
    sem = torch.full(SHAPE, FREE, dtype=torch.uint8)
    sem[10, 3, 1] = 4
    sem[2, 12, 0] = 11
    inst = torch.zeros(SHAPE, dtype=torch.int64)
    inst[10, 3, 1] = 7
    yaw = 0.3
    cam_to_ego = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    cam_to_ego[:, :3, 3] = torch.tensor([[1.0, 0.5, 1.6], [-0.5, -0.2, 1.5]], dtype=torch.float64)
    cam_to_ego[0, :2, :2] = torch.tensor([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    ego_to_global = torch.eye(4, dtype=torch.float64)
    ego_to_global[:3, 3] = torch.tensor([100.0, -20.0, 0.0])
    return {"images": torch.rand(2, 3, 4, 6, generator=gen), "cam_to_ego": cam_to_ego,
            "ego_to_global": ego_to_global, "ego_motion": torch.eye(4, dtype=torch.float64),
            "semantics": sem, "instances": inst, "mask_camera": torch.ones(SHAPE, dtype=torch.uint8),
            "mask_lidar": np.ones(SHAPE, dtype=np.uint8), "scene": "s"}


def labelled_points(item):
    """{label: (global point, camera-0 point)} of each labelled voxel."""
    out = {}
    for ix, iy, iz in torch.nonzero(item["semantics"] != FREE).tolist():
        p = torch.cat([centre(ix, iy, iz).double(), torch.ones(1, dtype=torch.float64)])
        out[int(item["semantics"][ix, iy, iz])] = (
            (item["ego_to_global"] @ p)[:3], (torch.linalg.inv(item["cam_to_ego"][0]) @ p)[:3])
    return out


def test_flip_is_exact_and_keeps_the_world_consistent(gen):
    item = make_item(gen)
    out = apply_transform(item, scene_transform(True, 0.0), ORIGIN, VS, FREE)
    assert torch.equal(out["semantics"], item["semantics"].flip(1))
    assert torch.equal(out["instances"], item["instances"].flip(1))
    assert isinstance(out["mask_lidar"], np.ndarray)
    assert out["images"] is item["images"]
    before, after = labelled_points(item), labelled_points(out)
    assert sorted(before) == sorted(after) == [4, 11]
    for label in before:  # same global place, same place seen from the camera
        for a, b in zip(before[label], after[label]):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-9)


def test_rotation_moves_labels_with_the_scene(gen):
    item = make_item(gen)
    angle = math.radians(20.0)
    out = apply_transform(item, scene_transform(False, angle), ORIGIN, VS, FREE)
    c, s = math.cos(angle), math.sin(angle)
    p = centre(10, 3, 1)
    q = torch.tensor([c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]])
    idx = torch.floor((q - torch.tensor(ORIGIN)) / VS).long().tolist()
    assert int(out["semantics"][tuple(idx)]) == 4 and int(out["instances"][tuple(idx)]) == 7
    assert int((out["semantics"] == 4).sum()) == 1
    # Global and camera coordinates of the moved voxel stay close (nearest-voxel resampling).
    before, after = labelled_points(item), labelled_points(out)
    for a, b in zip(before[4], after[4]):
        assert float((a - b).norm()) <= VS * math.sqrt(2) / 2 + 1e-9
    # Corners rotated in from outside the grid are unscored.
    assert int(out["mask_camera"][0, 0, 0]) == 0 and int(out["semantics"][0, 0, 0]) == FREE
    assert int(out["mask_camera"][8, 8, 0]) == 1


class ListSet:
    def __init__(self, items):
        self.items = items

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def test_draws_depend_only_on_seed_epoch_and_index(gen):
    ds = ListSet([make_item(gen) for _ in range(8)])
    a = SceneAugment(ds, 0.5, 5.0, ORIGIN, VS, FREE, seed=3)
    b = SceneAugment(ds, 0.5, 5.0, ORIGIN, VS, FREE, seed=3)
    draws = [a.draw(i) for i in range(8)]
    assert draws == [b.draw(i) for i in range(8)]
    assert {f for f, _ in draws} == {True, False}
    assert all(abs(ang) <= math.radians(5.0) for _, ang in draws)
    a.set_epoch(1)
    assert [a.draw(i) for i in range(8)] != draws
    flip, ang = a.draw(5)
    expected = apply_transform(ds[5], scene_transform(flip, ang), ORIGIN, VS, FREE)
    got = a[5]
    assert all(torch.equal(torch.as_tensor(expected[k]), torch.as_tensor(got[k]))
               for k in ("semantics", "instances", "cam_to_ego", "ego_to_global", "mask_lidar"))
    with pytest.raises(ValueError, match="flip_prob"):
        SceneAugment(ds, 1.5, 0.0, ORIGIN, VS, FREE)


# ------------------------------------------------------------------ whole clips
def rigid(yaw, t):
    m = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    m[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return m


def make_clip(gen, T=3):
    """T frames of one drive: the ego moves and turns, the labels move, ego_motion_t = g_t^-1 g_{t-1}."""
    frames = []
    g_prev = None
    for t in range(T):
        item = make_item(gen)
        item["semantics"] = item["semantics"].roll(t, dims=0)
        item["instances"] = item["instances"].roll(t, dims=0)
        item["ego_to_global"] = rigid(0.1 * t, [100.0 + 2.0 * t, -20.0 + 0.5 * t, 0.0])
        item["ego_motion"] = (torch.eye(4, dtype=torch.float64) if g_prev is None
                              else torch.linalg.inv(item["ego_to_global"]) @ g_prev)
        item["lidar_depth"] = torch.rand(2, 4, 6, generator=gen)
        g_prev = item["ego_to_global"]
        frames.append(item)
    clip = {k: (torch.stack([f[k] for f in frames]) if isinstance(frames[0][k], torch.Tensor)
                else np.stack([f[k] for f in frames]) if isinstance(frames[0][k], np.ndarray)
                else [f[k] for f in frames]) for k in frames[0]}
    return clip, frames


@pytest.mark.parametrize("flip, deg", [(True, 0.0), (False, 20.0), (True, -7.0)])
def test_a_clip_gets_the_same_transform_on_every_frame(gen, flip, deg):
    clip, frames = make_clip(gen)
    A = scene_transform(flip, math.radians(deg))
    out = apply_transform(clip, A, ORIGIN, VS, FREE)
    assert out["semantics"].shape == clip["semantics"].shape
    assert not torch.equal(out["semantics"], clip["semantics"])
    for t, frame in enumerate(frames):
        one = apply_transform(frame, A, ORIGIN, VS, FREE)
        for k in ("semantics", "instances", "mask_camera", "cam_to_ego", "ego_to_global", "ego_motion"):
            assert torch.equal(out[k][t], one[k]), (k, t)
        assert np.array_equal(out["mask_lidar"][t], one["mask_lidar"])
    assert out["lidar_depth"] is clip["lidar_depth"] and out["images"] is clip["images"]


def test_clip_ego_motion_is_conjugated(gen):
    clip, _ = make_clip(gen)
    A = scene_transform(True, math.radians(4.0))
    out = apply_transform(clip, A, ORIGIN, VS, FREE)
    p = torch.tensor([[3.0, -1.5, 0.7, 1.0], [-12.0, 8.0, 1.1, 1.0]], dtype=torch.float64).T   # (4, 2)
    for t in range(1, 3):
        T, T_aug = clip["ego_motion"][t], out["ego_motion"][t]
        # moved by T then augmented == augmented then moved by T'
        torch.testing.assert_close(A @ (T @ p), T_aug @ (A @ p), rtol=0, atol=1e-12)
        # and T' is still the motion between the augmented ego poses
        g, g_prev = out["ego_to_global"][t], out["ego_to_global"][t - 1]
        torch.testing.assert_close(T_aug, torch.linalg.inv(g) @ g_prev, rtol=0, atol=1e-12)


def test_scene_augment_draws_once_per_clip(gen):
    clips = [make_clip(gen)[0] for _ in range(4)]
    aug = SceneAugment(ListSet(clips), 1.0, 10.0, ORIGIN, VS, FREE, seed=1)
    for i in range(4):
        flip, angle = aug.draw(i)
        assert flip
        got = aug[i]
        for t in range(3):
            frame = {k: v[t] for k, v in clips[i].items() if not isinstance(v, list)}
            one = apply_transform(frame, scene_transform(flip, angle), ORIGIN, VS, FREE)
            assert torch.equal(got["semantics"][t], one["semantics"])
            assert torch.equal(got["cam_to_ego"][t], one["cam_to_ego"])


def test_clip_and_frame_shapes_must_agree(gen):
    clip, frames = make_clip(gen)
    with pytest.raises(ValueError, match=r"cam_to_ego \(2, 4, 4\) does not match semantics \(3, 16, 16, 3\)"):
        apply_transform({**clip, "cam_to_ego": frames[0]["cam_to_ego"]}, scene_transform(True, 0.0), ORIGIN, VS,
                        FREE)
