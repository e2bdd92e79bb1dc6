"""Fracture modes: the LP modes of a dumbbell jump at the neck, are M-orthogonal, and atoms refine them."""
from __future__ import annotations

import numpy as np

from usdfrac.modes import segment
from usdfrac_training.shapes import FAMILIES, make_shape


def test_every_family_builds_a_closed_unit_cube_solid():
    for family in FAMILIES:
        solid = make_shape(family, 0).solid
        lo, hi = solid.bounds
        assert solid.volume > 0, family
        np.testing.assert_allclose((hi - lo).max(), 1.0)
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)


def test_shapes_are_deterministic_and_vary_with_the_seed():
    a, b, c = make_shape("creature", 1), make_shape("creature", 1), make_shape("creature", 2)
    np.testing.assert_array_equal(a.solid.positions, b.solid.positions)
    assert a.params != c.params


def test_tet_mesh_is_conforming_and_fills_the_solid(dumbbell, dumbbell_mesh):
    m = dumbbell_mesh
    assert 350 <= len(m.tets) <= 650
    assert (m.volume > 0).all()
    assert 4 * len(m.tets) == 2 * len(m.pairs) + len(m.boundary)  # each face shared by 2 tets or on the boundary
    np.testing.assert_allclose(m.volume.sum(), dumbbell.solid.volume, rtol=0.1)


def test_located_tets_contain_their_points(dumbbell_mesh):
    m = dumbbell_mesh
    rng = np.random.default_rng(0)
    w = rng.dirichlet(np.ones(4), size=50)
    tets = rng.choice(len(m.tets), 50)
    points = np.einsum("pk,pkj->pj", w, m.vertices[m.tets[tets]])
    np.testing.assert_array_equal(m.locate(points), tets)


def test_first_mode_cuts_the_dumbbell_at_its_neck(dumbbell, dumbbell_mesh, dumbbell_modes):
    m, values = dumbbell_mesh, dumbbell_modes.values
    neck_x = dumbbell.landmarks["neck"][0]
    first = values[1]
    labels = segment(first, m.pairs)
    assert labels.max() + 1 == 2
    left = m.centroid[:, 0] < neck_x - 0.05
    right = m.centroid[:, 0] > neck_x + 0.05
    assert len(np.unique(labels[left])) == 1 and len(np.unique(labels[right])) == 1
    assert labels[left][0] != labels[right][0]
    # The cut is the cheapest of all: well below any other mode's.
    assert dumbbell_modes.energy[1] < 0.5 * dumbbell_modes.energy[2:].min()
    jumps = m.pairs[np.abs(first[m.pairs[:, 0]] - first[m.pairs[:, 1]]) > 0.1]
    cut_x = m.centroid[jumps].mean(1)[:, 0]
    assert np.abs(cut_x - neck_x).max() < 0.15


def test_modes_are_m_orthogonal_and_unit_rms(dumbbell_mesh, dumbbell_modes):
    values, volume = dumbbell_modes.values, dumbbell_mesh.volume
    gram = (values * volume) @ values.T
    np.testing.assert_allclose(gram, np.eye(len(values)) * volume.sum(), atol=1e-6 * volume.sum())
    assert np.ptp(values[0]) == 0.0  # mode 0 is the constant


def test_atoms_refine_every_mode(dumbbell_mesh, dumbbell_modes, dumbbell_atoms):
    for mode in dumbbell_modes.values:
        labels = segment(mode, dumbbell_mesh.pairs)
        # Every atom lies inside one segment of the mode.
        pairs = np.unique(np.stack([dumbbell_atoms, labels], 1), axis=0)
        assert len(np.unique(pairs[:, 0])) == len(pairs)
