"""SGE end to end at a tiny size: the persistent state, EMC, resets, warm-up, switches, bad input."""
import math

import numpy as np
import pytest
import torch

from sgetaichi.models import build_model
from sgetaichi.models.encoders import StreamState

from synthetic import TABLE, make_batch, tiny_cfg

K, M = 64, 16


def sge_cfg(streaming=None, loss=None, **over):
    enc = {"type": "streaming", "streaming": {"num_new": M, **(streaming or {})}}
    return tiny_cfg(encoder=enc, loss=loss or {}, **over)


def build(streaming=None, loss=None, seed=0, **over):
    torch.manual_seed(seed)
    return build_model(sge_cfg(streaming, loss, **over), TABLE)


def motion(yaw=0.0, t=(0.0, 0.0, 0.0)):
    m = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    m[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return m


def frame(i, ego=None, b=1):
    batch = make_batch(b, frame=i)
    if ego is not None:
        batch["ego_motion"] = ego.expand(b, 4, 4).clone()
    return batch


def test_state_carries_k_slots_and_trains_end_to_end():
    model = build().train()
    out, state = model(frame(0))
    assert isinstance(state.encoder, StreamState) and len(state.encoder.slots[0]) == K
    assert state.encoder.stats[0] == {"kept": 0, "fresh": K, "mean_confidence": pytest.approx(
        float(state.encoder.slots[0].rho.mean()))}
    losses, state = model.losses(out, frame(0), state)
    assert {"loss_depth_splat", "loss_fov"} <= set(losses) and "loss_consistency" not in losses
    state = state.detach()
    out, state = model(frame(1, motion(0.1, (1.0, 0.0, 0.0))), state)
    st = state.encoder.stats[0]
    assert st["kept"] + st["fresh"] == K and st["fresh"] >= M and st["kept"] > 0
    losses, state = model.losses(out, frame(1), state)
    model.zero_grad()
    losses["loss"].backward()
    named = dict(model.named_parameters())
    for name in ("encoder.emc.gate", "encoder.emc.upd.0.weight", "encoder.fine.mlp.0.weight",
                 "encoder.fine_head.geometry.weight", "backbone.conv1.weight"):
        g = named[name].grad
        assert g is not None and bool(torch.isfinite(g).all()) and float(g.abs().sum()) > 0, name


def _carried(model, ego):
    """Decoded fine centres of frame 0 and the reference positions they are carried to in frame 1."""
    model.eval()
    with torch.no_grad():
        _, s0 = model(frame(0))
        mu = s0.encoder.slots[0].means.double().clone()
        _, s1 = model(frame(1, ego), s0)
    return mu, s1.encoder.slots[0], s1


@pytest.mark.parametrize("ego", [motion(), motion(0.0, (2.5, -1.0, 0.2)), motion(0.4), motion(-0.3, (1.0, 2.0, 0.0))],
                         ids=["static", "translation", "rotation", "both"])
def test_carried_centres_move_exactly_by_the_ego_motion(ego):
    model = build(streaming={"emc": "geometric"})
    mu, st, s1 = _carried(model, ego)
    kept = s1.encoder.stats[0]["kept"]
    assert kept > 0
    keep_ids = st.slot_id[:kept]
    # the survivors' slot ids are frame-0 ids (0..K-1) and index frame 0's slots
    assert bool((keep_ids < K).all())
    want = mu.numpy()[keep_ids.numpy()] @ ego[:3, :3].numpy().T + ego[:3, 3].numpy()
    got = st.ref_positions[:kept].double().numpy()
    assert np.allclose(got, want, atol=1e-5)   # float32 state, float64 reference


def test_emc_none_leaves_the_state_where_it_was():
    model = build(streaming={"emc": "none"})
    assert model.encoder.emc is None
    mu, st, s1 = _carried(model, motion(0.4, (3.0, 0.0, 0.0)))
    kept = s1.encoder.stats[0]["kept"]
    assert torch.allclose(st.ref_positions[:kept].double(), mu[st.slot_id[:kept]], atol=1e-6)


def test_scene_start_resets_the_state():
    model = build().eval()
    with torch.no_grad():
        _, s = model(frame(0))
        _, s = model(frame(1), s)
        assert s.encoder.stats[0]["kept"] > 0
        _, s = model(frame(0), s)        # is_first: a new scene
    assert s.encoder.stats[0]["kept"] == 0 and int(s.encoder.slots[0].age.max()) == 0
    # per sample: only the sample whose scene starts is reset
    two = model.init_state(2, "cpu")
    with torch.no_grad():
        _, two = model(frame(0, b=2), two)
        b = frame(1, b=2)
        b["is_first"] = torch.tensor([True, False])
        _, two = model(b, two)
    assert two.encoder.stats[0]["kept"] == 0 and two.encoder.stats[1]["kept"] > 0


def test_warmup_frames_leave_no_gradient_and_build_the_state():
    model = build().train()
    model.zero_grad(set_to_none=True)
    state = model.warmup(frame(0))
    state = model.warmup(frame(1), state)
    assert all(p.grad is None for p in model.parameters())
    assert state.encoder.stats[0]["kept"] > 0 and not state.encoder.feats.requires_grad
    out, state = model(frame(2), state)
    assert state.encoder.stats[0]["kept"] > 0
    model.losses(out, frame(2), state)[0]["loss"].backward()
    assert model.encoder.emc.gate.grad is not None


def test_switches_change_what_they_should():
    base = build()
    names = {n for n, _ in base.named_parameters()}
    # the accuracy policy adds its head (and its loss), nothing else
    acc = build(streaming={"policy": "multinomial_acc"})
    assert {n for n, _ in acc.named_parameters()} - names == {"encoder.acc_head.weight", "encoder.acc_head.bias"}
    acc.train()
    out, st = acc(frame(0))
    assert "loss_accuracy" in acc.losses(out, frame(0), st)[0]
    out, st = acc(frame(1), st.detach())
    # geometric EMC drops only the FiLM module
    geo = build(streaming={"emc": "geometric"})
    assert names - {n for n, _ in geo.named_parameters()} == {n for n in names if n.startswith("encoder.emc.")}
    # DS off, CL on
    m = build(loss={"depth_splat_weight": 0.0, "consistency_weight": 1.0}).train()
    out, st = m(frame(0))
    l0, st = m.losses(out, frame(0), st)
    assert "loss_depth_splat" not in l0
    out, st = m(frame(1), st.detach())
    l1, _ = m.losses(out, frame(1), st)
    assert "loss_consistency" in l1 and bool(torch.isfinite(l1["loss_consistency"]))
    # the pruning policy, the budget and the confidence constants reach the engine's StateConfig, nothing else
    for streaming, field, value in [({"policy": "topk"}, "policy", "topk"), ({"policy": "opacity"}, "policy", "opacity"),
                                    ({"num_new": 8}, "num_new", 8), ({"lam_dyn": 0.5}, "lam_dyn", 0.5),
                                    ({"beta": 5.0}, "beta", 5.0)]:
        m = build(streaming=streaming)
        assert getattr(m.encoder.state_cfg, field) == value
        assert {n for n, _ in m.named_parameters()} == names
        others = {f: getattr(m.encoder.state_cfg, f) for f in ("num_slots", "num_new", "policy", "lam", "lam_dyn",
                                                                 "beta") if f != field}
        assert others == {f: getattr(base.encoder.state_cfg, f) for f in others}
    # density-aware sampling keeps the splatted occupancy in the state
    d = build(streaming={"beta": 2.0}).eval()
    with torch.no_grad():
        _, st = d(frame(0))
    assert st.encoder.density is not None and st.encoder.density.shape == (1, 16, 16, 4)
    assert base.eval()(frame(0))[1].encoder.density is None


def test_per_frame_and_streaming_share_every_per_frame_parameter():
    torch.manual_seed(0)
    per_frame = build_model(tiny_cfg(), TABLE)
    sge = build(streaming={"emc": "geometric"})
    assert {n for n, _ in per_frame.named_parameters()} == {n for n, _ in sge.named_parameters()}


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="num_new"):
        build(streaming={"num_new": K + 1})
    with pytest.raises(ValueError, match="emc"):
        build(streaming={"emc": "film"})
    with pytest.raises(ValueError, match="streaming.region"):
        build(streaming={"region": [0, 0, 0, -1, 1, 1]})
    with pytest.raises(ValueError, match="policy"):
        build(streaming={"policy": "best"})
    model = build().train()
    batch = frame(0)
    del batch["lidar_depth"]
    out, st = model(batch)
    with pytest.raises(KeyError, match="lidar_depth"):
        model.losses(out, batch, st)
    bad = frame(1)
    bad["ego_motion"][0, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="ego_motion"):
        model(bad, st)


def test_checkpoints_do_not_cross_encoder_types():
    sge = build()
    torch.manual_seed(0)
    per_frame = build_model(tiny_cfg(), TABLE)
    with pytest.raises(RuntimeError, match="encoder.emc"):
        per_frame.load_state_dict(sge.state_dict())
    with pytest.raises(RuntimeError, match="encoder.emc"):
        sge.load_state_dict(per_frame.state_dict())


def _transformer_inputs(model):
    """Run frames 0 and 1 (training mode); the fine features the point transformer got in frame 1,
    and how many of them were carried."""
    seen = []
    hook = model.encoder.transformer.register_forward_pre_hook(lambda m, args: seen.append(args[1].detach()))
    model.train()
    out, state = model(frame(0))
    _, state = model.losses(out, frame(0), state)
    out, state = model(frame(1, motion(0.1, (1.0, 0.0, 0.0))), state.detach())
    hook.remove()
    return out, state, seen[-1][0], state.encoder.stats[0]["kept"]


def test_carry_norm_normalises_each_carried_feature_and_trains():
    off = build()
    assert off.encoder.carry_norm is None and not any("carry_norm" in n for n, _ in off.named_parameters())
    _, _, feats, kept = _transformer_inputs(off)
    assert kept > 0
    assert not torch.allclose(feats[:kept].std(dim=-1, unbiased=False), torch.ones(kept), atol=0.05)
    on = build(streaming={"carry_norm": True})
    out, state, feats, kept = _transformer_inputs(on)
    carried, fresh = feats[:kept], feats[kept:]
    # LayerNorm at its initial affine (weight 1, bias 0): zero mean, unit variance per carried slot
    assert torch.allclose(carried.mean(dim=-1), torch.zeros(kept), atol=1e-5)
    assert torch.allclose(carried.std(dim=-1, unbiased=False), torch.ones(kept), atol=1e-3)
    assert not torch.allclose(fresh.std(dim=-1, unbiased=False), torch.ones(fresh.shape[0]), atol=0.05)
    losses, _ = on.losses(out, frame(1), state)
    on.zero_grad()
    losses["loss"].backward()
    assert float(on.encoder.carry_norm.weight.grad.abs().sum()) > 0
