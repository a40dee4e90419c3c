"""tools/readouts.py's logic: confusions of every read-out, their IoU and the 'called free' shares."""
import numpy as np
import torch

from sgetaichi.data.dataset import collate
from sgetaichi.models import build_model
from sgetaichi.training.readouts import _confusion, readout_confusions, summarise

from synthetic import TABLE, make_batch, tiny_cfg


class _Frames:
    """Two frames of one scene, as dataset items (unbatched)."""

    def __init__(self):
        self.items = []
        for f in range(2):
            b = make_batch(1, frame=f, seed=f)
            self.items.append({k: (v[0] if isinstance(v, (torch.Tensor, list)) else v) for k, v in b.items()})

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]

    def scenes(self):
        return [("synthetic", [0, 1])]


def test_every_readout_counts_every_visible_voxel_once_per_scored_frame():
    model = build_model(tiny_cfg(loss={"voxel_semantic_weight": 1.0, "image_semantic_weight": 1.0}), TABLE)
    ds = _Frames()
    conf = readout_confusions(model, ds, collate, torch.device("cpu"), every=1)
    assert set(conf) == {"panoptic", "voxel_head", "gaussians", "image"}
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
    assert np.isclose(s["things_mIoU"], 0.2) and np.isclose(s["stuff_mIoU"], 2 / 3)
