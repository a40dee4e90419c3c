"""The train-time image rescale at the data level: images, intrinsics and LiDAR depth move together."""
import numpy as np
import pytest

from sgetaichi.data import build_dataset
from sgetaichi.data.formats import write_nuscenes
from sgetaichi.data.toy_scene import make_toy_scene
from sgetaichi.data.transforms import apply_image, apply_intrinsics, content_window, plan_resize_crop

W, H = 160, 90                                   # a 16:9 "stored" image (nuScenes 1600x900 / 10)
OUT = (32, 80)                                   # (H, W): nuScenes' 320x800 / 10; test-time scale 0.5
K = np.array([[100.0, 0, 80.0], [0, 100.0, 45.0], [0, 0, 1]])


def block_image(u, v):
    """A dark image with a bright 6x6 block centred at image point (u, v)."""
    img = np.full((H, W, 3), 10, np.uint8)
    img[int(v) - 3:int(v) + 3, int(u) - 3:int(u) + 3] = 250
    return img


@pytest.mark.parametrize("scale", [0.47, 0.5, 0.55, 0.625])
def test_a_projected_point_lands_on_what_shows_it(scale):
    p_cam = np.array([1.2, 0.9, 10.0])               # a 3D point in camera coordinates, metres
    u, v = (K @ p_cam)[:2] / p_cam[2]                # (92, 54) in the stored image
    plan = plan_resize_crop(W, H, OUT, scale)
    out, k2 = apply_image(block_image(u, v), plan), apply_intrinsics(K, plan)
    assert out.shape == (*OUT, 3)                     # a batch keeps one shape whatever the draw
    u2, v2 = (k2 @ p_cam)[:2] / p_cam[2]
    # the same relative position in the resized image (before the crop / pad window) ...
    assert (u2 + plan.x0) / plan.new_w == pytest.approx(u / W, abs=1e-9)
    assert (v2 + plan.y0) / plan.new_h == pytest.approx(v / H, abs=1e-9)
    # ... which is where the output shows the block
    ys, xs = np.nonzero(out[..., 0] > 128)
    assert abs(xs.mean() + 0.5 - u2) < 0.75 and abs(ys.mean() + 0.5 - v2) < 0.75
    np.testing.assert_allclose(k2[0, 0] / K[0, 0], plan.new_w / W)
    # below the test scale (0.5) the 80-wide window is wider than the resized image: zero padding
    x_a, x_b, y_a, y_b = content_window(plan)
    if plan.new_w < OUT[1]:
        assert x_a > 0 and x_b < OUT[1]
        assert (out[:, :x_a] == 0).all() and (out[:, x_b:] == 0).all()
        assert (out[y_a:y_b, x_a:x_b] > 0).all()
    else:
        assert (x_a, x_b) == (0, OUT[1]) and (out > 0).all()


def test_no_scale_is_the_test_time_plan():
    assert plan_resize_crop(W, H, OUT) == plan_resize_crop(W, H, OUT, 0.5)
    with pytest.raises(ValueError, match="scale must be > 0"):
        plan_resize_crop(W, H, OUT, 0.0)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    pytest.importorskip("nuscenes.nuscenes")
    root = str(tmp_path_factory.mktemp("nus_rescale"))
    write_nuscenes([("train", make_toy_scene("scene-0001", 4, num_cars=2, image_size=(96, 64)))], root, "v1.0-mini")
    return root


def _depth_is_projected_points(item, frames):
    """Every LiDAR depth pixel is the camera-z of a stored LiDAR point projected with the item's intrinsics."""
    pts = frames.reader.load_points(frames.frames[0])
    checked = 0
    for c in range(item["images"].shape[0]):
        d = item["lidar_depth"][c].numpy()
        e2c = np.linalg.inv(item["cam_to_ego"][c].double().numpy())
        pc = pts @ e2c[:3, :3].T + e2c[:3, 3]
        pc = pc[pc[:, 2] > 0.1]
        uv = pc @ item["intrinsics"][c].double().numpy().T
        u, v = np.floor(uv[:, 0] / uv[:, 2]), np.floor(uv[:, 1] / uv[:, 2])
        for y, x in zip(*np.nonzero(d)):
            hit = (u == x) & (v == y)
            assert np.isclose(pc[hit, 2].min(), d[y, x], atol=1e-4), (c, y, x)
            checked += 1
    return checked


@pytest.mark.parametrize("scale", [0.3, 0.55])
def test_frame_load_rescales_images_intrinsics_and_depth_together(root, scale):
    # stored 96x64, image_size (24, 40): the test-time scale is max(24/64, 40/96) = 0.417
    frames = build_dataset("nuscenes", root, "train", version="v1.0-mini", image_size=(24, 40))
    plain, item = frames[0], frames.load(0, image_scale=scale)
    assert item["images"].shape == plain["images"].shape == (6, 3, 24, 40)
    np.testing.assert_allclose(item["intrinsics"][:, 0, 0].numpy() / plain["intrinsics"][:, 0, 0].numpy(),
                               round(96 * scale) / 96 / (40 / 96), rtol=1e-6)
    assert _depth_is_projected_points(item, frames) > 20
    plan = plan_resize_crop(96, 64, (24, 40), scale)
    x_a, x_b, y_a, y_b = content_window(plan)
    pad = np.ones((24, 40), bool)
    pad[y_a:y_b, x_a:x_b] = False
    assert pad.any() == (scale < 0.417)               # padding only below the test scale
    # the padding shows nothing and holds no LiDAR depth (points there are outside the camera's view)
    assert (item["images"][:, :, pad] == 0).all() and (item["lidar_depth"][:, pad] == 0).all()


def test_a_clip_loads_every_frame_with_the_one_factor(root):
    clips = build_dataset("nuscenes", root, "train", version="v1.0-mini", image_size=(24, 40), clip_len=3)
    frames = clips.frames
    clip = clips.load(1, image_scale=0.55)
    for t in range(3):
        ref = frames.load(clips.starts[1] + t, image_scale=0.55)
        for key in ("images", "intrinsics", "lidar_depth"):
            assert (clip[key][t] == ref[key]).all(), (t, key)
    assert not (clip["intrinsics"][0] == clips[1]["intrinsics"][0]).all()
