"""The step profiler: it runs the trainer's real step, its parts add up, and it leaves nothing patched."""
import pytest
import torch

from sgetaichi.training import Trainer
from sgetaichi.training.step_profile import PartClock, compare_steps, format_comparison, format_profile, profile_steps

import training_double as d


def trainer(tmp_path, **train):
    return Trainer(d.base_config(batch_size=2, **train), tmp_path, d.COMPONENTS)


def parts(res) -> dict:
    return {r["part"]: r["seconds"] for r in res["parts"]}


def test_profile_runs_real_optimiser_steps_and_its_parts_add_up(tmp_path):
    t = trainer(tmp_path)
    before = {n: p.detach().clone() for n, p in t.model.named_parameters()}
    res = profile_steps(t, "single", iters=3, warmup=1)
    moved = [n for n, p in t.model.named_parameters() if not torch.equal(p, before[n])]
    assert "backbone.weight" in moved and "head.weight" in moved   # 4 optimiser steps happened
    p = parts(res)
    for name in ("data", "forward", "forward/backbone", "forward/head", "losses", "backward", "optimiser step",
                 "rest of the step", "forward/(model's own code)"):
        assert name in p, name
    assert all(v >= 0 for k, v in p.items() if k != "forward/(model's own code)")
    # the sub-modules are inside the forward; the top-level parts tile the iteration
    assert p["forward/backbone"] + p["forward/head"] <= p["forward"] + 1e-6
    top = sum(p[k] for k in ("data", "forward", "losses", "backward", "optimiser step", "rest of the step"))
    assert top == pytest.approx(res["seconds_per_iteration"], rel=0.05, abs=2e-3)
    assert res["iterations"] == 3 and res["stage"] == "single"
    assert "s per iteration over 3 iterations" in format_profile(res)
    assert 0 < res["cpu_seconds_per_iteration"] and "s CPU)" in format_profile(res)


def test_profile_leaves_nothing_patched(tmp_path):
    t = trainer(tmp_path)
    backward, step = torch.Tensor.backward, type(t.model).losses
    profile_steps(t, "single", iters=1, warmup=0, top_ops=3, op_iters=1)
    assert torch.Tensor.backward is backward
    assert "losses" not in vars(t.model) and type(t.model).losses is step
    assert not hasattr(t.optimizer.step, "part_clock")
    assert all(not m._forward_hooks and not m._forward_pre_hooks for m in t.model.modules())


def test_profile_lists_operators_and_warmup_frames(tmp_path):
    t = trainer(tmp_path, single={"enabled": False}, multi={"epochs": 1, "clip_len": 2, "warmup_frames": 1})
    res = profile_steps(t, "multi", iters=2, warmup=1, top_ops=5, op_iters=1)
    assert parts(res)["warm-up frames"] > 0
    assert 0 < len(res["top_ops"]) <= 5
    assert all(r["self_cpu_s"] > 0 and r["calls"] >= 1 for r in res["top_ops"])
    ops = [r["self_cpu_s"] for r in res["top_ops"]]
    assert ops == sorted(ops, reverse=True)


def test_profile_of_a_disabled_stage_is_an_error_naming_it(tmp_path):
    t = trainer(tmp_path, multi={"enabled": False})
    with pytest.raises(ValueError, match="'multi' is not enabled"):
        profile_steps(t, "multi")
    with pytest.raises(ValueError, match="iters must be >= 1"):
        profile_steps(t, "single", iters=0)


def test_part_clock_times_only_while_on_and_unwraps():
    class Box:
        def f(self, x):
            return x + 1

    box, clock = Box(), PartClock()
    clock.wrap(box, "f", "f")
    assert box.f(1) == 2 and "f" not in clock.seconds      # off: not timed
    clock.on = True
    box.f(1)
    assert clock.seconds["f"] > 0
    clock.remove()
    assert "f" not in vars(box) and box.f(1) == 2


def test_a_sub_module_is_timed_only_inside_its_parent_part():
    """SGE's warm-up frames run the encoder outside the model's forward: not charged to it."""
    layer, clock = torch.nn.Linear(2, 2), PartClock()
    clock.hook_module(layer, "forward/layer", within="forward")
    clock.on = True
    layer(torch.zeros(1, 2))                       # outside the forward
    assert "forward/layer" not in clock.seconds
    clock.start("forward")
    layer(torch.zeros(1, 2))
    clock.stop("forward")
    assert 0 < clock.seconds["forward/layer"] <= clock.seconds["forward"]
    clock.remove()
    assert not layer._forward_hooks and not layer._forward_pre_hooks


def test_compare_takes_turns_and_gives_ratios_to_the_first(tmp_path):
    a, b = trainer(tmp_path / "a"), trainer(tmp_path / "b")
    order = []
    for name, t in (("a", a), ("b", b)):
        step = t._step
        t._step = lambda batch, stage, where, _s=step, _n=name: (order.append(_n), _s(batch, stage, where))[1]
    res = compare_steps({"a": a, "b": b}, "single", iters=3, warmup=1, cpu_clock=True)
    assert order == ["a", "b"] * 4                      # one warm-up round, then three timed rounds
    assert res["reference"] == "a" and res["ratios"]["a"] == {"wall": 1.0, "cpu": 1.0}
    for name in ("a", "b"):
        v = res["variants"][name]
        assert v["iterations"] == 3 and v["clock"] == "cpu" and v["median_cpu_seconds"] > 0
        assert res["ratios"][name]["cpu"] == pytest.approx(v["median_cpu_seconds"] / res["variants"]["a"]["median_cpu_seconds"])
        assert "forward/backbone" in parts(v)
    text = format_comparison(res)
    assert text.splitlines()[1].startswith("a") and "== b" in text
    assert all(not m._forward_hooks for m in a.model.modules()) and torch.Tensor.backward.__name__ == "backward"
    with pytest.raises(ValueError, match="at least two"):
        compare_steps({"a": a}, "single")


def test_the_allocator_setting_is_checked_and_applied_once():
    from sgetaichi.training.launch import configure_allocator

    assert configure_allocator("system") is False
    with pytest.raises(ValueError, match="train.allocator must be 'keep' or 'system'"):
        configure_allocator("jemalloc")
    import ctypes.util
    if ctypes.util.find_library("c"):   # glibc hosts (Linux): mallopt accepts all three settings
        assert configure_allocator("keep") is True


def test_the_eval_stage_times_the_test_time_forward_with_the_state_carried(tmp_path):
    """stage "eval": model(batch, state) + predict in eval mode, no gradients, no optimiser step; the
    state is fresh at each val scene's first frame (2 scenes of 4 frames here) and carried otherwise."""
    t = trainer(tmp_path)
    before = {n: p.detach().clone() for n, p in t.model.named_parameters()}
    seen = []
    forward = t.model.forward

    def spy(batch, state=None):
        seen.append((int(batch["frame_index"][0]), state is None, t.model.training, torch.is_grad_enabled()))
        return forward(batch, state)

    t.model.forward = spy
    res = profile_steps(t, "eval", iters=5, warmup=1)
    del t.model.forward
    assert all(torch.equal(p, before[n]) for n, p in t.model.named_parameters())
    assert [f for f, *_ in seen] == [0, 1, 2, 3, 0, 1]          # the val scenes in order, then around again
    assert [fresh for _, fresh, *_ in seen] == [True, False, False, False, True, False]
    assert not any(training or grad for *_, training, grad in seen)
    assert t.model.training                                      # the trainer's mode is given back
    p = parts(res)
    assert p["predict"] > 0 and p["forward"] > 0 and "backward" not in p and "optimiser step" not in p
    top = sum(p[k] for k in ("data", "forward", "predict", "rest of the step"))
    assert top == pytest.approx(res["seconds_per_iteration"], rel=0.05, abs=2e-3)
    assert res["stage"] == "eval" and res["iterations"] == 5


def test_op_kinds_sort_operators_by_what_they_work_on():
    from sgetaichi.training.step_profile import op_kind

    vol = [1, 16, 100, 100, 8]
    assert op_kind("aten::mkldnn_convolution", [vol, [16, 16, 3, 3, 3], [], []]) == "3D convolutions 3x3x3"
    assert op_kind("aten::convolution_backward", [vol, vol, [16, 16, 3, 3, 3], []]) == "3D convolutions 3x3x3"
    assert op_kind("aten::slow_conv3d_forward", [vol, [48, 16, 1, 1, 1], []]) == "3D convolutions 1x1x1"
    assert op_kind("aten::mkldnn_convolution", [[6, 64, 21, 48], [64, 64, 3, 3], []]) == "2D convolutions"
    assert op_kind("aten::addmm", [[64], [6048, 64], [64, 64]]) == "matrix products and attention"
    assert op_kind("aten::_scaled_dot_product_flash_attention_for_cpu", [[1, 4, 128, 16]]) == \
        "matrix products and attention"
    assert op_kind("_SplatFunction", [[1152, 3]]) == "Taichi kernels"
    assert op_kind("aten::native_batch_norm", [vol, [16], [16]]) == "passes over large tensors"
    assert op_kind("aten::add", [[4096, 64], [4096, 64], []]) == "small operators"
    assert op_kind("aten::cat", [[], []]) == "small operators"       # a tensor list's shapes are not recorded


def test_profile_by_kind_covers_every_operator(tmp_path):
    t = trainer(tmp_path)
    res = profile_steps(t, "single", iters=1, warmup=1, op_iters=1, by_kind=True)
    kinds = {r["kind"]: r for r in res["op_kinds"]}
    assert sum(r["pct"] for r in kinds.values()) == pytest.approx(100.0)
    assert kinds["small operators"]["calls"] > 0 and res["top_ops"] == []
    assert "every operator by kind" in format_profile(res)
