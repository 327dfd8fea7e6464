import pytest
import torch

from torchhsmm import kernels


def pytest_configure(config):
    # the suite runs on a shared 2-core machine: small tensor ops are fastest on one thread
    torch.set_num_threads(1)


@pytest.fixture(params=["torch", "cpp"])
def kernel_backend(request):
    """Run a test on both kernel backends: the torch reference and the compiled path."""
    if request.param == "cpp" and kernels.get_backend() != "cpp":
        pytest.skip("the compiled kernels could not be built on this machine")
    with kernels.use_backend(request.param):
        yield request.param
