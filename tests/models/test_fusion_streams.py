"""model.fusion.volume and model.encoder.decode_streams: what the decoder and the splat read.

Each test replaces one intermediate tensor through a forward hook (the UNet volume out
of the pyramid, the coarse queries out of the point transformer) and looks at what
changes downstream: the fused volume the decoder and the voxel head read, or the
splatted Gaussians. Each switch is checked both ways, so that the test can fail.
"""
import pytest
import torch

from sgetaichi.models import build_model

from synthetic import TABLE, make_batch, tiny_cfg


def build(enc_type="per_frame", volume=True, streams=("coarse", "fine"), **over):
    enc = {"type": enc_type, "decode_streams": list(streams),
           # the fine queries from pyramid level 0: the UNet volume then reaches the decoder only through
           # the fusion (with the default null source the encoder samples its fine queries from it)
           "fine": {"num_queries": 64, "source_level": 0}, **over.pop("encoder", {})}
    if enc_type == "streaming":
        enc["streaming"] = {"num_new": 16}
    cfg = tiny_cfg(encoder=enc, fusion={"volume": volume}, loss={"voxel_semantic_weight": 1.0}, **over)
    torch.manual_seed(0)
    return build_model(cfg, TABLE)


def capture(model, batch, module, replace=None):
    """Run the model (eval, no grad) and return {"vox": fused volume, "sem": voxel head, "embed": splat}.

    ``replace(output) -> output`` rewrites ``module``'s output on the way.
    """
    seen = {}
    hooks = [model.fusion.register_forward_hook(lambda m, args, out: seen.update(vox=out, embed=args[1],
                                                                                  occ=args[2]))]
    if replace is not None:
        hooks.append(module.register_forward_hook(lambda m, args, out: replace(out)))
    try:
        with torch.no_grad():
            outputs, _ = model(batch)
    finally:
        for h in hooks:
            h.remove()
    seen["sem"] = outputs.voxel_sem_logits
    seen["outputs"] = outputs
    return seen


def noisy_unet_volume(out):
    levels, full = out
    return levels, full + torch.randn_like(full)


@pytest.mark.parametrize("enc_type", ["per_frame", "streaming"])
def test_without_the_volume_the_decoder_inputs_do_not_depend_on_the_unet_volume(enc_type):
    batch = make_batch(1)
    for volume in (False, True):
        model = build(enc_type, volume).eval()
        base = capture(model, batch, None)
        moved = capture(model, batch, model.pyramid, noisy_unet_volume)
        same = torch.equal(base["vox"], moved["vox"]) and torch.equal(base["sem"], moved["sem"])
        assert same == (not volume), f"volume={volume}"
        # the splatted Gaussians do not read the UNet volume either way (fine queries from level 0)
        assert torch.equal(base["embed"], moved["embed"])


def test_gradient_of_the_fused_volume_wrt_the_unet_volume():
    batch = make_batch(1)
    for volume in (False, True):
        model = build(volume=volume).train()
        leaf = {}

        def swap(m, args, out):
            levels, full = out
            leaf["full"] = full.detach().requires_grad_(True)
            return levels, leaf["full"]

        vox = {}
        h1 = model.pyramid.register_forward_hook(swap)
        h2 = model.fusion.register_forward_hook(lambda m, a, out: vox.update(v=out))
        try:
            model(batch)
        finally:
            h1.remove()
            h2.remove()
        g, = torch.autograd.grad(vox["v"].square().sum(), leaf["full"], allow_unused=True)
        if volume:
            assert g is not None and float(g.abs().sum()) > 0
        else:
            assert g is None or float(g.abs().sum()) == 0.0


def test_fusion_channels_follow_the_switch():
    with_vol, without = build(volume=True), build(volume=False)
    e, c = 8, 16      # tiny_cfg: splat.embed_dim, pyramid.out_channels
    assert with_vol.fusion.proj[0].in_channels == c + e + 1 and without.fusion.proj[0].in_channels == e + 1
    assert without.voxel_sem_head.in_channels == without.fusion.proj[0].out_channels
    # the default is today's fusion
    from sgetaichi.models import DEFAULTS
    assert DEFAULTS["fusion"]["volume"] is True and build_model(tiny_cfg(), TABLE).fusion.reads_volume


def noisy_coarse_queries(out):
    coarse, fine = out
    return coarse + 10 * torch.randn_like(coarse), fine


@pytest.mark.parametrize("enc_type", ["per_frame", "streaming"])
def test_fine_only_splat_does_not_depend_on_the_coarse_queries(enc_type):
    batch = make_batch(1)
    for streams in (("fine",), ("coarse", "fine")):
        model = build(enc_type, streams=streams).eval()
        base = capture(model, batch, None)
        moved = capture(model, batch, model.encoder.transformer, noisy_coarse_queries)
        same = torch.equal(base["embed"], moved["embed"]) and torch.equal(base["occ"], moved["occ"])
        assert same == (streams == ("fine",)), streams
        kf, kc = 64, 8    # tiny_cfg
        assert base["outputs"].gaussians.means.shape[1] == (kf if streams == ("fine",) else kc + kf)
        assert base["outputs"].query_feats.shape[1] == base["outputs"].gaussians.means.shape[1]
        assert (model.encoder.coarse_head is None) == (streams == ("fine",))


def test_fine_only_trains_and_feeds_the_keypoints_the_coarse_query_positions():
    model = build("streaming", streams=["fine"], decoder={"keypoint_attention": True}).train()
    batch = make_batch(1)
    kp = {}
    h = model.decoder.register_forward_pre_hook(lambda m, args: kp.update(k=args[5]))
    try:
        out, state = model(batch)
    finally:
        h.remove()
    feats, pts = kp["k"]
    assert feats.shape[:2] == pts.shape[:2] == (1, 8) and pts.shape[-1] == 3
    lo, hi = torch.tensor(model.grid.origin), torch.tensor(model.grid.upper)
    assert bool(((pts >= lo) & (pts <= hi)).all())
    losses, _ = model.losses(out, batch, state)
    losses["loss"].backward()
    assert not any(n.startswith("encoder.coarse_head") for n, _ in model.named_parameters())
    assert model.encoder.coarse.mlp[0].weight.grad is not None     # the coarse queries still train


def test_decode_streams_must_hold_the_fine_stream():
    with pytest.raises(ValueError, match=r"model.encoder.decode_streams must be \[coarse, fine\] or \[fine\]"):
        build(streams=["coarse"])
