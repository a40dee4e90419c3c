"""The LaGS training recipe of configs/_base_/schedule_lags.yaml: warm-up from lr / 3, 12 + 12 epochs,
EMA 0.999 from step 3000, the train-time image rescale (one factor per frame or clip)."""
from pathlib import Path

import pytest
import torch

from sgetaichi.config import load_config
from sgetaichi.training import Components, Trainer
from sgetaichi.training.augment import SceneAugment
from sgetaichi.training.ema import ModelEMA
from sgetaichi.training.image_rescale import ImageRescale
from sgetaichi.training.schedule import build_optimizer, build_scheduler, lr_factor

import training_double as d

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
PAPER = sorted(p.stem for p in CONFIGS.glob("lags_*.yaml")) + sorted(p.stem for p in CONFIGS.glob("sge_*.yaml"))


@pytest.mark.parametrize("name", PAPER)
def test_paper_configs_carry_the_lags_schedule(name):
    t = load_config(CONFIGS / f"{name}.yaml")["train"]
    assert (t["single"]["epochs"], t["multi"]["epochs"]) == (12, 12)
    assert t["ema"] == {"enabled": True, "decay": 0.999, "warmup": False, "start_iter": 3000}
    lo, hi = t["single"]["augment"]["image_rescale"]
    assert t["multi"]["augment"]["image_rescale"] == [lo, hi]
    if "waymo" in name:   # the nuScenes range moved to Waymo's test-time scale 704 / 1920
        assert (lo, hi) == (0.345, 0.458)
        assert lo < 704 / 1920 < hi
    else:
        assert (lo, hi) == (0.47, 0.625)
        assert lo < 800 / 1600 < hi
    s = t["schedule"]
    f = [lr_factor(i, 10_000, s["warmup_iters"], s["warmup_ratio"], s["min_lr_ratio"]) for i in range(600)]
    assert f[0] == pytest.approx(1 / 3, abs=1e-12)
    assert f[250] == pytest.approx(2 / 3, abs=1e-12)          # linear
    assert f[500] == pytest.approx(1.0, abs=1e-12) and max(f) == pytest.approx(1.0)
    assert all(a < b for a, b in zip(f[:500], f[1:501]))


def test_the_optimiser_starts_at_a_third_of_the_rate():
    cfg = load_config(CONFIGS / "lags_nusc_r50.yaml")
    model = d.build_model(d.DEFAULTS, d.DoubleDataset.class_table)
    opt = build_optimizer(model, cfg["train"]["optimizer"])
    sched = build_scheduler(opt, 20_000, cfg["train"]["schedule"])
    assert sorted(g["lr"] for g in opt.param_groups) == pytest.approx([2e-5 / 3, 2e-4 / 3])
    for _ in range(500):
        opt.step()
        sched.step()
    assert sorted(g["lr"] for g in opt.param_groups) == pytest.approx([2e-5, 2e-4])


def _set(m, value):
    with torch.no_grad():
        m.weight.fill_(value)
        m.bias.fill_(-value)


def test_ema_copies_the_weights_before_start_iter_then_averages():
    m = torch.nn.Linear(3, 2)
    ema = ModelEMA(m, decay=0.999, warmup=False, start_iter=3)
    for step in range(3):                         # updates 0, 1, 2: copies
        _set(m, float(step + 1))
        ema.update(m)
        torch.testing.assert_close(ema.module.weight, m.weight, rtol=0, atol=0)
        torch.testing.assert_close(ema.module.bias, m.bias, rtol=0, atol=0)
    expect = 3.0
    for step in range(3, 8):                      # from update 3: ema = 0.999 ema + 0.001 w
        _set(m, 10.0 * step)
        ema.update(m)
        expect = 0.999 * expect + 0.001 * 10.0 * step
        torch.testing.assert_close(ema.module.weight, torch.full_like(m.weight, expect))
        torch.testing.assert_close(ema.module.bias, torch.full_like(m.bias, -expect))
    assert ema.updates == 8


def test_ema_start_iter_zero_is_the_earlier_ema():
    m = torch.nn.Linear(2, 1)
    a, b = ModelEMA(m, decay=0.99, warmup=True), ModelEMA(m, decay=0.99, warmup=True, start_iter=0)
    for step in range(5):
        _set(m, float(step))
        a.update(m)
        b.update(m)
        assert a.current_decay() == b.current_decay() == pytest.approx(min(0.99, (2 + step) / (11 + step)))
    torch.testing.assert_close(a.module.weight, b.module.weight, rtol=0, atol=0)
    # with warm-up and a start, the ramp starts at the start
    c = ModelEMA(m, decay=0.99, warmup=True, start_iter=4)
    c.updates = 4
    assert c.current_decay() == pytest.approx(0.1)


class Recorder(torch.utils.data.Dataset):
    """Items are (index, image_scale) as loaded."""

    def __len__(self):
        return 50

    def __getitem__(self, i):
        return self.load(i)

    def load(self, i, image_scale=None):
        return {"index": i, "scale": image_scale}


def test_rescale_draws_one_factor_per_item_from_seed_epoch_and_index():
    ds = ImageRescale(Recorder(), 0.47, 0.625, seed=3)
    got = [ds[i]["scale"] for i in range(50)]
    assert all(0.47 <= s <= 0.625 for s in got) and len(set(got)) == 50
    assert max(got) - min(got) > 0.1                          # covers the range, not one corner
    assert got == [ImageRescale(Recorder(), 0.47, 0.625, seed=3)[i]["scale"] for i in range(50)]
    ds.set_epoch(1)
    assert [ds[i]["scale"] for i in range(50)] != got
    assert [ImageRescale(Recorder(), 0.47, 0.625, seed=4)[i]["scale"] for i in range(50)] != got
    # under the 3D augmentation, its epoch reaches the rescale
    aug = SceneAugment(ImageRescale(Recorder(), 0.47, 0.625, seed=3), 0.0, 0.0, (0, 0, 0), 1.0, 17)
    aug.set_epoch(1)
    assert aug.dataset.epoch == 1


def test_rescale_rejects_bad_ranges_and_datasets_naming_the_key():
    with pytest.raises(ValueError, match=r"train.single.augment.image_rescale must be \[lo, hi\] with 0 < lo <= hi"):
        ImageRescale(Recorder(), 0.7, 0.5, key="train.single.augment.image_rescale")
    with pytest.raises(ValueError, match=r"train.multi.augment.image_rescale needs a dataset with load"):
        ImageRescale(d.DoubleDataset("train"), 0.4, 0.5, key="train.multi.augment.image_rescale")


class ScaledDouble(d.DoubleDataset):
    """The training double with FrameDataset's ``load(i, image_scale)``: the intrinsics carry the factor."""

    def load(self, i, image_scale=None):
        item = dict(self[i])
        if image_scale is not None:
            item["intrinsics"] = item["intrinsics"] * image_scale
        return item


def _scaled_components():
    build = lambda format, root, split, image_size=None, clip_len=None, num_scenes=3, frames=4: ScaledDouble(
        split, clip_len, num_scenes, frames)
    return Components(d.build_model, build, d.collate, d.DEFAULTS)


def test_trainer_rescales_frames_and_whole_clips(tmp_path):
    rescale = {"augment": {"image_rescale": [0.4, 0.6]}}
    cfg = d.base_config(single=rescale, multi={**rescale, "clip_len": 3})
    t = Trainer(cfg, tmp_path, _scaled_components())
    single = t._stage_data("single")[0]
    assert isinstance(single, SceneAugment) and isinstance(single.dataset, ImageRescale)   # rescale underneath
    scales = {float(single[i]["intrinsics"][0, 0, 0]) for i in range(len(single))}
    assert len(scales) == len(single) and all(0.4 <= s <= 0.6 for s in scales)
    clips = t._stage_data("multi")[0]
    assert isinstance(clips, ImageRescale)                     # stage multi: no 3D augmentation by default
    for i in range(len(clips)):
        k = clips[i]["intrinsics"]                             # (T, N, 3, 3)
        assert k.shape[0] == 3 and (k[:, :, 0, 0] == k[0, 0, 0, 0]).all()   # one factor for the clip
    # off by default: the same trainer without the key loads the stored images
    plain = Trainer(d.base_config(), tmp_path / "plain", _scaled_components())
    assert not isinstance(plain._stage_data("multi")[0], ImageRescale)
    assert float(plain._stage_data("single")[0][0]["intrinsics"][0, 0, 0]) == 1.0


def test_trainer_passes_ema_start_iter(tmp_path):
    cfg = d.base_config(ema={"enabled": True, "decay": 0.999, "warmup": False, "start_iter": 2})
    t = Trainer(cfg, tmp_path, d.COMPONENTS)
    assert (t.ema.start_iter, t.ema.decay, t.ema.warmup) == (2, 0.999, False)
    t.run(stop_after=2)
    for (name, p), (_, q) in zip(t.model.state_dict().items(), t.ema.module.state_dict().items()):
        assert torch.equal(p, q), name                          # two steps: still a copy
