"""Shared test set-up: one engine runtime per test process, on the CPU unless a GPU is asked for."""
import os

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see engine/_runtime.py

import pytest  # noqa: E402
import torch  # noqa: E402

import engine  # noqa: E402

# SGETAICHI_TEST_ARCH=cuda runs the whole suite on the CUDA backend (on a GPU machine).
ARCH = os.environ.get("SGETAICHI_TEST_ARCH", "cpu")
engine.init(ARCH)
DEVICE = torch.device("cuda" if ARCH == "cuda" else "cpu")

requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU on this machine")


@pytest.fixture
def device():
    return DEVICE


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)
