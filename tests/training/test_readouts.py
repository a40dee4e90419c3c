"""tools/readouts.py's logic: confusions of every read-out, their IoU and the 'called free' shares."""
import numpy as np
import torch

from sgetaichi.data.dataset import collate
from sgetaichi.models import build_model
from sgetaichi.models.image_semantics import pixel_class_targets
from sgetaichi.models.lifting import downsample_lidar_depth
from sgetaichi.training.readouts import _confusion, _depth_by_class, readout_confusions, summarise

from synthetic import TABLE, SceneFrames, tiny_cfg


def test_every_readout_counts_every_visible_voxel_once_per_scored_frame():
    model = build_model(tiny_cfg(loss={"voxel_semantic_weight": 1.0, "image_semantic_weight": 1.0}), TABLE)
    ds = SceneFrames()
    conf = readout_confusions(model, ds, collate, torch.device("cpu"), every=1)
    assert set(conf) == {"panoptic", "voxel_head", "gaussians", "image", "depth"}
    # every cell with a labelled return in depth range is scored once, under its class
    lc = model.lifting.cfg
    cells = 0
    for it in ds.items:
        b = collate([it])
        t = pixel_class_targets(b["lidar_depth"], model.labels.to_index(b["semantics"]), b["intrinsics"],
                                b["cam_to_ego"], model.grid, model.labels.num_nonfree, model.stride)
        d = downsample_lidar_depth(b["lidar_depth"], model.stride)
        cells += int(((t >= 0) & (d >= lc["depth_min"]) & (d < lc["depth_max"])).sum())
    assert conf["depth"].shape == (model.labels.num_nonfree, 3) and conf["depth"][:, 0].sum() == cells > 0
    n_vox = sum(int(it["mask_camera"].sum()) for it in ds.items)
    for name in ("panoptic", "voxel_head", "gaussians"):
        assert conf[name].shape == (model.labels.num_nonfree + 1,) * 2 and conf[name].sum() == n_vox
    # rows are the ground truth: the car's voxels (3 x 3 x 2 per frame) are in the car row
    car = int(model.labels.class_to_index[TABLE.id_of("car")])
    assert conf["panoptic"][car].sum() == 2 * 18
    half = readout_confusions(model, ds, collate, torch.device("cpu"), every=2)
    assert half["panoptic"].sum() == n_vox // 2


def test_summary_iou_and_called_free_by_hand():
    model = build_model(tiny_cfg(), TABLE)
    labels = model.labels
    c = labels.num_nonfree + 1
    car, road, free = int(labels.class_to_index[TABLE.id_of("car")]), \
        int(labels.class_to_index[TABLE.id_of("driveable_surface")]), c - 1
    gt = torch.tensor([car, car, car, car, road, road, free])
    pred = torch.tensor([car, free, free, road, road, road, car])
    cm = _confusion(gt, pred, c)
    assert cm[car, free] == 2 and cm.sum() == 7
    s = summarise({"panoptic": cm}, labels, TABLE.names)["panoptic"]
    assert np.isclose(s["per_class_IoU"]["car"], 1 / 5)       # tp 1; 4 gt + 2 predicted - 1
    assert np.isclose(s["per_class_IoU"]["driveable_surface"], 2 / 3)
    assert np.isclose(s["thing_voxels_called_free"]["car"], 0.5)
    assert s["thing_rows"] == {"car": {"free": 0.5, "car": 0.25, "driveable_surface": 0.25}}
    assert np.isclose(s["things_mIoU"], 0.2) and np.isclose(s["stuff_mIoU"], 2 / 3)


def test_depth_by_class_by_hand():
    """Two cells of a 1x2 map: one argmax in the right bin, one 3 bins off."""
    cfg = {"depth_bins": 4, "depth_min": 0.0, "depth_max": 8.0}   # 2 m bins, centres 1, 3, 5, 7
    logits = torch.zeros(1, 4, 1, 2)
    logits[0, 1, 0, 0] = 5.0    # cell 0 says 3 m
    logits[0, 3, 0, 1] = 5.0    # cell 1 says 7 m
    lidar = torch.zeros(1, 1, 2, 4)
    lidar[..., :2], lidar[..., 2:] = 2.5, 1.5
    targets = torch.tensor([[[0, 2]]])
    got = _depth_by_class(logits, lidar, targets, cfg, 2, 3)
    assert np.allclose(got, [[1, 1, 0.5], [0, 0, 0], [1, 0, 5.5]])
    model = build_model(tiny_cfg(), TABLE)
    s = summarise({"depth": got}, model.labels, TABLE.names)["depth"]
    names = [TABLE.names[int(k)] for k in model.labels.index_to_class]
    assert set(s) == {names[0], names[2]} and s[names[2]]["mean_abs_error_m"] == 5.5
    assert s[names[0]]["within_one_bin"] == 1.0 and s[names[2]]["within_one_bin"] == 0.0
