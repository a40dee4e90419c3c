"""The model's named parts on their own: the encoder registry and the seeded draws."""
import pytest
import torch

from sgetaichi.models import build_model
from sgetaichi.models.encoders import ENCODERS, REGISTRY, build_encoder

from synthetic import TABLE, tiny_cfg


def test_the_registry_names_its_choices_for_an_unknown_type():
    assert ENCODERS == ("per_frame", "streaming") == tuple(REGISTRY)
    with pytest.raises(ValueError, match=r"model.encoder.type must be one of \('per_frame', 'streaming'\), got 'lags'"):
        build_encoder({"type": "lags"}, 8, 8, 4, 8, None)
    with pytest.raises(ValueError, match="model.encoder.type must be one of"):
        build_model(tiny_cfg(encoder={"type": "lags"}), TABLE)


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
