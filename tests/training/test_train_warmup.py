"""Warm-up clips: W frames through model.warmup under no_grad, then S supervised frames, one step per clip."""
import pytest
import torch

from sgetaichi.training import Components, Trainer
from sgetaichi.training.augment import SceneAugment
from sgetaichi.training.schedule import build_optimizer, build_scheduler
from sgetaichi.training.trainer import run_warmup

import training_double as d


def clip_trainer(tmp_path, W=2, S=2, **train):
    multi = {"epochs": 1, "clip_len": S, "warmup_frames": W, **train.pop("multi", {})}
    cfg = d.base_config(batch_size=2, single={"enabled": False}, multi=multi, **train)
    cfg["model"]["dropout"] = 0.0   # forward deterministic: the reference below replays it
    t = Trainer(cfg, tmp_path, d.COMPONENTS)
    t.optimizer = build_optimizer(t.model, cfg["train"]["optimizer"])
    t.scheduler = build_scheduler(t.optimizer, 10, cfg["train"]["schedule"])
    return t


def first_batch(t, stage="multi"):
    ds, sampler, loader, per_epoch, total = t._stage_data(stage)
    sampler.set_epoch(0)
    return next(iter(loader))


def test_run_warmup_leaves_no_gradient_and_no_graph(tmp_path):
    t = clip_trainer(tmp_path)
    warm, sup = t._split_clip(first_batch(t), "multi")
    assert len(warm) == 2 and len(sup) == 2
    seen = []
    real = t.model.warmup

    def spy(frame, state):
        seen.append(torch.is_grad_enabled())
        return real(frame, state)

    t.model.warmup = spy
    state = run_warmup(t.model, warm)
    assert seen == [False, False]
    assert not state["mem"].requires_grad and state["mem"].grad_fn is None
    assert state["mem"].abs().sum() > 0          # the warm-up did build a state
    assert all(p.grad is None for p in t.model.parameters())


def grads_of_step(t, batch):
    """The gradients the optimiser sees in one trainer step."""
    captured = {}

    def grab(optimizer, args, kwargs):
        captured.update({n: p.grad.clone() for n, p in t.model.named_parameters() if p.grad is not None})

    handle = t.optimizer.register_step_pre_hook(grab)
    t._step(batch, "multi", "test")
    handle.remove()
    return captured


def reference_grads(t, batch, params, loss_gen_state, warmup_with_grad=False):
    """Gradients by hand: warm-up state (optionally NOT under no_grad), then the supervised frames."""
    t.model.load_state_dict(params)
    t.model._loss_gen.set_state(loss_gen_state)
    t.model.zero_grad(set_to_none=True)
    warm, sup = t._split_clip(batch, "multi")
    state = None
    with torch.set_grad_enabled(warmup_with_grad):
        for f in warm:
            state = t.model.warmup(f, state)
    for f in sup:
        out, state = t.model(f, state)
        losses, state = t.model.losses(out, f, state)
        (losses["loss"] / len(sup)).backward()
        state = t.model.detach_state(state)
    return {n: p.grad.clone() for n, p in t.model.named_parameters() if p.grad is not None}


def test_warmup_frames_contribute_no_gradient_to_the_step(tmp_path):
    t = clip_trainer(tmp_path)
    batch = first_batch(t)
    params = {k: v.clone() for k, v in t.model.state_dict().items()}
    gen_state = t.model._loss_gen.get_state()
    got = grads_of_step(t, batch)
    want = reference_grads(t, batch, params, gen_state)
    assert set(got) == set(want) and "backbone.weight" in got
    for n in want:
        torch.testing.assert_close(got[n], want[n], rtol=1e-6, atol=1e-9, msg=n)
    # The comparison can fail: had the warm-up kept its graph, the backbone would get more gradient.
    leaky = reference_grads(t, batch, params, gen_state, warmup_with_grad=True)
    assert not torch.allclose(leaky["backbone.weight"], want["backbone.weight"])


def test_stage_single_with_warmup_loads_clips_of_w_plus_one(tmp_path):
    cfg = d.base_config(batch_size=2, single={"epochs": 1, "warmup_frames": 2}, multi={"enabled": False})
    t = Trainer(cfg, tmp_path, d.COMPONENTS)
    calls = []
    real = t.model.warmup
    t.model.warmup = lambda f, s: (calls.append(f["images"].shape), real(f, s))[1]
    history = t.run()
    # 3 scenes x (4 - 3 + 1) clips of 3 frames, batches of 2: 3 steps of 2 warm-up frames each.
    assert len(history) == 3 and len(calls) == 6 and all(c[0] == 2 for c in calls)
    assert t.clip_frames("single") == 3 and t.clip_frames("multi") == 2


def test_clip_shorter_than_its_warmup_is_an_error_naming_the_keys(tmp_path):
    t = clip_trainer(tmp_path, W=1, S=2)
    batch = first_batch(t)
    short = {k: (v[:, :2] if isinstance(v, torch.Tensor) and v.dim() >= 2 and v.shape[1] == 3 else v)
             for k, v in batch.items()}
    with pytest.raises(ValueError, match=r"a clip of 2 frames is shorter than train.multi.warmup_frames \(1\) "
                                         r"\+ train.multi.clip_len \(2\) = 3"):
        t._step(short, "multi", "test")
    # Scenes of 4 frames hold no clip of 3 + 2 frames.
    cfg = d.base_config(single={"enabled": False}, multi={"clip_len": 2, "warmup_frames": 3})
    with pytest.raises(ValueError, match=r"no scene holds a clip of train.multi.warmup_frames \(3\) "
                                         r"\+ train.multi.clip_len \(2\) = 5 frames"):
        Trainer(cfg, tmp_path, d.COMPONENTS)


def test_warmup_needs_a_model_with_warmup(tmp_path):
    class NoWarmup(d.DoubleModel):
        warmup = None

    comp = Components(lambda cfg, table: NoWarmup(cfg, table), d.build_dataset, d.collate, d.DEFAULTS)
    cfg = d.base_config(multi={"clip_len": 1, "warmup_frames": 2})
    with pytest.raises(ValueError, match=r"train.multi.warmup_frames=2 needs a model with a warmup\(frame, state\)"):
        Trainer(cfg, tmp_path, comp)


def test_multi_stage_augments_whole_clips_when_configured(tmp_path):
    t = clip_trainer(tmp_path, W=1, S=1, multi={"augment": {"flip_prob": 1.0, "max_rotation_deg": 0.0}})
    ds = t._stage_data("multi")[0]
    assert isinstance(ds, SceneAugment)
    raw, item = ds.dataset[0], ds[0]
    assert torch.equal(item["semantics"], raw["semantics"].flip(2))   # (T, X, Y, Z): y flipped on every frame
    flip_y = torch.diag(torch.tensor([1.0, -1.0, 1.0, 1.0], dtype=torch.float64))
    assert torch.equal(item["cam_to_ego"], flip_y @ raw["cam_to_ego"])
    # Off by default: current configs keep unaugmented clips.
    assert not isinstance(clip_trainer(tmp_path / "b", W=1, S=1)._stage_data("multi")[0], SceneAugment)


def test_supervised_frames_carry_the_clip_so_far(tmp_path):
    """clip_history: frames 0..t of the clip (warm-up frames included) of masks, poses and scene starts."""
    t = clip_trainer(tmp_path, W=2, S=2)
    batch = first_batch(t)
    warm, sup = t._split_clip(batch, "multi")
    assert all("clip_history" not in f for f in warm)
    for k, f in enumerate(sup):
        hist = f["clip_history"]
        assert set(hist) == {"mask_camera", "ego_to_global", "is_first"}
        assert hist["mask_camera"].shape[1] == 3 + k                     # W + 1 + k frames
        assert torch.equal(hist["mask_camera"], batch["mask_camera"][:, :3 + k])
        assert torch.equal(hist["ego_to_global"][:, -1], f["ego_to_global"])
    # lone frames (stage single without warm-up) carry none
    assert "clip_history" not in t._split_clip({"images": torch.zeros(1, 2, 3, 8, 12)}, "single")[1][0]


# ---- the real model in the single-frame stage: warm-up frames build the state it starts from
class SyntheticClips(torch.utils.data.Dataset):
    """Scenes of ``frames`` frames of the model tests' hand-built scene (the car moves along x)."""

    def __init__(self, clip_len=None, num_scenes=2, frames=3):
        from synthetic import TABLE, make_batch

        self.table, self.clip_len = TABLE, clip_len
        self.scenes = []
        for s in range(num_scenes):
            items = []
            for f in range(frames):
                b = make_batch(1, car_x=4 + 2 * f, frame=f, seed=10 * s + f)
                b["mask_camera"] = torch.zeros_like(b["mask_camera"])
                b["mask_camera"][:, 4 * f:4 * f + 6] = True      # each frame sees a band further along x
                items.append({k: (v[0] if isinstance(v, (torch.Tensor, list)) else v) for k, v in b.items()})
            self.scenes.append(items)
        n = clip_len or 1
        self.index = [(s, f) for s in range(num_scenes) for f in range(frames - n + 1)]

    def __len__(self):
        return len(self.index)

    def __getitem__(self, i):
        s, f = self.index[i]
        if not self.clip_len:
            return self.scenes[s][f]
        items = self.scenes[s][f:f + self.clip_len]
        return {k: (torch.stack([it[k] for it in items]) if isinstance(items[0][k], torch.Tensor)
                    else [it[k] for it in items]) for k in items[0]}


def synthetic_dataset(format, root, split, image_size=None, clip_len=None):
    return SyntheticClips(clip_len)


def real_trainer(tmp_path, encoder, warmup_frames, region="camera"):
    from sgetaichi.config import validate
    from sgetaichi.models import DEFAULTS, build_model
    from synthetic import tiny_cfg

    enc = {"type": encoder}
    if encoder == "streaming":
        enc["streaming"] = {"num_new": 16}
    raw = {"model": tiny_cfg(encoder=enc, loss={"depth_splat_weight": 0.0, "region": region}),
           "data": {"format": "nuscenes", "root": "unused"},
           "train": {"single": {"epochs": 1, "max_iters": 1, "warmup_frames": warmup_frames,
                                "augment": {"flip_prob": 0.0, "max_rotation_deg": 0.0}},
                     "multi": {"enabled": False}, "schedule": {"warmup_iters": 1}, "tensorboard": False,
                     "progress": False, "checkpoint_interval": 10},
           "eval": {"progress": False}}
    comp = Components(build_model, synthetic_dataset, d.collate, DEFAULTS)
    cfg = validate(raw, DEFAULTS, synthetic_dataset)
    return Trainer(cfg, tmp_path, comp)


def spy_supervised_states(t):
    """Record the state each supervised frame starts from, and what the encoder ran on."""
    seen = {"states": [], "after": [], "encoder_calls": 0}
    model = t.model

    def forward(frame, state):
        seen["states"].append(state)
        out, new = model(frame, state)
        seen["after"].append(new)
        return out, new

    t.ddp = forward
    hook = model.encoder.register_forward_hook(lambda *a: seen.__setitem__("encoder_calls", seen["encoder_calls"] + 1))
    return seen, hook


@pytest.mark.parametrize("W", [0, 2])
def test_single_stage_warmup_gives_the_streaming_encoder_a_carried_state(tmp_path, W):
    t = real_trainer(tmp_path, "streaming", W)
    assert t.clip_frames("single") == (W + 1 if W else None)
    seen, hook = spy_supervised_states(t)
    history = t.run()
    hook.remove()
    assert len(history) == 1 and len(seen["states"]) == 1 and seen["encoder_calls"] == W + 1
    start, after = seen["states"][0], seen["after"][0]
    if W:   # the supervised frame starts from the warm-up frames' slots and carries some of them
        assert start is not None and all(s is not None for s in start.encoder.slots)
        assert after.encoder.stats[0]["kept"] > 0
    else:   # a fresh state: every slot new
        assert start is None
        assert after.encoder.stats[0]["kept"] == 0 and after.encoder.stats[0]["fresh"] == 64


def test_single_stage_warmup_runs_for_the_per_frame_encoder_and_skips_its_warmup_frames(tmp_path):
    t = real_trainer(tmp_path, "per_frame", 2)
    assert t.clip_frames("single") == 3        # the same clips as the streaming encoder's recipe
    seen, hook = spy_supervised_states(t)
    history = t.run()
    hook.remove()
    assert len(history) == 1 and bool(torch.isfinite(torch.tensor(history[0]["loss"])))
    assert seen["encoder_calls"] == 1          # only the supervised frame: nothing to carry, nothing run
    assert seen["states"][0] is not None and seen["states"][0].encoder is None


@pytest.mark.parametrize("region", ["camera", "observed", "all"])
def test_the_losses_count_the_region_of_the_clip_so_far(tmp_path, region):
    """Single stage, 2 warm-up frames: the supervised frame 2 counts its band, the three bands, or all."""
    t = real_trainer(tmp_path, "streaming", 2, region)
    got = []
    real = t.model.criterion.region
    t.model.criterion.region = lambda batch: (got.append(real(batch)), got[-1])[1]
    t.run()
    assert len(got) == 1
    x_seen = None if got[0] is None else torch.nonzero(got[0][0].any(-1).any(-1)).flatten().tolist()
    want = {"camera": list(range(8, 14)), "observed": list(range(0, 14)), "all": None}[region]
    assert x_seen == want
