"""engine.Cameras: what it accepts and the errors that name the bad argument."""
import numpy as np
import pytest
import torch

from engine import Cameras

F64 = torch.float64


def _k(n=2):
    return torch.tensor([[40.0, 0, 16.0], [0, 42.0, 12.0], [0, 0, 1]], dtype=F64).repeat(n, 1, 1)


def _w2c(n=2):
    return torch.eye(4, dtype=F64).repeat(n, 1, 1)


@pytest.mark.parametrize("width, height, exc, name", [
    (2.5, 24, TypeError, "width"),
    ("320", 24, TypeError, "width"),
    (32.0, 24, TypeError, "width"),  # an integral float is refused too: no silent rounding
    (32, 24.7, TypeError, "height"),
    (32, "24", TypeError, "height"),
    (True, 24, TypeError, "width"),
    (0, 24, ValueError, "width"),
    (32, -3, ValueError, "height"),
    (torch.tensor(32.0), 24, TypeError, "width"),
])
def test_non_integer_or_non_positive_sizes_are_refused(width, height, exc, name):
    with pytest.raises(exc, match=f"Cameras: {name} must be a positive int"):
        Cameras(_k(), _w2c(), width, height)


def test_integer_like_sizes_are_taken_as_ints():
    for w, h in ((32, 24), (np.int64(32), np.int32(24)), (torch.tensor(32), torch.tensor(24))):
        cams = Cameras(_k(), _w2c(), w, h)
        assert (cams.width, cams.height) == (32, 24)
        assert type(cams.width) is int and type(cams.height) is int


@pytest.mark.parametrize("row", [(0.0, 0.0, 2.0), (0.0, 0.1, 1.0), (1e-3, 0.0, 1.0), (0.0, 0.0, 0.0)])
def test_intrinsics_last_row_must_be_0_0_1(row):
    k = _k()
    k[1, 2] = torch.tensor(row, dtype=F64)
    with pytest.raises(ValueError, match=r"intrinsics\[1\]: the last row must be \(0, 0, 1\)"):
        Cameras(k, _w2c(), 32, 24)


def test_float32_intrinsics_with_exact_last_row_are_accepted():
    cams = Cameras(_k().float(), _w2c().float(), 32, 24)
    assert cams.dtype == torch.float32 and len(cams) == 2
    half = cams.scaled(0.5)  # scaling keeps the last row and gives int sizes
    assert (half.width, half.height) == (16, 12)


@pytest.mark.parametrize("make, exc, name", [
    (lambda: Cameras(_k()[:, :2], _w2c(), 32, 24), ValueError, "intrinsics must have shape"),
    (lambda: Cameras(_k(), _w2c(3), 32, 24), ValueError, "world_to_cam must have shape"),
    (lambda: Cameras(_k() * torch.tensor([-1.0, 1, 1], dtype=F64)[:, None], _w2c(), 32, 24), ValueError,
     "focal lengths"),
    (lambda: Cameras(_k(), _w2c() * 2, 32, 24), ValueError, "world_to_cam must hold rigid"),
    (lambda: Cameras(_k().float(), _w2c(), 32, 24), TypeError, "world_to_cam has dtype"),
])
def test_other_bad_inputs_name_the_argument(make, exc, name):
    with pytest.raises(exc, match=name):
        make()
