"""Fixtures shared by the tests; the helper functions live in usd_helpers.py."""
import os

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


@pytest.fixture(scope="session", autouse=True)
def _session_cache(tmp_path_factory):
    """Tests never touch the user's payload cache: module fixtures share one for the session..."""
    before = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("xdg-cache"))
    yield
    if before is None:
        os.environ.pop("XDG_CACHE_HOME", None)
    else:
        os.environ["XDG_CACHE_HOME"] = before


@pytest.fixture(autouse=True)
def _empty_cache(tmp_path_factory, monkeypatch):
    """...and each test starts from an empty one, so a first run is a miss."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("xdg-cache")))
