"""load_weights' drop_unused (eval.drop_unused_weights): a checkpoint's weights for a module the
config does not build are ignored only when asked, and a weight the model lacks stays an error."""
import pytest
import torch
from torch import nn

from sgetaichi.training.checkpoint import CheckpointError
from sgetaichi.training.weights import load_weights, unused_weights


class _Net(nn.Module):
    def __init__(self, extra: bool):
        super().__init__()
        self.body = nn.Linear(3, 2)
        self.extra = nn.Linear(2, 2) if extra else None


def test_unused_weights_load_only_when_dropped():
    full = _Net(extra=True)
    ckpt = {"model": full.state_dict()}
    small = _Net(extra=False)
    with pytest.raises(CheckpointError, match=r"does not fit the model.*unexpected \['extra"):
        load_weights(small, ckpt, "c.pth")
    assert unused_weights(small, ckpt, "c.pth") == ["extra.bias", "extra.weight"]
    assert load_weights(small, ckpt, "c.pth", drop_unused=True) == "model"
    assert torch.equal(small.body.weight, full.body.weight)
    assert unused_weights(full, ckpt, "c.pth") == []


def test_missing_weights_stay_an_error_when_dropping():
    ckpt = {"model": _Net(extra=False).state_dict()}
    with pytest.raises(CheckpointError, match=r"missing \['extra"):
        load_weights(_Net(extra=True), ckpt, "c.pth", drop_unused=True)


def test_the_ema_weights_are_the_ones_checked():
    ema = _Net(extra=True).state_dict()
    ckpt = {"model": _Net(extra=False).state_dict(), "ema": {"module": ema}}
    assert unused_weights(_Net(extra=False), ckpt, "c.pth") == ["extra.bias", "extra.weight"]
    assert unused_weights(_Net(extra=False), ckpt, "c.pth", use_ema=False) == []
