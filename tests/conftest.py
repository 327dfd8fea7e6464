import torch


def pytest_configure(config):
    # the suite runs on a shared 2-core machine: small tensor ops are fastest on one thread
    torch.set_num_threads(1)
