"""A non-finite loss, gradient or parameter stops the run (naming step and parameter) or skips the step."""
import pytest
import torch

from sgetaichi.training import Trainer
from sgetaichi.training import checkpoint as ck
from sgetaichi.training import trainer as trainer_mod

import training_double as d

CFG = dict(batch_size=2, single={"epochs": 1}, multi={"enabled": False}, checkpoint_interval=1,
           keep_checkpoints=0)


def nan_gradient_at(param: torch.nn.Parameter, call: int):
    """Make ``param``'s gradient NaN in its ``call``-th backward pass (0-based)."""
    seen = {"n": 0}

    def hook(grad):
        seen["n"] += 1
        return torch.full_like(grad, float("nan")) if seen["n"] - 1 == call else grad

    param.register_hook(hook)


def assert_all_checkpoints_finite(work):
    for p in ck.list_checkpoints(work):
        ckpt = ck.load_checkpoint(p)
        assert ck.first_nonfinite(ckpt) is None, p


def test_nan_gradient_stops_naming_step_and_parameter(tmp_path):
    t = Trainer(d.base_config(**CFG), tmp_path, d.COMPONENTS)
    nan_gradient_at(t.model.head.weight, 3)
    with pytest.raises(ck.NonFiniteError, match=r"non-finite gradient at stage single iteration 3 .*"
                                                r"first parameter with a non-finite gradient: head.weight"):
        t.run()
    assert ck.latest_checkpoint(tmp_path).name == ck.checkpoint_name(3)
    assert_all_checkpoints_finite(tmp_path)


def test_nan_loss_stops_naming_the_loss(tmp_path):
    t = Trainer(d.base_config(**CFG), tmp_path, d.COMPONENTS)
    real, calls = t.model.losses, {"n": 0}

    def losses(outputs, batch, state):
        out, state = real(outputs, batch, state)
        calls["n"] += 1
        if calls["n"] == 3:
            out = {**out, "loss": out["loss"] * float("nan")}
        return out, state

    t.model.losses = losses
    with pytest.raises(ck.NonFiniteError, match=r"non-finite loss at stage single iteration 2 .*loss=nan.*"
                                                r"first parameter with a non-finite gradient: backbone.weight"):
        t.run()
    assert_all_checkpoints_finite(tmp_path)


def test_skip_mode_skips_the_step_and_finishes(tmp_path):
    t = Trainer(d.base_config(**CFG, nonfinite={"action": "skip"}), tmp_path, d.COMPONENTS)
    nan_gradient_at(t.model.head.weight, 3)
    history = t.run()
    assert [h["skipped"] for h in history] == [0, 0, 0, 1, 0, 0]
    assert_all_checkpoints_finite(tmp_path)
    # The skipped step (the 4th) changed no weight; the ones around it did.
    w = [ck.load_checkpoint(ck.checkpoint_dir(tmp_path) / ck.checkpoint_name(s))["model"] for s in (3, 4, 5)]
    assert all(torch.equal(w[0][k], w[1][k]) for k in w[0])
    assert not torch.equal(w[1]["head.weight"], w[2]["head.weight"])
    assert all(torch.isfinite(p).all() for p in t.model.parameters())


def test_skip_mode_stops_after_too_many_skips_in_a_row(tmp_path):
    t = Trainer(d.base_config(**CFG, nonfinite={"action": "skip", "max_consecutive_skips": 1}), tmp_path,
                d.COMPONENTS)
    nan_gradient_at(t.model.head.weight, 1)
    nan_gradient_at(t.model.head.weight, 2)
    with pytest.raises(ck.NonFiniteError, match=r"iteration 2 .*2 non-finite steps in a row"):
        t.run()


def test_diverged_parameter_stops_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    real_build = trainer_mod.build_optimizer

    def build(model, cfg, scale=1.0):
        opt = real_build(model, cfg, scale)
        steps = {"n": 0}

        def poison(optimizer, args, kwargs):   # the update itself goes wrong at the third step
            steps["n"] += 1
            if steps["n"] == 3:
                with torch.no_grad():
                    model.bias[0, 0, 0, 0] = float("inf")

        opt.register_step_post_hook(poison)
        return opt

    monkeypatch.setattr(trainer_mod, "build_optimizer", build)
    t = Trainer(d.base_config(**{**CFG, "keep_checkpoints": 1}), tmp_path, d.COMPONENTS)
    with pytest.raises(ck.NonFiniteError, match=r"parameter bias is non-finite after the optimiser step of "
                                                r"stage single iteration 2"):
        t.run()
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == [ck.checkpoint_name(2)]
    assert_all_checkpoints_finite(tmp_path)
