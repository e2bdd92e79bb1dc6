"""The adaptive voxel cells of `volume-impacts` (usdfrac.voxels): they fill the solid, their dual graph adds up, and
they keep thin parts a uniform grid of the same cell count loses."""
import numpy as np
import pytest
from manifold3d import Manifold
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from usd_helpers import manifold_arrays
from usdfrac.solid import Solid
from usdfrac import voxels
from usdfrac.voxels import voxelise


def table_solid() -> Solid:
    # A 6 x 0.4 x 4 top on four legs 0.2 across: thinner than a coarse cube of 1,000 cells (about 0.3).
    top = Manifold.cube([6, 0.4, 4]).translate([0, 4, 0])
    legs = [Manifold.cube([0.2, 4, 0.2]).translate([x, 0, z]) for x in (0.3, 5.5) for z in (0.3, 3.5)]
    return Solid(*manifold_arrays(sum(legs, top)))


def triangle_area(triangles: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1) / 2


@pytest.mark.parametrize("refine", [1, 2, 3])
def test_every_cell_is_closed_by_its_shared_and_outer_faces(refine):
    solid = Solid(*manifold_arrays(Manifold.sphere(1.0, 24) + Manifold.cube([1.5, 0.3, 0.3])))
    mesh = voxelise(solid, target_cells=400, refine=refine)
    n = len(mesh.volume)
    assert abs(n - 400) <= 0.15 * 400
    assert abs(mesh.volume.sum() / solid.volume - 1) < 0.1
    assert (mesh.pairs[:, 0] < mesh.pairs[:, 1]).all() and len(np.unique(mesh.pairs, axis=0)) == len(mesh.pairs)
    # Each cell is a cube of `refine` sub-cubes a side or one sub-cube: its faces, shared and outer, add up to the
    # cube's surface less the faces between its own sub-cubes.
    faces = np.bincount(mesh.pairs.ravel(), np.repeat(mesh.face_area, 2), n)
    faces += np.bincount(mesh.surface_cell, triangle_area(mesh.surface), n)
    sub_cubes = np.rint(mesh.volume / mesh.step ** 3)
    side = np.cbrt(sub_cubes)
    assert set(sub_cubes.tolist()) <= {1.0, float(refine ** 3)}
    np.testing.assert_allclose(faces, 6 * side ** 2 * mesh.step ** 2, rtol=1e-9)
    # The cells' centroids lie in the cells `locate` finds for them.
    assert np.array_equal(mesh.locate(mesh.centroid), np.arange(n))


def test_the_cells_keep_legs_thinner_than_a_coarse_cube():
    solid = table_solid()
    uniform, adaptive = voxelise(solid, refine=1), voxelise(solid, refine=2)
    legs = np.array([[0.4, 2.0, 0.4], [5.6, 2.0, 0.4], [0.4, 2.0, 3.6], [5.6, 2.0, 3.6]])
    for mesh in (uniform, adaptive):
        assert 0.2 < mesh.voxel  # the legs are thinner than a coarse cube
    assert adaptive.step < 0.2
    located = adaptive.locate(legs)
    assert (np.linalg.norm(adaptive.centroid[located] - legs, axis=1) < adaptive.step).all()
    assert (np.linalg.norm(uniform.centroid[uniform.locate(legs)] - legs, axis=1) > 0.5).any()  # the grid lost one
    n = len(adaptive.volume)  # and the legs stay joined to the top: one component
    graph = coo_matrix((np.ones(len(adaptive.pairs)), tuple(adaptive.pairs.T)), shape=(n, n))
    assert connected_components(graph, directed=False)[0] == 1


def test_separate_parts_are_kept_and_crumbs_dropped():
    big = Manifold.cube([2, 2, 2])
    apart = big + Manifold.cube([1, 1, 1]).translate([3, 0, 0]) + Manifold.cube([0.1, 0.1, 0.1]).translate([0, 3, 0])
    mesh = voxelise(Solid(*manifold_arrays(apart)), target_cells=500)
    assert (mesh.centroid[:, 0] > 2.5).any()  # the second block, 1/9 of the volume
    assert not (mesh.centroid[:, 1] > 2.5).any()  # not the crumb, a thousandth of it
    assert mesh.locate(np.array([[0.05, 3.05, 0.05]]))[0] >= 0  # a point of the crumb goes to the nearest cell


def test_a_solid_thinner_than_the_sub_cubes_has_no_cells():
    with pytest.raises(ValueError, match="thinner than the voxel grid"):
        voxelise(Solid(*manifold_arrays(Manifold.cube([1, 1, 0.0005]))))


@pytest.mark.parametrize("refine", [1, 2])
def test_only_the_cubes_the_surface_crosses_are_tested_one_sub_cube_at_a_time(refine):
    # A hollow ball holding a loose block in its cavity, and a ring beside it: regions of untested cubes outside,
    # in the cavity and inside the walls. Testing one centre per region gives what testing every sub-cube gives.
    shell = Manifold.sphere(2.0, 32) - Manifold.sphere(1.4, 32)
    ring = Manifold.cylinder(0.5, 1.5, 1.5, 32) - Manifold.cylinder(0.5, 1.0, 1.0, 32)
    shape = shell + Manifold.cube([0.6, 0.6, 0.6], center=True) + ring.translate([4.0, 0, 0])
    solid = Solid(*manifold_arrays(shape))
    lo, hi = solid.bounds
    size = 0.25
    dims = np.ceil((hi - lo) / size).astype(int) + 2
    origin = (lo + hi) / 2 - dims * size / 2
    sub = np.stack(np.meshgrid(*[np.arange(d * refine) for d in dims], indexing="ij"), -1).reshape(-1, 3)
    every = voxels.inside(origin + (sub + 0.5) * size / refine, solid).reshape(tuple(dims * refine))
    assert np.array_equal(voxels._sub_cubes_inside(solid, origin, size, dims, refine), every)
    assert every.any() and not every.all()


def test_a_sloped_wall_thinner_than_a_sub_cube_stays_one_piece_and_a_thick_one_gets_no_steps():
    # A thin shell sloped every way to the grid (the USD Teapot's body is one): its sub-cubes meet at edges and
    # corners, which hold it together; on their faces alone it falls apart into strips.
    shell = Manifold.sphere(1.0, 48) - Manifold.sphere(0.95, 48)
    mesh = voxelise(Solid(*manifold_arrays(shell)), target_cells=1000, keep_share=0.0)
    assert mesh.step > 0.05 * 1.5  # the wall is thinner than a sub-cube
    n = len(mesh.volume)
    graph = coo_matrix((np.ones(len(mesh.pairs)), tuple(mesh.pairs.T)), shape=(n, n))
    assert connected_components(graph, directed=False)[0] == 1
    assert ndimage.label(mesh.cell_of >= 0)[1] > 100  # face-connected strips
    steps = voxels._diagonal_pairs(mesh.cell_of)
    assert len(steps) and set(map(tuple, np.sort(steps, 1))) <= set(map(tuple, mesh.pairs))
    ball = voxelise(Solid(*manifold_arrays(Manifold.sphere(1.0, 48) + Manifold.cube([1.5, 0.3, 0.3]))))
    assert len(voxels._diagonal_pairs(ball.cell_of)) == 0
