import pytest
import torch


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny models are fastest on one thread, above all on a shared machine; restored after."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
