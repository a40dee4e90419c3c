"""Two CPU processes on gloo: DDP keeps the ranks in sync, data is sharded, metrics are reduced."""
import csv
import socket

import pytest

import torch
import torch.multiprocessing as mp

from sgetaichi.training import checkpoint as ck
from sgetaichi.training.evaluate import evaluate_config

import training_double as d
from training_ddp_worker import worker


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_ranks_stay_in_sync(tmp_path):
    work, out = tmp_path / "work", tmp_path / "out"
    out.mkdir()
    mp.spawn(worker, args=(2, free_port(), str(work), str(out)), nprocs=2, join=True)
    r0, r1 = (torch.load(out / f"rank{r}.pt", weights_only=False) for r in (0, 1))

    # Same start, same end, and training moved the weights.
    for k in r0["init"]:
        assert torch.equal(r0["init"][k], r1["init"][k]), k
        assert torch.equal(r0["final"][k], r1["final"][k]), k
        assert torch.equal(r0["ema"][k], r1["ema"][k]), k
    moved = [k for k in r0["init"] if not torch.equal(r0["init"][k], r0["final"][k])]
    assert "backbone.weight" in moved and "bias" in moved

    # Each rank trained on its own shard (different samples, different losses).
    assert len(r0["losses"]) == len(r1["losses"]) == 6
    assert not set(r0["seen"][:4]) & set(r1["seen"][:4])
    assert r0["losses"] != r1["losses"]
    # The logged loss is the mean over ranks.
    with open(work / "log.csv") as f:
        logged = [float(r["loss"]) for r in csv.DictReader(f)]
    assert logged == pytest.approx([(a + b) / 2 for a, b in zip(r0["losses"], r1["losses"])], rel=1e-12)

    # Rank 0 alone wrote the checkpoints, holding both ranks' RNG states.
    latest = ck.load_checkpoint(ck.latest_checkpoint(work))
    assert len(latest["rng"]) == 2 and latest["position"]["done"]
    assert not any(p.name.startswith(".") for p in ck.checkpoint_dir(work).iterdir())

    # Scene-sharded evaluation reduced over ranks equals a single-process evaluation.
    assert r0["results"] == {**r1["results"], "seconds": r0["results"]["seconds"],
                             "samples_per_s": r0["results"]["samples_per_s"],
                             "samples_per_s_end_to_end": r0["results"]["samples_per_s_end_to_end"]}
    cfg = d.base_config()
    model = d.build_model(cfg["model"], d.DoubleDataset.class_table)
    model.load_state_dict(r0["final"])
    single = evaluate_config(cfg, model, d.COMPONENTS, None, d.DoubleDataset.class_table)
    assert r0["results"]["num_samples"] == single["num_samples"] == 8
    assert r0["results"]["world_size"] == 2
    for key in ("STQ", "AQ", "mIoU", "IoU", "AQ_1", "num_scenes", "num_voxels"):
        assert r0["results"][key] == single[key], key
