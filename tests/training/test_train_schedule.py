"""Learning-rate schedule, optimiser groups, EMA and the resumable sampler."""
import math

import pytest
import torch

from sgetaichi.training.ema import ModelEMA
from sgetaichi.training.sampler import ResumableSampler
from sgetaichi.training.schedule import build_optimizer, build_scheduler, lr_factor

import training_double as d


def test_one_cycle_cosine_with_linear_warmup():
    total, warm = 100, 10
    f = [lr_factor(i, total, warm, 0.1, 0.01) for i in range(total)]
    assert f[0] == pytest.approx(0.1)
    assert f[5] == pytest.approx(0.1 + 0.9 * 0.5)                 # linear ramp
    assert f[warm] == pytest.approx(1.0)
    assert f[-1] == pytest.approx(0.01)                           # decays to min_lr_ratio
    mid = warm + (total - 1 - warm) / 2
    assert lr_factor(int(mid), total, warm, 0.1, 0.01) == pytest.approx(
        0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * int(mid - warm) / (total - 1 - warm))))
    assert all(a >= b for a, b in zip(f[warm:], f[warm + 1:]))    # monotone after warm-up


def test_optimizer_groups_follow_the_model_and_schedule(tmp_path):
    cfg = d.base_config()
    model = d.build_model(cfg["model"], d.DoubleDataset.class_table)
    opt = build_optimizer(model, cfg["train"]["optimizer"])
    lrs = sorted(g["lr"] for g in opt.param_groups)
    assert lrs == [2e-5, 2e-4]
    assert all(g["weight_decay"] == 0.01 for g in opt.param_groups)
    sched = build_scheduler(opt, 20, {"warmup_iters": 4, "warmup_ratio": 0.25, "min_lr_ratio": 0.0})
    assert sorted(g["lr"] for g in opt.param_groups) == pytest.approx([0.25 * 2e-5, 0.25 * 2e-4])
    for _ in range(4):
        opt.step()
        sched.step()
    assert sorted(g["lr"] for g in opt.param_groups) == pytest.approx([2e-5, 2e-4])


def test_ema_is_the_moving_average():
    m = torch.nn.Linear(2, 1)
    ema = ModelEMA(m, decay=0.5, warmup=False)
    w0 = m.weight.detach().clone()
    with torch.no_grad():
        m.weight.add_(2.0)
    ema.update(m)
    torch.testing.assert_close(ema.module.weight, w0 + 1.0)
    warm = ModelEMA(m, decay=0.99, warmup=True)
    assert warm.current_decay() == pytest.approx(0.1)


def test_sampler_shards_cover_the_epoch_and_resume_mid_epoch():
    shards = [ResumableSampler(10, seed=1, rank=r, world_size=3) for r in range(3)]
    got = [list(s) for s in shards]
    assert all(len(g) == 3 for g in got)
    flat = sorted(i for g in got for i in g)
    assert len(set(flat)) == 9                     # disjoint, tail dropped
    s = ResumableSampler(10, seed=1)
    full = list(s)
    s.set_epoch(0, start=4)
    assert list(s) == full[4:]
    s.set_epoch(1)
    assert list(s) != full and sorted(s) == list(range(10))
    with pytest.raises(ValueError, match="not a permutation"):
        s.set_epoch(0, order=[0, 0, 1])
