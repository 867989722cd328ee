"""Shared fixtures: the devices every kernel test runs on (cpu always, cuda:0 when present)."""

import os

import numpy as np
import pytest
import warp as wp

from wbp import quiet_warp

quiet_warp()
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
if os.environ.get("WBP_TEST_DEVICES"):
    DEVICES = os.environ["WBP_TEST_DEVICES"].split(",")


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        metafunc.parametrize("device", DEVICES)


@pytest.fixture
def rng(request):
    """A fresh-seeded NumPy generator; the seed is printed so that a failure can be replayed."""
    seed = int(os.environ.get("WBP_TEST_SEED", np.random.SeedSequence().entropy % (2**31)))
    print(f"{request.node.nodeid}: WBP_TEST_SEED={seed}")
    return np.random.default_rng(seed)
