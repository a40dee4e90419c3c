"""The model's named parts on their own: the encoder registry, the seeded draws, the config rules,
the one carry rule of the criterion and the post-processor."""
import pytest
import torch

from sgetaichi.models import build_model
from sgetaichi.models.encoders import ENCODERS, REGISTRY, build_encoder
from sgetaichi.models.model_state import ModelState
from sgetaichi.models.tracker import init_tracks

from synthetic import TABLE, make_batch, tiny_cfg


def test_the_registry_names_its_choices_for_an_unknown_type():
    assert ENCODERS == ("per_frame", "streaming") == tuple(REGISTRY)
    with pytest.raises(ValueError, match=r"model.encoder.type must be one of \('per_frame', 'streaming'\), got 'lags'"):
        build_encoder({"type": "lags"}, 8, 8, 4, 8, None)
    with pytest.raises(ValueError, match="model.encoder.type must be one of"):
        build_model(tiny_cfg(encoder={"type": "lags"}), TABLE)


def test_the_old_module_paths_are_shims_of_the_package():
    from sgetaichi.models import encoders, gaussian_encoder, streaming_encoder

    assert gaussian_encoder.build_encoder is encoders.build_encoder and gaussian_encoder.FrameInputs is encoders.FrameInputs
    assert streaming_encoder.StreamState is encoders.StreamState
    assert streaming_encoder.StreamingGaussianEncoder is encoders.StreamingGaussianEncoder


def test_the_encoder_draws_are_the_seed_formula():
    """Training: seed * 1_000_003 + call count (sgetaichi.seeding), the count advancing; evaluation: eval_seed."""
    enc = build_model(tiny_cfg(encoder={"seed": 7, "eval_seed": 99}), TABLE).encoder.train()
    for call in range(3):
        want = torch.rand(50, generator=torch.Generator().manual_seed(7 * 1_000_003 + call))
        assert torch.equal(torch.rand(50, generator=enc._generator("cpu")), want)
    assert int(enc.calls) == 3
    enc.eval()
    assert torch.equal(torch.rand(50, generator=enc._generator("cpu")),
                       torch.rand(50, generator=torch.Generator().manual_seed(99)))
    assert int(enc.calls) == 3


def _merged(**over):
    from sgetaichi.models import DEFAULTS, merge

    return merge(DEFAULTS, tiny_cfg(**over))


STREAMING = {"type": "streaming", "streaming": {"num_new": 16}}


@pytest.mark.parametrize("over, match", [
    ({"neck": {"stride": 4}}, r"model.neck.stride must be 8 or 16"),
    ({"encoder": {"point_transformer": {"dim": 8}}}, r"model.encoder.point_transformer.dim must equal"),
    ({"encoder": {"fine": {"source_level": 3}}}, r"model.encoder.fine.source_level must be null .* 0..2"),
    ({"encoder": {**STREAMING, "fine": {"source_level": 1}}}, r"source_level = 1 is a pyramid level at stride 2"),
    ({"encoder": {"decode_streams": ["coarse"]}}, r"model.encoder.decode_streams must be \[coarse, fine\]"),
    ({"encoder": {**STREAMING, "streaming": {"num_new": 0}}}, r"model.encoder.streaming.num_new \(M = 0\)"),
    ({"encoder": {**STREAMING, "streaming": {"num_new": 16, "emc": "film"}}}, r"model.encoder.streaming.emc"),
    ({"encoder": {**STREAMING, "streaming": {"num_new": 16, "region_margin": [-1.0, 1.0]}}},
     r"model.encoder.streaming.region_margin"),
    ({"encoder": {**STREAMING, "streaming": {"num_new": 16, "region": [0, 0, 0, 1, 1]}}},
     r"model.encoder.streaming.region must be"),
    ({"loss": {"region": "seen"}}, r"model.loss.region must be one of"),
    ({"loss": {"region": "observed", "use_camera_mask": False}}, r"model.loss.region = observed"),
    ({"panoptic": {"semantics": "votes"}}, r"model.panoptic.semantics must be one of"),
    ({"panoptic": {"semantics": "voxel_head"}}, r"model.panoptic.semantics = voxel_head"),
    ({"freeze_image": True}, r"model.freeze_image needs"),
])
def test_each_config_rule_names_its_key(over, match):
    from sgetaichi.models.config_rules import check_model_config

    top = {k: over.pop(k) for k in list(over) if not isinstance(over[k], dict)}
    cfg = {**_merged(**over), **top}
    with pytest.raises(ValueError, match=match):
        check_model_config(cfg)


def test_the_streaming_rules_apply_to_the_streaming_encoder_only():
    """A per-frame config's streaming block is not read, so it is not checked (as before)."""
    from sgetaichi.models.config_rules import check_model_config

    check_model_config(_merged())
    check_model_config(_merged(encoder={"streaming": {"num_new": 0, "emc": "film"}}))
    check_model_config(_merged(encoder={"fine": {"source_level": 1}}))   # a strided source serves per_frame


def test_the_loss_point_draws_are_the_seed_formula(monkeypatch):
    """Each losses() call samples its points from seed * 1_000_003 + the call count (sgetaichi.seeding)."""
    from sgetaichi.models import criterion

    seeds, real = [], criterion.sample_points
    monkeypatch.setattr(criterion, "sample_points", lambda *a, **k: (seeds.append(a[4].initial_seed()), real(*a, **k))[1])
    torch.manual_seed(0)
    model = build_model(tiny_cfg(loss={"seed": 5}), TABLE).train()
    batch = make_batch(2)
    for _ in range(2):
        out, state = model(batch)
        model.losses(out, batch, state)
    assert seeds == [5 * 1_000_003 + 0] * 2 + [5 * 1_000_003 + 1] * 2   # one generator per call, both samples
    assert int(model.loss_calls) == 2


def test_carry_over_is_one_rule_a_slot_carries_when_it_holds_an_object():
    state = ModelState.fresh(1, 3, 4, "cpu")
    q = torch.randn(1, 3, 4)
    matched = state.carry_over(q, slot_gt=torch.tensor([[-1, 3, -1]]))
    assert matched.carry.tolist() == [[False, True, False]] and torch.equal(matched.queries, q)
    assert matched.gt_centres is None                     # kept from the last frame where none are given
    tracks = init_tracks(1, 3)
    tracks = type(tracks)(torch.tensor([[0, 2, 0]]), tracks.missed, tracks.next_id)
    tracked = state.carry_over(q, tracks=tracks)
    assert tracked.carry.tolist() == [[False, True, False]] and tracked.tracks is tracks
    for bad in ({}, {"slot_gt": matched.slot_gt, "tracks": tracks}):
        with pytest.raises(ValueError, match="either slot_gt .* or tracks"):
            state.carry_over(q, **bad)
    boxes = torch.zeros(1, 3, 10, requires_grad=True)
    after = state.after_forward(None, boxes)
    assert not after.boxes.requires_grad and after.after_forward(None).boxes is after.boxes   # None: unchanged


def test_training_and_inference_both_carry_through_the_one_rule(monkeypatch):
    """model.losses (the criterion: matched slots) and model.predict (the post-processor: tracked slots)
    both advance the state through ModelState.carry_over, with this frame's instance queries."""
    calls, real = [], ModelState.carry_over
    monkeypatch.setattr(ModelState, "carry_over", lambda self, q, **kw: (calls.append(sorted(kw)), real(self, q, **kw))[1])
    torch.manual_seed(0)
    model = build_model(tiny_cfg(), TABLE).train()
    batch = make_batch(1)
    out, state = model(batch)
    _, trained = model.losses(out, batch, state)
    assert torch.equal(trained.carry, trained.slot_gt >= 0) and int(trained.carry.sum()) == 1   # the car
    assert trained.queries is out.decoder.query_out
    model.eval()
    with torch.no_grad():
        out, state = model(batch)
        _, inferred = model.predict(out, state)
    assert torch.equal(inferred.carry, inferred.tracks.track_ids > 0) and inferred.queries is out.decoder.query_out
    assert calls == [["gt_centres", "slot_gt"], ["tracks"]]
