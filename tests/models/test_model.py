"""The whole model end to end at a tiny size: forward, losses, predict, state, and a short overfit."""
import dataclasses
import os
import subprocess
import sys

import pytest
import torch

from sgetaichi.models import CPU_TINY, DEFAULTS, build_model, merge
from sgetaichi.models.outputs import DecoderOutput

from synthetic import TABLE, make_batch, tiny_cfg


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)  # parameter initialisation only
    return build_model(tiny_cfg(), TABLE)


def test_forward_losses_predict_end_to_end(model):
    model.train()
    batch = make_batch(2)
    out, state = model(batch)
    losses, state = model.losses(out, batch, state)
    assert {"loss", "loss_cls", "loss_mask", "loss_dice", "loss_gauss_sem", "loss_depth"} <= set(losses)
    assert all(v.dim() == 0 and bool(torch.isfinite(v)) for v in losses.values())
    total = sum(v for k, v in losses.items() if k != "loss")
    assert torch.allclose(losses["loss"], total)
    model.zero_grad()
    losses["loss"].backward()
    for name in ("backbone.conv1.weight", "lifting.head.depth.weight", "pyramid.stages.0.0.conv1.0.weight",
                 "encoder.fine.mlp.0.weight", "encoder.transformer.layers.0.f_cross.offsets.weight",
                 "encoder.fine_head.geometry.weight", "fusion.proj.0.weight", "decoder.instance_embed.weight",
                 "decoder.ref_logits", "decoder.class_head.weight"):
        g = dict(model.named_parameters())[name].grad
        assert g is not None and bool(torch.isfinite(g).all()) and float(g.abs().sum()) > 0, name
    # every parameter takes part (DistributedDataParallel needs no find_unused_parameters)
    assert [n for n, p in model.named_parameters() if p.grad is None] == []
    pred, state = model.predict(out, state)
    assert pred["semantics"].shape == (2, 16, 16, 4) and pred["semantics"].dtype == torch.int64
    assert pred["instances"].shape == (2, 16, 16, 4) and pred["instances"].dtype == torch.int64
    assert set(pred["semantics"].unique().tolist()) <= set(range(TABLE.num_classes))
    things = torch.isin(pred["semantics"], torch.tensor(TABLE.thing_classes))
    assert bool((pred["instances"][~things] == 0).all())


def _outputs_and_grads(m, batch):
    torch.manual_seed(0)   # any draw inside the step (dropout, point sampling) the same in both
    m.train()
    m.zero_grad()
    out, state = m(batch)
    losses, _ = m.losses(out, batch, state)
    losses["loss"].backward()
    grads = {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}
    return out, {k: float(v) for k, v in losses.items()}, grads


def _float_tensors(out) -> dict:
    """Every floating-point tensor field of a ModelOutputs (the decoder's as ``decoder.<name>``)."""
    fields = {f.name: getattr(out, f.name) for f in dataclasses.fields(out)}
    fields.update({f"decoder.{f.name}": getattr(out.decoder, f.name) for f in dataclasses.fields(out.decoder)})
    return {k: v for k, v in fields.items() if isinstance(v, torch.Tensor) and v.is_floating_point()}


def test_taichi_and_torch_splat_backends_give_the_same_model_outputs_losses_and_gradients(model):
    """The model with the Taichi splat (the default) and with its torch reference: the same weights and
    batch give the same volumes, logits, losses and parameter gradients (float32 sums in another order)."""
    batch = make_batch(1)
    runs = {}
    for backend in ("taichi", "torch"):
        m = build_model(tiny_cfg(splat={"backend": backend}), TABLE)
        m.load_state_dict(model.state_dict())
        runs[backend] = _outputs_and_grads(m, batch)
    (out_t, loss_t, grad_t), (out_r, loss_r, grad_r) = runs["taichi"], runs["torch"]
    assert out_t.gauss_occupancy.shape == (1, 16, 16, 4)
    tensors_t, tensors_r = _float_tensors(out_t), _float_tensors(out_r)
    assert tensors_t.keys() == tensors_r.keys()
    for k, v in tensors_t.items():
        torch.testing.assert_close(v, tensors_r[k], rtol=1e-3, atol=1e-4, msg=lambda m, k=k: f"output {k}: {m}")
    assert len(tensors_t) >= 3 and {"gauss_occupancy", "decoder.mask_feats"} <= tensors_t.keys()
    assert loss_t.keys() == loss_r.keys()
    for k in loss_t:
        assert loss_t[k] == pytest.approx(loss_r[k], rel=1e-3, abs=1e-5), k
    assert grad_t.keys() == grad_r.keys()
    for n in grad_t:
        torch.testing.assert_close(grad_t[n], grad_r[n], rtol=1e-2, atol=1e-4, msg=lambda m, n=n: f"grad {n}: {m}")


def test_state_carries_tracked_queries_and_resets_on_first_frame(model):
    model.train()
    b0 = make_batch(1, frame=0)
    out, state = model(b0)
    _, state = model.losses(out, b0, state)
    # the car (instance 1) is matched to one instance slot, which carries into the next frame
    assert int((state.slot_gt == 1).sum()) == 1 and int(state.carry.sum()) == 1
    state = model.detach_state(state)
    assert not state.queries.requires_grad
    b1 = make_batch(1, frame=1, car_x=11)
    out1, state1 = model(b1, state)
    _, state1 = model.losses(out1, b1, state1)
    assert torch.equal(state1.slot_gt == 1, state.slot_gt == 1)  # same slot keeps the car
    out2, state2 = model(make_batch(1, frame=0), model.detach_state(state1))
    assert not bool(state2.carry.any())  # is_first: fresh start


def test_eval_predictions_keep_track_ids_over_a_scene(model):
    model.eval()
    state = None
    with torch.no_grad():
        out, state = model(make_batch(1, frame=0), state)
        _, state = model.predict(out, state)
        out, state = model(make_batch(1, frame=1), state)
        pred, state = model.predict(out, state)
    assert state.tracks.track_ids.shape == (1, 6)
    assert pred["instances"].max() <= state.tracks.next_id.max()
    model.train()


def test_param_groups_cover_every_parameter_once(model):
    groups = model.param_groups(2e-4, 2e-5, 0.01)
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids)) == sum(1 for p in model.parameters() if p.requires_grad)
    bb = {id(p) for p in model.backbone.parameters()}
    for g in groups:
        assert all((id(p) in bb) == (g["lr"] == 2e-5) for p in g["params"])
        assert all(p.dim() > 1 or g["weight_decay"] == 0 for p in g["params"])


def test_config_rejects_unknown_keys_and_presets_are_valid():
    with pytest.raises(KeyError, match="model.decoder.nope"):
        build_model({"decoder": {"nope": 1}}, TABLE)
    merged = merge(DEFAULTS, CPU_TINY)
    assert merged["grid"]["voxel_size"] == 0.8 and merged["encoder"]["fine"]["num_queries"] == 1024
    assert DEFAULTS["encoder"]["fine"]["num_queries"] == 8192 and DEFAULTS["lifting"]["depth_bins"] == 92


def test_bad_batch_raises_clear_errors(model):
    batch = make_batch(1)
    del batch["intrinsics"]
    with pytest.raises(KeyError, match="intrinsics"):
        model(batch)
    batch = make_batch(1)
    batch["cam_to_ego"][0, 0, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="cam_to_ego"):
        model(batch)


def test_overfits_a_few_frames():
    torch.manual_seed(0)
    m = build_model(tiny_cfg(loss={"num_points": 512}), TABLE).train()
    opt = torch.optim.AdamW(m.param_groups(3e-3, 3e-3, 0.0))
    frames = [make_batch(1, frame=i, car_x=9 + i) for i in range(2)]
    history = []
    for step in range(30):
        state, total = None, 0.0
        for batch in frames:
            out, state = m(batch, state)
            losses, state = m.losses(out, batch, state)
            opt.zero_grad()
            losses["loss"].backward()
            opt.step()
            state = m.detach_state(state)
            total += float(losses["loss"])
        history.append(total)
    assert history[-1] < 0.4 * history[0], history


def test_predict_keeps_the_track_id_of_a_perfectly_detected_object(model):
    """Hand-made decoder outputs: instance query 2 sees the same car in every frame."""
    labels = model.labels
    q, d = model.num_instance + model.decoder.num_semantic, 4
    car = int(labels.to_index(torch.tensor(TABLE.id_of("car"))))
    feats = torch.zeros(1, d, 16, 16, 4)
    logits = torch.full((1, q, labels.num_nonfree + 1), -10.0)
    logits[..., -1] = 10.0
    logits[0, 2, -1], logits[0, 2, car] = -10.0, 10.0
    embed = torch.zeros(1, q, d)
    embed[0, 2, 0] = 10.0
    model.eval()
    with torch.no_grad():
        real, _ = model(make_batch(1))   # the other fields of the outputs; predict reads the decoder's
    model.train()
    state = model.init_state(1, "cpu")
    ids = []
    for frame in range(4):
        feats.zero_()
        feats[0, 0] = -10.0
        feats[0, 0, 3 + frame:6 + frame, 7:9, 1:3] = 1.0  # the car moves along x
        decoder = DecoderOutput([logits], [embed], feats, torch.zeros(1, model.num_instance, model.cfg["decoder"]["dim"]))
        outputs = dataclasses.replace(real, decoder=decoder)
        pred, state = model.predict(outputs, state)
        car_vox = pred["instances"][0, 3 + frame:6 + frame, 7:9, 1:3]
        assert bool((pred["instances"][0] > 0).sum() == car_vox.numel())
        ids.append(car_vox.unique().tolist())
    assert ids == [[1], [1], [1], [1]]
    assert bool(state.carry[0, 2]) and int(state.carry.sum()) == 1


BF16_CHECK = """
import torch
from sgetaichi.models import build_model
from synthetic import TABLE, make_batch, tiny_cfg

torch.set_num_threads(1)
torch.manual_seed(0)
model = build_model(tiny_cfg(), TABLE).train()
batch = make_batch(1)
with torch.autocast("cpu", dtype=torch.bfloat16):
    out, state = model(batch)
    losses, state = model.losses(out, batch, state)
bad = {k: (v.dtype, float(v)) for k, v in losses.items() if v.dtype != torch.float32 or not bool(torch.isfinite(v))}
assert not bad, bad
losses["loss"].backward()
pred, _ = model.predict(out, state)
assert pred["semantics"].dtype == torch.int64, pred["semantics"].dtype
print("bf16 ok")
"""


def test_bf16_autocast_keeps_losses_in_float32():
    """The trainer runs bf16 autocast on CUDA; the same code path under CPU autocast.

    In a fresh interpreter: run in this process after the rest of the suite, it failed
    in about one full-suite run in four during one session (the whole coarsest pyramid
    level, 4 x 4 x 1 here, came out non-finite and sample_new rejected the priority),
    then in none of 19 suite runs the next (6 of them of its engine, data and model
    parts), on another host (AVX2 only), with the code of either session. The likely
    cause, found afterwards: PyTorch issue 169688 (bf16 conv3d through oneDNN on
    AVX512-bf16/AMX CPUs is wrong when the innermost output is 1 at stride > 1), which is exactly this tiny grid's last stage (z: 2 -> 1 at
    stride 2); the pyramid's StridedConv3d now runs that case in float32. The fresh
    interpreter stays until a run on such a CPU confirms it."""
    env = {**os.environ, "TI_SKIP_VERSION_CHECK": "ON",
           "PYTHONPATH": os.pathsep.join([os.path.dirname(__file__), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-c", BF16_CHECK], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0 and "bf16 ok" in r.stdout, r.stdout + r.stderr


def test_losses_repeat_after_reloading_the_weights():
    """Every random draw is seeded from saved buffers: a reloaded model gives the same next loss."""
    cfg = tiny_cfg()
    a = build_model(cfg, TABLE).train()
    batch = make_batch(1)
    out, st = a(batch)
    a.losses(out, batch, st)  # advance the counters
    b = build_model(cfg, TABLE).train()
    b.load_state_dict(a.state_dict())
    out_a, st_a = a(batch)
    out_b, st_b = b(batch)
    la, _ = a.losses(out_a, batch, st_a)
    lb, _ = b.losses(out_b, batch, st_b)
    assert torch.equal(out_a.gaussians.means, out_b.gaussians.means)
    assert all(torch.allclose(la[k], lb[k]) for k in la)


def test_voxel_semantic_loss_is_a_config_switch(model):
    """Off by default (no head, no loss key); on, the head is trained and the loss is finite."""
    from sgetaichi.models.losses import voxel_semantic_loss

    assert model.voxel_sem_head is None
    m = build_model(tiny_cfg(loss={"voxel_semantic_weight": 2.0}), TABLE)
    batch = make_batch(1)
    out, state = m(batch)
    assert out.voxel_sem_logits.shape == (1, m.labels.num_nonfree + 1, 16, 16, 4)
    losses, _ = m.losses(out, batch, state)
    assert bool(torch.isfinite(losses["loss_voxel_sem"])) and float(losses["loss_voxel_sem"]) > 0
    losses["loss"].backward()
    assert float(m.voxel_sem_head.weight.grad.abs().sum()) > 0
    # by hand: a confident right answer costs ~0, a confident wrong one a lot; free weighs less
    target = torch.tensor([[[[0, 2]]]])  # (1, 1, 1, 2): a class-0 voxel and a free one (C = 3)
    right = torch.tensor([[10.0, -10.0], [-10.0, -10.0], [-10.0, 10.0]]).view(1, 3, 1, 1, 2)
    assert float(voxel_semantic_loss(right, target, None, 0.5)) < 1e-4
    wrong = torch.zeros(1, 3, 1, 1, 2)
    wrong[0, 1] = 10.0  # both voxels confidently class 1
    ce = float(torch.log(torch.exp(torch.tensor(10.0)) + 2.0))  # -log softmax: logits (0, 10, 0), true 0 or 2
    got = float(voxel_semantic_loss(wrong, target, None, 0.5))
    assert abs(got - ce) < 1e-4  # weighted mean of two equal losses
    valid = torch.tensor([[[[True, False]]]])
    assert abs(float(voxel_semantic_loss(wrong, target, valid, 0.5)) - ce) < 1e-4
    wrong[0, 1, 0, 0, 1], wrong[0, 2, 0, 0, 1] = -10.0, 10.0  # the free voxel now right, weighing 0.5 against 1
    both = float(voxel_semantic_loss(wrong, target, None, 0.5))
    assert abs(both - (ce * 1.0 + 0.0 * 0.5) / 1.5) < 1e-3


def test_image_semantic_loss_and_thing_weight_are_config_switches(model):
    """Off by default (no head, no key); on, the 2D head gets gradient; thing_weight changes the dense losses."""
    assert model.image_sem_head is None
    batch = make_batch(1)
    m = build_model(tiny_cfg(loss={"image_semantic_weight": 1.0}), TABLE).train()
    out, state = m(batch)
    assert out.image_sem_logits.shape[:3] == (1, 2, m.labels.num_nonfree)
    losses, _ = m.losses(out, batch, state)
    assert bool(torch.isfinite(losses["loss_image_sem"])) and float(losses["loss_image_sem"]) > 0
    losses["loss"].backward()
    assert float(m.image_sem_head.weight.grad.abs().sum()) > 0
    without = {k: v for k, v in batch.items() if k != "lidar_depth"}
    with pytest.raises(KeyError, match="lidar_depth"):
        m.losses(out, without, state)
    # thing_weight: the same forward, the dense losses move, the decoder's do not
    torch.manual_seed(0)
    a = build_model(tiny_cfg(), TABLE)
    torch.manual_seed(0)
    b = build_model(tiny_cfg(loss={"thing_weight": 5.0}), TABLE)
    out_a, st_a = a(batch)
    out_b, st_b = b(batch)
    la, _ = a.losses(out_a, batch, st_a)
    lb, _ = b.losses(out_b, batch, st_b)
    assert not torch.allclose(la["loss_gauss_sem"], lb["loss_gauss_sem"])
    assert torch.allclose(la["loss_mask"], lb["loss_mask"])


def test_depth_thing_weight_weights_the_object_cells_of_the_depth_loss():
    """The same forward; loss_depth becomes the weighted mean with the cells on objects x5, nothing else moves."""
    from sgetaichi.models.image_semantics import pixel_class_targets
    from sgetaichi.models.lifting import depth_loss

    batch = make_batch(1)
    torch.manual_seed(0)
    a = build_model(tiny_cfg(), TABLE)
    torch.manual_seed(0)
    b = build_model(tiny_cfg(loss={"depth_thing_weight": 5.0}), TABLE)
    out_a, st_a = a(batch)
    out_b, st_b = b(batch)
    la, _ = a.losses(out_a, batch, st_a)
    lb, _ = b.losses(out_b, batch, st_b)
    t = pixel_class_targets(batch["lidar_depth"], b.labels.to_index(batch["semantics"]), batch["intrinsics"],
                            batch["cam_to_ego"], b.grid, b.labels.num_nonfree, b.stride)
    on_thing = (t >= 0) & b.labels.index_is_thing[t.clamp_min(0)]
    assert int(on_thing.sum()) > 0   # the synthetic car is seen, so the weight has cells to act on
    want = depth_loss(out_b.depth_logits, batch["lidar_depth"], b.cfg["lifting"], b.stride,
                      torch.where(on_thing, 5.0, 1.0))
    assert torch.allclose(lb["loss_depth"], want) and not torch.allclose(la["loss_depth"], lb["loss_depth"])
    for k in la:
        if k not in ("loss_depth", "loss"):
            assert torch.allclose(la[k], lb[k]), k
    with pytest.raises(KeyError, match="lidar_depth"):
        b.losses(out_b, {k: v for k, v in batch.items() if k != "lidar_depth"}, st_b)


def test_stride_8_features(model):
    """model.neck.stride 8: a finer map (C3 + C4 + C5), the lifting and tokens follow it."""
    batch = make_batch(1)
    m = build_model(tiny_cfg(neck={"stride": 8}), TABLE)
    feats = m.image_features(batch["images"])
    assert feats.shape[-2:] == (64 // 8, 128 // 8)
    out, state = m(batch)
    losses, _ = m.losses(out, batch, state)
    losses["loss"].backward()
    assert float(m.neck.lateral[0].weight.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="model.neck.stride"):
        build_model(tiny_cfg(neck={"stride": 4}), TABLE)


def test_oracle_depth_lifts_from_the_batch_lidar_depth():
    """model.lifting.oracle_depth: the forward reads batch['lidar_depth']; the depth head and its loss are kept."""
    batch = make_batch(1)
    torch.manual_seed(0)
    a = build_model(tiny_cfg(), TABLE)
    torch.manual_seed(0)
    b = build_model(tiny_cfg(lifting={"oracle_depth": True}), TABLE)
    a.eval(), b.eval()
    with torch.no_grad():
        out_a, _ = a(batch)
        out_b, st_b = b(batch)
        moved = dict(batch, lidar_depth=batch["lidar_depth"] * 0.5)
        out_m, _ = b(moved)
    assert torch.allclose(out_a.depth_logits, out_b.depth_logits)   # the same head, only the lifting differs
    assert not torch.allclose(out_a.decoder.mask_feats, out_b.decoder.mask_feats)
    assert not torch.allclose(out_b.decoder.mask_feats, out_m.decoder.mask_feats)  # the LiDAR depth is what it lifts with
    lb, _ = b.losses(out_b, batch, st_b)
    assert torch.isfinite(lb["loss_depth"]) and float(lb["loss_depth"]) > 0
    with pytest.raises(KeyError, match="oracle_depth"):
        b({k: v for k, v in batch.items() if k != "lidar_depth"})


def test_panoptic_semantics_from_the_voxel_head():
    """model.panoptic.semantics: voxel_head: predict() writes the head's classes; it needs the head."""
    torch.manual_seed(0)
    m = build_model(tiny_cfg(loss={"voxel_semantic_weight": 2.0}, panoptic={"semantics": "voxel_head"}), TABLE)
    m.eval()
    batch = make_batch(1)
    with torch.no_grad():
        out, state = m(batch)
        pred, _ = m.predict(out, state)
    want = m.labels.to_class(out.voxel_sem_logits.argmax(1))
    assert torch.equal(pred["semantics"], want)
    thing = m.labels.index_is_thing[out.voxel_sem_logits.argmax(1)]
    assert bool((pred["instances"][~thing] == 0).all())   # ids only on the voxels the head calls things
    with pytest.raises(ValueError, match="voxel_semantic_weight"):
        build_model(tiny_cfg(panoptic={"semantics": "voxel_head"}), TABLE)
    with pytest.raises(ValueError, match="model.panoptic.semantics"):
        build_model(tiny_cfg(panoptic={"semantics": "votes"}), TABLE)
