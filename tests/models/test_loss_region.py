"""model.loss.region: the observed union of a clip's camera masks, by hand, and the regions the losses count."""
import math

import pytest
import torch

from sgetaichi.models import build_model
from sgetaichi.models.loss_region import loss_region, observed_region
from sgetaichi.models.losses import gaussian_semantic_loss

from synthetic import TABLE, make_batch, tiny_cfg

ORIGIN, VS, SHAPE = (0.0, 0.0, 0.0), 1.0, (4, 4, 1)


def pose(x=0.0, y=0.0, yaw=0.0):
    m = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    m[0, 3], m[1, 3] = x, y
    return m


def masks_of(*voxel_lists):
    """(1, T, 4, 4, 1) bool: frame t's mask holds the voxels of ``voxel_lists[t]``."""
    m = torch.zeros(1, len(voxel_lists), *SHAPE, dtype=torch.bool)
    for t, vs in enumerate(voxel_lists):
        for v in vs:
            m[0, t][v] = True
    return m


def voxels(region):
    return sorted(tuple(int(i) for i in v) for v in torch.nonzero(region[0]))


def test_a_voxel_seen_in_frame_0_is_observed_in_frame_1_out_of_its_mask():
    m = masks_of([(1, 1, 0)], [(3, 3, 0)])
    poses = torch.stack([pose(), pose()])[None]
    assert voxels(observed_region(m, poses, ORIGIN, VS)) == [(1, 1, 0), (3, 3, 0)]
    # this frame alone is the camera region
    assert voxels(m[:, -1]) == [(3, 3, 0)]


def test_ego_translation_shifts_the_earlier_mask_and_the_grid_drops_what_leaves_it():
    # frame 1's ego is 1 m ahead (global +x) of frame 0's: a centre at x = 1.5 in frame 0 is x = 0.5 now
    m = masks_of([(1, 2, 0), (0, 1, 0)], [(3, 3, 0)])
    poses = torch.stack([pose(), pose(x=1.0)])[None]
    assert voxels(observed_region(m, poses, ORIGIN, VS)) == [(0, 2, 0), (3, 3, 0)]   # (0, 1) left the grid
    # moving the other way (frame 1 behind frame 0) shifts by +1 in x
    back = torch.stack([pose(), pose(x=-1.0)])[None]
    assert voxels(observed_region(m, back, ORIGIN, VS)) == [(1, 1, 0), (2, 2, 0), (3, 3, 0)]


def test_rotation_and_several_earlier_frames():
    # grid centred on the ego: origin (-2, -2, 0); a 90 degree left turn maps ego (x, y) -> (y, -x)
    origin = (-2.0, -2.0, 0.0)
    m = masks_of([(3, 2, 0)], [(0, 0, 0)], [])
    poses = torch.stack([pose(), pose(), pose(yaw=math.pi / 2)])[None]
    got = voxels(observed_region(m, poses, origin, VS))
    # frame 0's centre (1.5, 0.5) -> (0.5, -1.5): voxel (2, 0); frame 1's (-1.5, -1.5) -> (-1.5, 1.5): voxel (0, 3)
    assert got == [(0, 3, 0), (2, 0, 0)]


def test_frames_before_a_scene_start_are_left_out_and_samples_are_separate():
    m = torch.cat([masks_of([(0, 0, 0)], [(1, 1, 0)], [(2, 2, 0)]), masks_of([(0, 0, 0)], [(1, 1, 0)], [(2, 2, 0)])])
    poses = torch.stack([pose()] * 3)[None].expand(2, 3, 4, 4)
    first = torch.tensor([[True, False, False], [True, True, False]])
    got = observed_region(m, poses, ORIGIN, VS, first)
    assert voxels(got[:1]) == [(0, 0, 0), (1, 1, 0), (2, 2, 0)]
    assert voxels(got[1:]) == [(1, 1, 0), (2, 2, 0)]


def test_bad_shapes_are_errors():
    with pytest.raises(ValueError, match=r"\(B, T, X, Y, Z\)"):
        observed_region(torch.zeros(4, 4, 1, dtype=torch.bool), torch.eye(4)[None, None], ORIGIN, VS)
    with pytest.raises(ValueError, match="ego_to_global must be"):
        observed_region(masks_of([], []), torch.eye(4, dtype=torch.float64)[None, None], ORIGIN, VS)


def test_loss_region_modes():
    m = masks_of([(1, 1, 0)], [(3, 3, 0)])
    batch = {"mask_camera": m[:, -1], "clip_history": {"mask_camera": m, "ego_to_global": torch.stack([pose()] * 2)[None],
                                                        "is_first": torch.tensor([[True, False]])}}
    assert voxels(loss_region("camera", batch, True, ORIGIN, VS)) == [(3, 3, 0)]
    assert voxels(loss_region("observed", batch, True, ORIGIN, VS)) == [(1, 1, 0), (3, 3, 0)]
    assert loss_region("all", batch, True, ORIGIN, VS) is None
    assert loss_region("camera", batch, False, ORIGIN, VS) is None            # use_camera_mask false, as before
    # a lone frame (no clip so far): observed is its own camera mask
    lone = {"mask_camera": m[:, -1]}
    assert voxels(loss_region("observed", lone, True, ORIGIN, VS)) == [(3, 3, 0)]
    with pytest.raises(ValueError, match="model.loss.region must be one of"):
        loss_region("seen", batch, True, ORIGIN, VS)


def test_the_model_losses_count_the_configured_region():
    """One model, one forward; the Gaussian semantic loss over camera, observed and all voxels."""
    torch.manual_seed(0)
    model = build_model(tiny_cfg(), TABLE).eval()
    batch = make_batch(1, frame=1)
    half = torch.zeros_like(batch["mask_camera"])
    half[:, :8] = True
    batch["mask_camera"] = half
    earlier = ~half                        # frame 0 (same pose) saw the other half
    batch["clip_history"] = {"mask_camera": torch.stack([earlier, half], 1),
                             "ego_to_global": batch["ego_to_global"][:, None].expand(1, 2, 4, 4),
                             "is_first": torch.tensor([[True, False]])}
    with torch.no_grad():
        out, state = model(batch)
        sem = model.labels.to_index(batch["semantics"])
        lc = model.cfg["loss"]
        cw = torch.where(model.labels.index_is_thing, float(lc["thing_weight"]), 1.0) \
            if lc["thing_weight"] != 1.0 else None

        def gauss(valid):
            return lc["gaussian_semantic_weight"] * gaussian_semantic_loss(
                out.gauss_class_probs, out.gauss_occupancy, sem, valid, lc["free_weight"], cw)

        got = {}
        for region in ("camera", "observed", "all"):
            model.cfg["loss"]["region"] = region
            got[region] = float(model.losses(out, batch, state)[0]["loss_gauss_sem"])
        model.cfg["loss"]["region"] = "camera"
    assert got["camera"] == pytest.approx(float(gauss(half)))
    assert got["all"] == pytest.approx(float(gauss(None)))
    assert got["observed"] == pytest.approx(got["all"])      # the two halves make the whole grid
    assert got["camera"] != pytest.approx(got["all"])        # so the comparison can fail


def test_observed_needs_the_camera_mask():
    with pytest.raises(ValueError, match="model.loss.region = observed.*use_camera_mask"):
        build_model(tiny_cfg(loss={"region": "observed", "use_camera_mask": False}), TABLE)
