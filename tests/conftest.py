"""Fixtures shared by the tests; the helper functions live in usd_helpers.py."""
import pytest

from usd_helpers import manifold_arrays


@pytest.fixture
def cube_arrays():
    from manifold3d import Manifold

    return manifold_arrays(Manifold.cube([2, 1, 1], center=True))


@pytest.fixture
def one_torch_thread():
    """Small tensors: one thread is faster and does not fight other jobs for the cores."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
