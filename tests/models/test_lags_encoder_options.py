"""LaGS' encoder options: fine queries from pyramid level L0 (``model.encoder.fine.source_level``) and the
Gaussians decoded from the second-to-last point-transformer layer (``point_transformer.decode_layer``),
for the per-frame and the streaming encoder."""
import pytest
import torch

from sgetaichi.models import build_model

from synthetic import TABLE, make_batch, tiny_cfg

ENCODERS = {"per_frame": {}, "streaming": {"type": "streaming", "streaming": {"num_new": 16}}}


def build(kind="per_frame", source_level=None, layers=3, decode_layer=-1, seed=0):
    enc = {**ENCODERS[kind], "fine": {"num_queries": 64, "source_level": source_level},
           "point_transformer": {"layers": layers, "dim": 16, "heads": 2, "window": 32, "deform_points": 2,
                                 "ffn_ratio": 1.0, "decode_layer": decode_layer}}
    torch.manual_seed(seed)
    return build_model(tiny_cfg(encoder=enc), TABLE)


def gaussians(model, frames=1):
    """The last frame's Gaussians (every field, flattened) after ``frames`` frames with the state carried."""
    state = None
    with torch.no_grad():
        for i in range(frames):
            out, state = model(make_batch(frame=i), state)
    g = out.gaussians
    return torch.cat([getattr(g, f).flatten() for f in
                      ("means", "scales", "rotations", "opacities", "class_logits", "embeddings")])


def perturb_layer(model, index):
    with torch.no_grad():
        for p in model.encoder.transformer.layers[index].parameters():
            p.add_(torch.randn_like(p))


@pytest.mark.parametrize("kind", sorted(ENCODERS))
def test_decode_layer_minus_two_reads_the_second_to_last_layer(kind):
    frames = 2 if kind == "streaming" else 1     # SGE: the second frame carries the state
    model = build(kind, decode_layer=-2).eval()
    before = gaussians(model, frames)
    perturb_layer(model, -1)
    torch.testing.assert_close(gaussians(model, frames), before, rtol=0, atol=0)   # the last layer plays no part
    perturb_layer(model, -2)
    assert not torch.allclose(gaussians(model, frames), before)                     # the second to last does
    # the same numbers as a 2-layer transformer with those weights, decoding its last layer
    two = build(kind, layers=2, decode_layer=-1)
    missing, unexpected = two.load_state_dict(model.state_dict(), strict=False)
    assert missing == [] and sorted({k.split(".")[3] for k in unexpected}) == ["2"]
    torch.testing.assert_close(gaussians(two.eval(), frames), gaussians(model, frames), rtol=0, atol=0)
    # the unused layer is frozen: no optimiser group, DDP hook or gradient check meets it
    assert not any(p.requires_grad for p in model.encoder.transformer.layers[-1].parameters())
    assert all(p.requires_grad for p in model.encoder.transformer.layers[-2].parameters())


def test_decode_layer_minus_one_is_the_earlier_transformer():
    model = build(decode_layer=-1).eval()
    before = gaussians(model)
    perturb_layer(model, -1)
    assert not torch.allclose(gaussians(model), before)
    assert all(p.requires_grad for p in model.parameters())


@pytest.mark.parametrize("kind", sorted(ENCODERS))
def test_the_lags_options_train_end_to_end(kind):
    model = build(kind, source_level=0, decode_layer=-2).train()
    state = None
    for i in range(2):
        batch = make_batch(frame=i)
        out, state = model(batch, state)
        losses, state = model.losses(out, batch, state)
        model.zero_grad()
        losses["loss"].backward()
        state = model.detach_state(state)
    assert all(bool(torch.isfinite(v)) for v in losses.values())
    unused = [k for k, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert unused == []
    g = model.encoder.fine.mlp[0].weight.grad
    assert g.shape[1] == 8 and float(g.abs().sum()) > 0        # the fine MLP reads L0's 8 channels


def _capture(model, kind):
    """Hooks that record the pyramid's (levels, full) and the features the fine queries start from."""
    got = {}
    model.pyramid.register_forward_hook(lambda m, a, out: got.update(levels=out[0], full=out[1]))
    if kind == "per_frame":   # QueryStream(volume, generator): the volume it samples
        model.encoder.fine.register_forward_pre_hook(lambda m, a: got.update(source=a[0]))
    else:                     # SGE gathers the fresh slots' features itself, then the fine MLP
        model.encoder.fine.mlp.register_forward_pre_hook(lambda m, a: got.update(gathered=a[0]))
    return got


def _rows_of(gathered, volume):
    """Whether every row of ``gathered`` (n, C) is the feature vector of some voxel of ``volume`` (1, C, X, Y, Z)."""
    voxels = volume[0].flatten(1).T                    # (X*Y*Z, C)
    if gathered.shape[1] != voxels.shape[1]:
        return False
    return bool((torch.cdist(gathered, voxels, compute_mode="donot_use_mm_for_euclid_dist").min(dim=1).values < 1e-6).all())


@pytest.mark.parametrize("kind", sorted(ENCODERS))
@pytest.mark.parametrize("level", [None, 0])
def test_source_level_picks_the_volume_the_fine_queries_come_from(kind, level):
    model = build(kind, source_level=level).eval()
    got = _capture(model, kind)
    with torch.no_grad():
        model(make_batch())
    want = got["full"] if level is None else got["levels"][level]
    other = got["levels"][0] if level is None else got["full"]
    if kind == "per_frame":
        assert got["source"] is want
    else:
        assert _rows_of(got["gathered"], want) and not _rows_of(got["gathered"], other)


def test_a_strided_level_serves_the_per_frame_encoder_only():
    model = build(source_level=1).eval()              # L1: stride 2, an 8 x 8 x 2 volume
    got = _capture(model, "per_frame")
    with torch.no_grad():
        out, _ = model(make_batch())
    assert got["source"] is got["levels"][1] and tuple(got["source"].shape[-3:]) == (8, 8, 2)
    assert bool(torch.isfinite(out.gaussians.means).all())
    with pytest.raises(ValueError, match=r"model.encoder.fine.source_level = 1 is a pyramid level at stride 2"):
        build("streaming", source_level=1)


@pytest.mark.parametrize("over, match", [
    ({"source_level": 3}, r"model.encoder.fine.source_level must be null .* or a pyramid level 0..2"),
    ({"decode_layer": -4}, r"model.encoder.point_transformer.decode_layer must index one of the 3 layers"),
    ({"decode_layer": 3}, r"model.encoder.point_transformer.decode_layer must index one of the 3 layers"),
])
def test_bad_values_name_the_key(over, match):
    with pytest.raises(ValueError, match=match):
        build(**over)
