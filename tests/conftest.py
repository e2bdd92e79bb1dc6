"""Fixtures shared by the tests; the helper functions live in usd_helpers.py."""
import pytest

from usd_helpers import manifold_arrays


@pytest.fixture
def cube_arrays():
    from manifold3d import Manifold

    return manifold_arrays(Manifold.cube([2, 1, 1], center=True))
