"""Model tests run torch on one thread: at these tiny sizes thread start-up and
synchronisation cost more than the work (and the machine's cores are shared)."""
import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
