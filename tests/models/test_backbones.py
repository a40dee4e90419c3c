import pytest
import torch

from sgetaichi.models.backbones import build_backbone, resnet50, resnet_tiny
from sgetaichi.models.backbones.vovnet import VoVNet


def test_resnet50_uses_torchvision_state_dict_names():
    sd = resnet50().state_dict()
    expected = {
        "conv1.weight": (64, 3, 7, 7), "bn1.running_mean": (64,), "layer1.0.conv1.weight": (64, 64, 1, 1),
        "layer1.0.downsample.0.weight": (256, 64, 1, 1), "layer1.0.downsample.1.running_var": (256,),
        "layer2.0.conv2.weight": (128, 128, 3, 3), "layer3.5.bn2.weight": (256,),
        "layer4.2.conv3.weight": (2048, 512, 1, 1), "layer4.2.bn3.running_var": (2048,),
    }
    for k, shape in expected.items():
        assert tuple(sd[k].shape) == shape, k
    assert not any(k.startswith("fc.") for k in sd)
    # torchvision's resnet50().state_dict() has 320 entries, fc.weight and fc.bias included
    assert len(sd) == 318


def test_resnet_load_pretrained_from_a_wrapped_file(tmp_path):
    src = resnet_tiny((8, 8, 16, 16))
    with torch.no_grad():
        src.layer4[0].conv2.weight.normal_()
    state = {"state_dict": {"module." + k: v for k, v in src.state_dict().items()}}
    state["state_dict"]["module.fc.weight"] = torch.zeros(10, 16)
    torch.save(state, tmp_path / "ckpt.pth")
    dst = resnet_tiny((8, 8, 16, 16))
    missing = dst.load_pretrained(tmp_path / "ckpt.pth")
    assert missing == []
    assert torch.equal(dst.layer4[0].conv2.weight, src.layer4[0].conv2.weight)


def test_pretrained_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        resnet_tiny().load_pretrained(tmp_path / "nope.pth")
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pth"):
        resnet_tiny().load_pretrained(bad)
    with pytest.raises(ValueError, match="backbone.type"):
        build_backbone({"type": "resnet9000"})


def test_vovnet99_names_match_the_public_checkpoints():
    net = VoVNet("V-99-eSE")
    sd = net.state_dict()
    for k in ("stem.stem_1/conv.weight", "stem.stem_3/norm.running_var", "stage2.OSA2_1.layers.0.OSA2_1_0/conv.weight",
              "stage2.OSA2_1.concat.OSA2_1_concat/conv.weight", "stage3.OSA3_3.layers.4.OSA3_3_4/norm.bias",
              "stage4.OSA4_9.ese.fc.weight", "stage5.OSA5_3.concat.OSA5_3_concat/norm.running_mean"):
        assert k in sd, k
    assert tuple(sd["stage5.OSA5_1.concat.OSA5_1_concat/conv.weight"].shape) == (1024, 768 + 5 * 224, 1, 1)
    assert net.out_channels == [512, 768, 1024] and net.strides == [8, 16, 32]


def test_vovnet_load_strips_detectron2_prefix(tmp_path):
    net = VoVNet("V-39-eSE")
    state = {"model": {"backbone.bottom_up." + k: v + 1 for k, v in net.state_dict().items()
                       if v.dtype.is_floating_point}}
    torch.save(state, tmp_path / "vov.pth")
    other = VoVNet("V-39-eSE")
    other.load_pretrained(tmp_path / "vov.pth")
    assert torch.equal(other.stem[0].weight, net.stem[0].weight + 1)


def test_tiny_resnet_shapes_and_gradients():
    net = resnet_tiny((8, 8, 16, 16))
    x = torch.rand(2, 3, 64, 96, requires_grad=True)
    c3, c4, c5 = net(x)
    assert c3.shape == (2, 8, 8, 12) and c4.shape == (2, 16, 4, 6) and c5.shape == (2, 16, 2, 3)
    assert net.out_channels == [8, 16, 16] and net.strides == [8, 16, 32]
    (c3.sum() + c4.sum() + c5.sum()).backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all()) and float(x.grad.abs().sum()) > 0


def torchvision_resnet50_names():
    """The 320 state-dict names of torchvision's ``resnet50()``, written out from its layout
    (Bottleneck blocks (3, 4, 6, 3), downsample = conv + BN on each stage's first block, fc)."""
    bn = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
    names = ["conv1.weight"] + [f"bn1.{p}" for p in bn]
    for s, n in enumerate((3, 4, 6, 3), start=1):
        for b in range(n):
            pre = f"layer{s}.{b}."
            for i in (1, 2, 3):
                names += [f"{pre}conv{i}.weight"] + [f"{pre}bn{i}.{p}" for p in bn]
            if b == 0:
                names += [f"{pre}downsample.0.weight"] + [f"{pre}downsample.1.{p}" for p in bn]
    return names + ["fc.weight", "fc.bias"]


def dd3d_vovnet99_names():
    """The VoVNet-99 names of the DD3D release (``dd3d_det_final.pth``, detectron2 layout:
    ``backbone.bottom_up.`` + name), FrozenBN buffers without batch counters."""
    norm = ("weight", "bias", "running_mean", "running_var")
    names = []
    for i in (1, 2, 3):
        names += [f"stem.stem_{i}/conv.weight"] + [f"stem.stem_{i}/norm.{p}" for p in norm]
    for s, blocks in zip((2, 3, 4, 5), (1, 3, 9, 3)):
        for b in range(1, blocks + 1):
            osa = f"OSA{s}_{b}"
            pre = f"stage{s}.{osa}."
            for i in range(5):
                names += [f"{pre}layers.{i}.{osa}_{i}/conv.weight"] + [f"{pre}layers.{i}.{osa}_{i}/norm.{p}" for p in norm]
            names += [f"{pre}concat.{osa}_concat/conv.weight"] + [f"{pre}concat.{osa}_concat/norm.{p}" for p in norm]
            names += [f"{pre}ese.fc.weight", f"{pre}ese.fc.bias"]
    return names


def _meta_state(module, names, prefix=""):
    own = module.state_dict()
    return {prefix + k: torch.empty(own[k].shape, device="meta") for k in names}


def test_torchvision_resnet50_release_layout_maps_strictly():
    from sgetaichi.models.backbones.checkpoint import match_backbone_state

    names = torchvision_resnet50_names()
    assert len(names) == 320
    with torch.device("meta"):
        net = resnet50()
    own = net.state_dict()
    state = {k: torch.empty(own[k].shape if k in own else ((1000, 2048) if k == "fc.weight" else (1000,)),
                            device="meta") for k in names}
    selected, unset = match_backbone_state(own, state, "torchvision ResNet", ignore=("fc.",))
    assert set(selected) == set(own) and unset == []
    # the same weights inside a detector checkpoint (mmdetection3d: img_backbone.*, beside a neck)
    wrapped = {"img_backbone." + k: v for k, v in state.items()}
    wrapped["img_neck.lateral_convs.0.conv.weight"] = torch.empty(256, 1024, 1, 1, device="meta")
    selected, _ = match_backbone_state(own, wrapped, "torchvision ResNet", ignore=("fc.",))
    assert set(selected) == set(own)


def test_dd3d_and_mmdet3d_vovnet99_layouts_map_strictly():
    from sgetaichi.models.backbones.checkpoint import match_backbone_state

    names = dd3d_vovnet99_names()
    with torch.device("meta"):
        net = VoVNet("V-99-eSE")
    own = net.state_dict()
    assert len(names) == 527 and set(names) <= set(own)
    assert sorted(set(own) - set(names)) == sorted(k for k in own if k.endswith("num_batches_tracked"))
    # DD3D: detectron2 model with the FPN and FCOS2D / FCOS3D heads beside the bottom-up trunk
    dd3d = _meta_state(net, names, "backbone.bottom_up.")
    dd3d["backbone.fpn_lateral4.weight"] = torch.empty(256, 768, 1, 1, device="meta")
    dd3d["fcos2d_head.cls_logits.weight"] = torch.empty(10, 256, 3, 3, device="meta")
    selected, unset = match_backbone_state(own, dd3d, "VoVNet")
    assert set(selected) == set(names) and all(k.endswith("num_batches_tracked") for k in unset) and len(unset) == 99
    # the mmdetection3d remap (fcos3d_vovnet_imgbackbone-remapped.pth and PETR-family checkpoints)
    for key in ("img_backbone.stem.stem_1/conv.weight", "img_backbone.stage2.OSA2_1.concat.OSA2_1_concat/norm.bias",
                "img_backbone.stage2.OSA2_1.ese.fc.weight", "img_backbone.stage3.OSA3_2.layers.4.OSA3_2_4/norm.weight"):
        assert key[len("img_backbone."):] in names, key
    mm = _meta_state(net, names, "img_backbone.")
    mm["pts_bbox_head.query_embedding.0.weight"] = torch.empty(256, 384, device="meta")
    selected, _ = match_backbone_state(own, mm, "VoVNet")
    assert set(selected) == set(names)


def test_backbone_mismatch_errors_list_the_keys():
    from sgetaichi.models.backbones.checkpoint import match_backbone_state

    names = dd3d_vovnet99_names()
    with torch.device("meta"):
        net = VoVNet("V-99-eSE")
    own = net.state_dict()
    state = _meta_state(net, names, "backbone.bottom_up.")
    del state["backbone.bottom_up.stage5.OSA5_3.ese.fc.bias"]
    state["backbone.bottom_up.stage6.OSA6_1.ese.fc.weight"] = torch.empty(1, device="meta")
    with pytest.raises(ValueError) as e:
        match_backbone_state(own, state, "VoVNet", "dd3d.pth")
    msg = str(e.value)
    assert "dd3d.pth" in msg and "1 missing keys ['stage5.OSA5_3.ese.fc.bias']" in msg
    assert "1 unexpected keys ['stage6.OSA6_1.ese.fc.weight']" in msg
    state = _meta_state(net, names, "backbone.bottom_up.")
    state["backbone.bottom_up.stem.stem_1/conv.weight"] = torch.empty(32, 3, 3, 3, device="meta")
    with pytest.raises(ValueError, match="shape mismatches.*stem.stem_1/conv.weight"):
        match_backbone_state(own, state, "VoVNet", "x.pth")
    with pytest.raises(ValueError, match="no VoVNet keys"):
        match_backbone_state(own, {"head.weight": torch.empty(1, device="meta")}, "VoVNet", "x.pth")


def test_model_backbone_pretrained_loads_a_local_dd3d_style_file(tmp_path):
    """``model.backbone.pretrained: PATH`` end to end on a small VoVNet file in the DD3D layout."""
    src = VoVNet("V-39-eSE")
    with torch.no_grad():
        for p in src.parameters():
            p.normal_()
    ckpt = {"model": {"backbone.bottom_up." + k: v for k, v in src.state_dict().items()
                      if not k.endswith("num_batches_tracked")}, "iteration": 1}
    ckpt["model"]["backbone.fpn_output5.weight"] = torch.zeros(4, 4, 3, 3)
    torch.save(ckpt, tmp_path / "dd3d.pth")
    dst = VoVNet("V-39-eSE")
    dst.load_pretrained(tmp_path / "dd3d.pth")
    for (k, a), b in zip(src.state_dict().items(), dst.state_dict().values()):
        assert torch.equal(a, b), k
    # through the config key: a torchvision-named file inside a detector checkpoint loads...
    tiny = resnet_tiny((8, 8, 16, 16))
    with torch.no_grad():
        tiny.conv1.weight.normal_()
    torch.save({"state_dict": {"img_backbone." + k: v for k, v in tiny.state_dict().items()}},
               tmp_path / "det.pth")
    net = build_backbone({"type": "resnet_tiny", "widths": [8, 8, 16, 16], "pretrained": str(tmp_path / "det.pth")})
    assert torch.equal(net.conv1.weight, tiny.conv1.weight)
    # ...and a file of another backbone says what it holds
    with pytest.raises(ValueError, match="no torchvision ResNet keys"):
        build_backbone({"type": "resnet_tiny", "widths": [8, 8, 16, 16], "pretrained": str(tmp_path / "dd3d.pth")})
