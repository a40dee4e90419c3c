"""Streaming evaluation: scene order, state carried, metrics, prediction files, throughput."""
import numpy as np
import torch

from sgetaichi.metrics import load_prediction
from sgetaichi.training.evaluate import build_metrics, evaluate, scene_sequences

import training_double as d

EVAL = {"protocol": "lags", "mask": "camera", "max_scenes": None, "per_scene": False, "progress": False}


class Oracle(torch.nn.Module):
    """Predicts the ground truth; records the order and state it saw."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.seen = []

    def forward(self, batch, state=None):
        first = bool(batch["is_first"][0])
        assert (state is None) == first, "state must be None exactly at a scene's first frame"
        self.seen.append((batch["scene"][0], int(batch["frame_index"][0])))
        return {"sem": batch["semantics"].long(), "inst": batch["instances"].long()}, {"n": 1}

    def predict(self, outputs, state):
        return {"semantics": outputs["sem"], "instances": outputs["inst"]}, state


def test_oracle_scores_perfectly_in_scene_order(tmp_path):
    ds = d.build_dataset("nuscenes", "x", "val", num_scenes=3, frames=3)
    # Shuffle the dataset's storage order: evaluation must still stream each scene in time order.
    ds.keys = ds.keys[::-1]
    model = Oracle()
    res = evaluate(model, ds, d.collate, build_metrics(ds.class_table, EVAL), EVAL, save_dir=tmp_path)
    assert model.seen == [(f"val-{s}", f) for s in (2, 1, 0) for f in range(3)]
    assert res["mIoU"] == 1.0 and res["AQ"] == 1.0 and res["STQ"] == 1.0 and res["IoU"] == 1.0
    assert res["num_samples"] == 9 and res["num_scenes"] == 3 and res["samples_per_s"] > 0
    sem, inst = load_prediction(tmp_path / "val-1" / "tok1_2.npz")
    item = ds.frame(1, 2)
    assert np.array_equal(sem, item["semantics"].numpy()) and np.array_equal(inst, item["instances"].numpy())


def test_scene_sequences_and_max_scenes():
    ds = d.build_dataset("nuscenes", "x", "val", num_scenes=4, frames=2)
    seqs = scene_sequences(ds)
    assert seqs == [(f"val-{s}", [2 * s, 2 * s + 1]) for s in range(4)]
    model = d.build_model(d.DEFAULTS, ds.class_table)
    res = evaluate(model, ds, d.collate, build_metrics(ds.class_table, EVAL), {**EVAL, "max_scenes": 2})
    assert res["num_samples"] == 4 and 0.0 <= res["mIoU"] < 1.0
