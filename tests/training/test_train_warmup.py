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
