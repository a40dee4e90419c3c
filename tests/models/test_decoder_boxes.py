"""The box head, box targets, box-driven reference points and the LaGS criterion options."""
import math

import pytest
import torch

import engine
from sgetaichi.models import build_model
from sgetaichi.models.set_losses import assigned_slots, decoder_losses
from sgetaichi.models.outputs import DecoderOutput
from sgetaichi.models.labels import LabelSpace
from sgetaichi.models.losses import class_loss, mask_bce, sigmoid_focal_loss
from sgetaichi.models.matching import box_costs, box_targets, build_segments, class_costs
from sgetaichi.models.position_encoding import normalise_points

from synthetic import TABLE, make_batch, tiny_cfg

LABELS = LabelSpace(TABLE)
CAR, ROAD, FREE = TABLE.id_of("car"), TABLE.id_of("driveable_surface"), TABLE.free_class
GRID = engine.VoxelGrid.from_range([-8.0, -8.0, -1.0, 8.0, 8.0, 2.2], 1.0)  # 16 x 16 x 3 (z rounds up)


def _scene():
    sem = torch.full(GRID.shape, FREE)
    inst = torch.zeros(GRID.shape, dtype=torch.long)
    sem[..., 0] = ROAD
    sem[10:13, 7:9, 1:3], inst[10:13, 7:9, 1:3] = CAR, 4  # x 10..12, y 7..8, z 1..2
    return sem, inst


def test_box_targets_from_the_instance_voxels():
    sem, inst = _scene()
    valid = torch.ones_like(sem, dtype=torch.bool)
    valid[12] = False  # the camera mask trims the segment, not the box
    segs = build_segments(sem, inst, LABELS, valid)
    t, w = box_targets(segs, inst, GRID)
    j = int(torch.nonzero(segs.is_thing)[0])
    # x voxels 10..12 span [2, 5) m, y 7..8 span [-1, 1) m, z 1..2 span [0, 2) m
    assert torch.allclose(t[j, :3], torch.tensor([3.5, 0.0, 1.0]))
    assert torch.allclose(t[j, 3:6].exp(), torch.tensor([3.0, 2.0, 2.0]))
    assert t[j, 6:8].tolist() == [0.0, 1.0] and w[j].tolist() == [1.0] * 8 + [0.0, 0.0]
    stuff = int(torch.nonzero(~segs.is_thing)[0])
    assert w[stuff].sum() == 0
    # tracked last frame by slot 1 at (1.0, 1.0, 1.0) with the ego 0.5 m forward since: it moved
    # (3.5, 0) - ((1.0, 1.0) - (0.5, 0)) = (3.0, -1.0) m in the frame
    motion = torch.eye(4, dtype=torch.float64)
    motion[0, 3] = -0.5
    carried = torch.tensor([-1, 4, -1])
    prev = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    t, w = box_targets(segs, inst, GRID, carried, prev, motion)
    assert torch.allclose(t[j, 8:10], torch.tensor([3.0, -1.0])) and w[j, 8:10].tolist() == [1.0, 1.0]


def _decoder_model(**over):
    torch.manual_seed(0)
    cfg = tiny_cfg(decoder={"box_head": True}, **over)
    return build_model(cfg, TABLE)


def test_tracked_reference_moves_with_velocity_and_ego_motion():
    m = _decoder_model()
    dec = m.decoder
    boxes = torch.zeros(1, 2, 10)
    boxes[0, 0, :3] = torch.tensor([4.0, 2.0, 0.5])
    boxes[0, 0, 8:10] = torch.tensor([3.0, -1.0])  # 3 m forward, 1 m right per frame: beyond the 2 m reach
    boxes[0, 1, :3] = torch.tensor([100.0, 0.0, 0.0])  # far outside: clamped into the grid
    motion = torch.eye(4, dtype=torch.float64)[None].clone()
    c, s = math.cos(math.pi / 2), math.sin(math.pi / 2)  # the ego turned left by 90 deg and moved 1 m
    motion[0, :3, :3] = torch.tensor([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    motion[0, 0, 3] = -1.0
    ref = dec.tracked_reference(boxes, motion)
    # predicted (7, 1, 0.5) in the old frame -> rotate by -90 deg: (1, -7, 0.5) -> (0, -7, 0.5)
    want = normalise_points(torch.tensor([0.0, -7.0, 0.5], dtype=torch.float64), m.grid).float()
    assert torch.allclose(ref[0, 0], want, atol=1e-6)
    # (100, 0, 0) -> (-1, -100, 0): y clamped to the grid's edge, strictly inside (0, 1)
    assert abs(float(ref[0, 1, 1]) - 1e-4) < 1e-7 and bool((ref[0, 1] > 0).all() & (ref[0, 1] < 1).all())


def test_decoder_reference_points_follow_the_boxes():
    m = _decoder_model()
    m.eval()
    dec = m.decoder
    seen = []
    hooks = [layer.register_forward_pre_hook(lambda mod, args: seen.append(args[2].clone())) for layer in dec.layers]
    batch = make_batch(1)
    qi = dec.num_instance
    ref_in = torch.full((1, qi, 3), 0.5)
    ref_in[0, 0] = torch.tensor([0.9, 0.1, 0.3])
    tracked = torch.zeros(1, qi, dtype=torch.bool)
    tracked[0, 0] = True
    with torch.no_grad():
        # run the decoder alone on the model's image tokens and a random volume, slot 0 tracked
        vox = torch.randn(1, m.cfg["fusion"]["channels"], *m.grid.shape)
        feats = m.image_features(batch["images"])
        img = m.decoder_tokens(feats, batch["intrinsics"].float(), batch["cam_to_ego"].float(), (64, 128), 16, m.grid)
        d = dec(vox, img, dec.initial_instance_queries(1), ref_in, tracked)
    for h in hooks:
        h.remove()
    learned = torch.sigmoid(dec.ref_logits)
    assert torch.allclose(d.reference[0, 0], ref_in[0, 0])  # the tracked slot starts at its reference
    assert torch.allclose(d.reference[0, 1:], learned[1:])  # the others at the learned points
    assert torch.allclose(seen[0], d.reference)
    # layer 2 looks around layer 1's predicted centres (instance queries), semantic ones stay
    assert torch.allclose(seen[1][0, :qi], normalise_points(d.boxes[0][0, :, :3], m.grid), atol=1e-5)
    assert torch.allclose(seen[1][0, qi:], learned[qi:])
    assert len(d.boxes) == len(dec.layers) and d.boxes[-1].shape == (1, qi, 10)


def test_model_carries_boxes_into_the_next_frames_reference():
    m = _decoder_model()
    m.eval()
    with torch.no_grad():
        b0 = make_batch(1, frame=0)
        out0, st = m(b0)
        carry = torch.zeros_like(st.carry)
        carry[0, 2] = True  # slot 2 is a live track
        st = st.replace(carry=carry)
        b1 = make_batch(1, frame=1)
        b1["ego_motion"][0, 0, 3] = -2.0  # the ego drove 2 m forward
        out1, _ = m(b1, st)
    want = m.decoder.tracked_reference(out0.decoder.boxes[-1], b1["ego_motion"])
    assert torch.allclose(out1.decoder.reference[0, 2], want[0, 2])
    assert torch.allclose(out1.decoder.reference[0, 3], torch.sigmoid(m.decoder.ref_logits[3]))


def test_box_head_is_a_config_switch_and_trains():
    torch.manual_seed(0)
    plain = build_model(tiny_cfg(), TABLE)
    assert not any("box_head" in k for k in plain.state_dict())
    m = _decoder_model(loss={"class_loss": "focal", "mask_pos_weight": 8.0, "box_weight": 0.25,
                             "matcher": {"class_cost": "focal", "box": 0.25, "per_layer": True}})
    extra = set(m.state_dict()) - set(plain.state_dict())
    assert extra and all(k.startswith("decoder.box_head.") for k in extra)
    m.load_state_dict({**plain.state_dict(), **{k: m.state_dict()[k] for k in extra}}, strict=True)
    m.train()
    state = None
    for f in range(2):
        batch = make_batch(1, frame=f)
        out, state = m(batch, state)
        losses, state = m.losses(out, batch, state)
        assert "loss_box" in losses and bool(torch.isfinite(losses["loss_box"])) and float(losses["loss_box"].detach()) > 0
        m.zero_grad()
        losses["loss"].backward()
        assert [n for n, p in m.named_parameters() if p.grad is None] == []
        assert float(m.decoder.box_head[-1].weight.grad.abs().sum()) > 0
        state = m.detach_state(state)
    # the car's slot carries its GT box centre to the next frame (for the velocity target)
    assert int((state.slot_gt == 1).sum()) == 1
    slot = int(torch.nonzero(state.slot_gt[0] == 1)[0])
    segs = build_segments(batch["semantics"][0], batch["instances"][0], LABELS)
    t, _ = box_targets(segs, batch["instances"][0], m.grid)
    assert torch.allclose(state.gt_centres[0, slot], t[int(torch.nonzero(segs.is_thing)[0]), :3])
    assert float(state.gt_centres[0].abs().sum(-1).gt(0).sum()) == 1


def test_sigmoid_focal_loss_by_hand():
    lg, t = torch.tensor([2.0, -1.0]), torch.tensor([1.0, 0.0])
    p = torch.sigmoid(lg)
    want = torch.stack([0.25 * (1 - p[0]) ** 2 * -torch.log(p[0]), 0.75 * p[1] ** 2 * -torch.log(1 - p[1])])
    assert torch.allclose(sigmoid_focal_loss(lg, t), want)
    # class_loss "focal": one-hot over the C classes, no-object = all zeros, no-object logit unused
    c = 3
    logits = torch.tensor([[[2.0, -1.0, 0.5, 9.0], [-3.0, -2.0, -1.0, -9.0]]])
    target = torch.tensor([[1, c]])
    got = class_loss(logits, target, 2.0, {"class_loss": "focal", "focal_alpha": 0.25, "focal_gamma": 2.0})
    want = (sigmoid_focal_loss(logits[0, 0, :3], torch.tensor([0.0, 1.0, 0.0])).sum()
            + sigmoid_focal_loss(logits[0, 1, :3], torch.zeros(3)).sum()) / 2.0
    assert torch.allclose(got, want)
    with pytest.raises(ValueError, match="class_loss"):
        class_loss(logits, target, 1.0, {"class_loss": "hinge"})


def test_mask_bce_positive_weight_and_costs():
    lg, t = torch.tensor([[0.0, 0.0, 0.0, 0.0]]), torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    assert torch.allclose(mask_bce(lg, t, 8.0), torch.tensor(math.log(2) * (8 + 3) / 4))
    assert torch.allclose(mask_bce(lg, t), torch.tensor(math.log(2)))
    # focal class cost: a query sure of the class costs less than an unsure one
    logits = torch.tensor([[5.0, -5.0, 0.0], [0.0, 0.0, 0.0]])
    cost = class_costs(logits, torch.tensor([0]), "focal")
    assert float(cost[0, 0]) < 0 < float(cost[1, 0]) + 1
    pred = torch.tensor([[0.0] * 10, [1.0] * 10])
    tgt, w = torch.zeros(1, 10), torch.ones(1, 10)
    w[0, 8:] = 0
    assert box_costs(pred, tgt, w).flatten().tolist() == [0.0, 8.0]


def _criterion_case():
    """Two instance queries and one semantic query; one car and the road; layer 0 and 1 disagree."""
    sem, inst = _scene()
    segs = build_segments(sem, inst, LABELS)
    pts = torch.arange(sem.numel())[None]
    seg_pts = [segs.masks[:, pts[0]]]
    car_t = seg_pts[0][0]
    c = LABELS.num_nonfree + 1
    d = sem.numel()
    feats = torch.eye(d).reshape(1, d, *sem.shape)
    good = torch.where(car_t, 6.0, -6.0)
    road = torch.where(seg_pts[0][1], 6.0, -6.0)
    emb0 = torch.stack([good, -good, road])[None]  # layer 0: query 0 fits the car
    emb1 = torch.stack([-good, good, road])[None]  # layer 1: query 1 does
    cls = torch.zeros(1, 3, c)
    outputs = DecoderOutput([cls, cls.clone()], [emb0, emb1], feats)
    return outputs, [segs], pts, seg_pts


LC = {"class_weight": 2.0, "mask_weight": 5.0, "dice_weight": 5.0, "no_object_weight": 0.1,
      "semantic": {"class_weight": None, "mask_weight": None, "dice_weight": None},
      "matcher": {"class": 2.0, "mask": 5.0, "dice": 5.0, "per_layer": False}}


def test_per_layer_matching_uses_each_layers_predictions():
    outputs, segs, pts, seg_pts = _criterion_case()
    slot_gt = torch.full((1, 2), -1)
    last, a_last = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2, LC)
    per, a_per = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2,
                                {**LC, "matcher": {**LC["matcher"], "per_layer": True}})
    assert a_last[0].tolist() == a_per[0].tolist() == [1, 2]  # the returned assignment is the last layer's
    # with one assignment, layer 0 is supervised to put the car on query 1 (which it does not):
    # a high mask loss; matched per layer, query 0 takes the car there and the loss is low
    assert float(per["loss_mask"]) < 0.2 * float(last["loss_mask"])
    gt, centres = assigned_slots(a_last, segs, slot_gt, [torch.arange(6.0).reshape(2, 3)])
    assert gt.tolist() == [[-1, 4]] and centres[0, 1].tolist() == [0.0, 1.0, 2.0]


def test_semantic_stream_weights_split_the_mask_losses():
    outputs, segs, pts, seg_pts = _criterion_case()
    slot_gt = torch.full((1, 2), -1)
    both = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2, LC)[0]
    only_inst = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2,
                               {**LC, "semantic": {"class_weight": None, "mask_weight": 0.0, "dice_weight": 0.0}})[0]
    only_sem = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2,
                              {**LC, "mask_weight": 0.0, "dice_weight": 0.0,
                               "semantic": {"class_weight": None, "mask_weight": 5.0, "dice_weight": 5.0}})[0]
    for k in ("loss_mask", "loss_dice"):
        assert torch.allclose(both[k], only_inst[k] + only_sem[k])
        assert float(only_inst[k]) > 0 and float(only_sem[k]) > 0
    # the positive weight scales the instance BCE only
    pw = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2,
                        {**LC, "mask_pos_weight": 8.0, "semantic": {"mask_weight": 0.0, "dice_weight": 0.0}})[0]
    assert float(pw["loss_mask"]) > float(only_inst["loss_mask"])
    # a different semantic class weight reweighs only the semantic queries' class terms
    cw = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2,
                        {**LC, "semantic": {"class_weight": 2.0}})[0]
    assert torch.allclose(cw["loss_cls"], both["loss_cls"])
    cw0 = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2, {**LC, "semantic": {"class_weight": 0.0}})[0]
    assert float(cw0["loss_cls"]) < float(both["loss_cls"])


def test_decoder_thing_weight_scales_the_matched_things_terms():
    """decoder_thing_weight w: the matched car (a thing, on an instance query) counts w times in the
    class, mask and Dice terms; the road (stuff, on the semantic query) and no-object queries once."""
    outputs, segs, pts, seg_pts = _criterion_case()
    slot_gt = torch.full((1, 2), -1)
    base = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2, LC)[0]
    one = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2, {**LC, "decoder_thing_weight": 1.0})[0]
    w3 = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2, {**LC, "decoder_thing_weight": 3.0})[0]
    assert all(torch.equal(base[k], one[k]) for k in base)
    no_sem = {**LC, "semantic": {"class_weight": None, "mask_weight": 0.0, "dice_weight": 0.0}}
    no_inst = {**LC, "mask_weight": 0.0, "dice_weight": 0.0,
               "semantic": {"class_weight": None, "mask_weight": 5.0, "dice_weight": 5.0}}
    for lc, factor in ((no_sem, 3.0), (no_inst, 1.0)):
        a = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2, lc)[0]
        b = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2, {**lc, "decoder_thing_weight": 3.0})[0]
        for k in ("loss_mask", "loss_dice"):
            assert float(a[k]) > 0 and torch.allclose(b[k], factor * a[k]), (k, factor)
    # equal logits: every query's NLL is the same, so the class term goes as the summed weights
    # (no object 0.1, car 3, road 1) over the unweighted normaliser (0.1 + 1 + 1)
    assert float(w3["loss_cls"]) == pytest.approx(float(base["loss_cls"]) * (0.1 + 3 + 1) / 2.1, rel=1e-6)
    focal = {**LC, "class_loss": "focal"}
    f1 = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2, focal)[0]
    f3 = decoder_losses(outputs, segs, pts, seg_pts, slot_gt, 2, {**focal, "decoder_thing_weight": 3.0})[0]
    assert float(f3["loss_cls"]) > float(f1["loss_cls"])


def _layer_inputs(d=16, qi=3, qs=2, grid=GRID, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(1, qi + qs, d, generator=g)
    pos = torch.randn(1, qi + qs, d, generator=g)
    ref = torch.rand(1, qi + qs, 3, generator=g)
    vox = torch.randn(1, d, *grid.shape, generator=g)

    class Img:
        tokens = torch.randn(1, 5, d, generator=g)
        pos = torch.randn(1, 5, d, generator=g)
    kp = (torch.randn(1, 4, d, generator=g), torch.randn(1, 4, d, generator=g))
    return q, pos, ref, vox, Img(), kp


def test_separate_streams_exchange_only_through_the_stream_cross_attention():
    from sgetaichi.models.mask_decoder import DecoderLayer

    cfg = {"dim": 16, "heads": 2, "deform_points": 2, "deform_radius_m": 2.0, "ffn_ratio": 1.0}
    torch.manual_seed(0)
    joint = DecoderLayer(cfg, GRID, 3)
    sep = DecoderLayer({**cfg, "streams": "separate"}, GRID, 3)
    assert not hasattr(joint, "x_attn") and not hasattr(joint, "kp_attn")
    q, pos, ref, vox, img, _ = _layer_inputs()
    q2 = q.clone()
    q2[:, 3:] += torch.randn(1, 2, 16, generator=torch.Generator().manual_seed(5))  # other semantic queries
    with torch.no_grad():
        assert not torch.allclose(joint(q, pos, ref, vox, img)[:, :3], joint(q2, pos, ref, vox, img)[:, :3])
        assert not torch.allclose(sep(q, pos, ref, vox, img)[:, :3], sep(q2, pos, ref, vox, img)[:, :3])
        sep.x_attn.o.weight.zero_()
        sep.x_attn.o.bias.zero_()  # the stream cross-attention silenced: the streams no longer meet
        torch.testing.assert_close(sep(q, pos, ref, vox, img)[:, :3], sep(q2, pos, ref, vox, img)[:, :3])
    with pytest.raises(ValueError, match="streams"):
        DecoderLayer({**cfg, "streams": "mixed"}, GRID, 3)


def test_keypoint_attention_reads_the_keypoints():
    from sgetaichi.models.mask_decoder import DecoderLayer

    cfg = {"dim": 16, "heads": 2, "deform_points": 2, "deform_radius_m": 2.0, "ffn_ratio": 1.0,
           "keypoint_attention": True}
    torch.manual_seed(0)
    layer = DecoderLayer(cfg, GRID, 3)
    q, pos, ref, vox, img, kp = _layer_inputs()
    moved = (kp[0] + torch.randn(kp[0].shape, generator=torch.Generator().manual_seed(5)), kp[1])
    with torch.no_grad():
        assert not torch.allclose(layer(q, pos, ref, vox, img, kp), layer(q, pos, ref, vox, img, moved))
    with pytest.raises(ValueError, match="keypoints"):
        layer(q, pos, ref, vox, img)


def test_lags_decoder_layer_options_train_in_the_model():
    torch.manual_seed(0)
    plain = build_model(tiny_cfg(), TABLE)
    m = build_model(tiny_cfg(decoder={"box_head": True, "streams": "separate", "keypoint_attention": True,
                                      "class_prior": 0.01}, loss={"class_loss": "focal"}), TABLE)
    extra = set(m.state_dict()) - set(plain.state_dict())
    assert set(plain.state_dict()) <= set(m.state_dict())
    assert {k.split(".")[1] for k in extra} == {"box_head", "keypoint_proj", "layers"}
    assert {k.split(".")[3] for k in extra if k.startswith("decoder.layers.")} == {"n_x", "x_attn", "n_kp", "kp_attn"}
    assert torch.allclose(m.decoder.class_head.bias[:-1].sigmoid(), torch.tensor(0.01))
    m.train()
    batch = make_batch(1)
    out, state = m(batch)
    losses, state = m.losses(out, batch, state)
    losses["loss"].backward()
    assert [n for n, p in m.named_parameters() if p.grad is None] == []
    assert float(m.decoder.keypoint_proj.weight.grad.abs().sum()) > 0
    assert float(m.decoder.layers[0].x_attn.q.weight.grad.abs().sum()) > 0
