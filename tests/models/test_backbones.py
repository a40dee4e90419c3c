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
    assert net.out_channels == [768, 1024]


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
    c4, c5 = net(x)
    assert c4.shape == (2, 16, 4, 6) and c5.shape == (2, 16, 2, 3)
    (c4.sum() + c5.sum()).backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all()) and float(x.grad.abs().sum()) > 0
