"""Tiny physics made once per session: a coarse dumbbell with a few modes, atoms and fractures."""
from __future__ import annotations

import pytest

from usdfrac_training.impacts import ImpactConfig, simulate
from usdfrac.modes import fracture_modes, segment
from usdfrac_training.shapes import make_shape
from usdfrac_training.tetmesh import tetrahedralise


@pytest.fixture(scope="session")
def dumbbell():
    return make_shape("dumbbell", 3)


@pytest.fixture(scope="session")
def dumbbell_mesh(dumbbell):
    return tetrahedralise(dumbbell.solid, target_tets=500)


@pytest.fixture(scope="session")
def dumbbell_modes(dumbbell_mesh):
    m = dumbbell_mesh
    return fracture_modes(m.volume, m.pairs, m.face_area, m.centroid, count=6, iterations=2)


@pytest.fixture(scope="session")
def dumbbell_atoms(dumbbell_mesh, dumbbell_modes):
    return segment(dumbbell_modes.values, dumbbell_mesh.pairs)


@pytest.fixture(scope="session")
def dumbbell_fractures(dumbbell_mesh, dumbbell_modes, dumbbell_atoms):
    return simulate(dumbbell_mesh, dumbbell_modes.values, dumbbell_atoms, seed=0,
                    config=ImpactConfig(impacts=300, max_fractures=60))


TINY = dict(families=("dumbbell", "hourglass"), target_tets=300, mode_count=4,
            impacts=ImpactConfig(impacts=150, max_fractures=25), tessellations=2, cells=(20, 28))


@pytest.fixture(scope="session")
def tiny_config():
    from usdfrac_training.dataset import GeneratorConfig

    return GeneratorConfig(**TINY)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, tiny_config):
    """Two shapes x two tessellations, generated in one uninterrupted run."""
    from usdfrac_training.dataset import generate

    out = tmp_path_factory.mktemp("tiny") / "data"
    generate(out, 2, config=tiny_config)
    return out
