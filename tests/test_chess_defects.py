"""The defects of a real chess set (issue 10), built procedurally (samples/chess_defects.py): stacked shells that
touch (the rook), two shells that share edges (the pawn) and a catmullClark cage (the king). Each fractures as one
solid, with pieces and contacts across the seams, and every authored fragment is a closed manifold."""
import numpy as np
import pytest
from pxr import Usd, UsdGeom

import usdfrac
from usdfrac.discover import SourceMesh
from usdfrac.extract import extract
from usdfrac.fracture import fracture, sample_sites
from usdfrac.repair import edge_census
from usdfrac.report import EXIT_OK
from usdfrac.solid import mesh_defects

from chess_defects import build_scene, cage_with_quads, pawn_shells, rook_shells

ROOK_SEAMS = [0.5, 0.7, 4.0, 4.2]


def one_solid(meshes, prim):
    solid, repairs = extract(meshes, prim=prim)
    assert edge_census(solid.triangles).shells[0] == 1
    return solid, {r.code: r for r in repairs}


def assert_cut_across(solid, seams, cells=12):
    result = fracture(solid, sample_sites(solid, cells, seed=0))
    low = np.array([p.positions[:, 1].min() for p in result.pieces])
    high = np.array([p.positions[:, 1].max() for p in result.pieces])
    for seam in seams:  # a piece reaches across every seam, bonded to its neighbours
        across = np.flatnonzero((low < seam - 0.05) & (high > seam + 0.05))
        assert len(across), seam
        assert np.isin(result.contacts.pairs, across).any()
    n = len(result.pieces)
    adjacency = np.zeros((n, n), dtype=bool)
    adjacency[tuple(result.contacts.pairs.T)] = True
    reached = {0}
    while True:  # the contact graph is connected: nothing falls apart at a seam
        grown = reached | {int(j) for i in reached for j in np.flatnonzero(adjacency[i] | adjacency[:, i])}
        if grown == reached:
            break
        reached = grown
    assert len(reached) == n


def test_stacked_shells_that_touch_are_fused():
    meshes = [SourceMesh(f"/Rook/Shell_{k}", *shell, False, "none") for k, shell in enumerate(rook_shells())]
    solid, repairs = one_solid(meshes, "/Rook")
    fused = repairs["fused-shells"]
    assert fused.count == 5 and "5 shells became 1" in fused.message and "4 contacts" in fused.message
    assert "welded at their flat contacts" in fused.message  # caps on caps: no boolean needed
    assert set(repairs) == {"fused-shells"}
    assert not mesh_defects(solid.positions, solid.triangles)  # no slivers at the seams, even in float32
    separate = sum(abs(extract([m], prim="/Rook")[0].volume) for m in meshes)
    assert solid.volume == pytest.approx(separate, rel=1e-3)  # the slabs add no more than the gaps
    assert_cut_across(solid, ROOK_SEAMS)
    # Beyond the tolerance the shells stay apart (nothing is fused that does not touch).
    apart = [SourceMesh(f"/Rook/Shell_{k}", *shell, False, "none") for k, shell in enumerate(rook_shells(gap=0.2))]
    assert "fused-shells" not in {r.code for r in extract(apart, prim="/Rook")[1]}


def test_refined_stacked_shells_still_fuse_and_smooth_ones_that_part_do_not():
    """Refining each catmullClark shell on its own rounds its rims; with rings on the caps the caps stay in
    contact, and the shells fuse; a bare cage's refined shells no longer touch, and stay apart."""
    def meshes(rings):
        return [SourceMesh(f"/Rook/Shell_{k}", *shell, False, "catmullClark")
                for k, shell in enumerate(rook_shells(rings=rings))]

    solid, repairs = one_solid(meshes(3), "/Rook")
    assert repairs["fused-shells"].count == 5
    assert_cut_across(solid, ROOK_SEAMS)
    assert "fused-shells" not in {r.code for r in extract(meshes(1), prim="/Rook")[1]}


@pytest.mark.parametrize("dip", [0.2, 0.0])
def test_shells_sharing_edges_are_split_and_united(dip):
    """dip 0.2: the head's cone reaches into the body; 0: head and body caps coincide, fanned differently."""
    solid, repairs = one_solid([SourceMesh("/Pawn/Geom", *pawn_shells(dip=dip), False, "none")], "/Pawn")
    assert repairs["split-non-manifold"].count == 48
    assert "split 48 non-manifold edges" in repairs["split-non-manifold"].message
    assert ("unioned-shells" if dip else "dropped-flat-shells") in repairs
    assert_cut_across(solid, [2.6])


def test_catmull_clark_cage_is_refined_into_one_solid():
    points, counts, indices = cage_with_quads(2000)
    solid, repairs = one_solid([SourceMesh("/King/Geom", points, counts, indices, False, "catmullClark")], "/King")
    assert set(repairs) == {"subdivision-refined"}
    assert len(solid.triangles) == 2 * counts.sum()
    assert_cut_across(solid, [3.0, 6.0])


def test_chess_scene_processes_with_valid_fragments(tmp_path):
    scene = build_scene(tmp_path / "chess.usda", king_quads=800, cells=16, groups=3, clustering="kmeans")
    report = usdfrac.process(scene)
    assert report.exit_code == EXIT_OK, report.to_json()
    codes = {result.prim: {i.code for i in result.issues} for result in report.prims}
    assert codes == {"/World/King": {"subdivision-refined"}, "/World/Rook": {"subdivision-refined", "fused-shells"},
                     "/World/Pawn": {"split-non-manifold", "unioned-shells"}}
    for result in report.prims:
        assert result.status == "done", result
        stage = Usd.Stage.Open(result.outputs[0])
        for prim in stage.Traverse():
            if prim.IsA(UsdGeom.Mesh) and UsdGeom.Imageable(prim).ComputePurpose() == UsdGeom.Tokens.default_:
                mesh = UsdGeom.Mesh(prim)
                points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
                triangles = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
                assert mesh_defects(points, triangles) == [], prim.GetPath()


def _shell(manifold):
    mesh = manifold.to_mesh64()
    triangles = np.asarray(mesh.tri_verts, dtype=np.int64).reshape(-1, 3)
    return np.asarray(mesh.vert_properties)[:, :3].copy(), np.full(len(triangles), 3), triangles.ravel()


@pytest.mark.parametrize("contact", ["curved", "long faces", "crossing outlines", "hexagonal", "annular",
                                     "nested rings"])
def test_touching_shells_fuse_across_curved_and_holed_contacts(contact, monkeypatch):
    """A rod through a sleeve (their curved walls 1e-3 apart: the slab follows the faces; the rod's sides are
    refined so that faces lie wholly within the contact), a tapered rod unrefined (the gap widens from 1e-3 past
    the tolerance halfway up the sleeve, so no face of either lies wholly within the contact, as Newton's
    crazyflie's motors sit in their mounts: bridged by pillars on the parts of the faces within it), a triangular
    prism on an octagon it overhangs (their caps' outlines cross: no face of either lies wholly within the
    contact; pillars again), a hexagonal peg in a hexagonal sleeve
    (six flat contacts in one: not welded at one face of them), a tube stacked on an equal tube (rings of contact
    matching vertex for vertex: merged) and on a wider one (a ring inside a ring: the band between has four
    outlines)."""
    from manifold3d import Manifold

    def tube(outer, inner, height, lift=0.0):
        return (Manifold.cylinder(height, outer, outer, 96) -
                Manifold.cylinder(height + 2, inner, inner, 96).translate([0, 0, -1])).translate([0, 0, lift])

    if contact == "curved":
        parts, seams = [Manifold.cylinder(4, 1, 1, 96).refine(4), tube(1.6, 1.001, 3, lift=0.5)], []
    elif contact == "long faces":
        parts, seams = [Manifold.cylinder(4, 1, 0.99, 96), tube(1.6, 1.001, 3, lift=0.5)], []  # a taper
    elif contact == "crossing outlines":
        prism = Manifold.cylinder(1, 1.4, 1.4, 3).translate([0, 0, 1.001])
        parts, seams = [Manifold.cylinder(1, 1, 1, 8), prism], [1.0]
    elif contact == "hexagonal":
        sleeve = (Manifold.cylinder(3, 1.6, 1.6, 6) - Manifold.cylinder(5, 1 + 1e-3 / np.cos(np.pi / 6),
                                                                          1 + 1e-3 / np.cos(np.pi / 6), 6)
                  .translate([0, 0, -1])).translate([0, 0, 0.5])
        parts, seams = [Manifold.cylinder(4, 1, 1, 6).refine(4), sleeve], []
    elif contact == "annular":
        parts, seams = [tube(1.5, 0.8, 2), tube(1.5, 0.8, 2, lift=2.001)], [2.0]
    else:
        parts, seams = [tube(1.5, 0.8, 2), tube(1.3, 1.0, 2, lift=2.001)], [2.0]
    import usdfrac.repair

    bridged = []
    pillars = usdfrac.repair._pillars
    monkeypatch.setattr(usdfrac.repair, "_pillars", lambda *a, **k: bridged.append(pillars(*a, **k)) or bridged[-1])
    meshes = [SourceMesh(f"/Prop/Part_{k}", *_shell(p.rotate([-90, 0, 0])), False, "none")
              for k, p in enumerate(parts)]
    solid, repairs = one_solid(meshes, "/Prop")
    assert any(b is not None for b in bridged) == (contact in ("long faces", "crossing outlines"))
    assert repairs["fused-shells"].count == 2 and "1 contact" in repairs["fused-shells"].message
    census = edge_census(solid.triangles)
    assert (census.uses == 2).all() and (census.forward == 1).all()  # closed, manifold, consistently wound
    assert not mesh_defects(solid.positions, solid.triangles)
    separate = sum(abs(extract([m], prim="/Prop")[0].volume) for m in meshes)
    assert solid.volume == pytest.approx(separate, rel=2e-3)
    slabs = contact in ("curved", "long faces", "crossing outlines", "hexagonal")
    how = "by slabs across the gaps" if slabs else "welded at their flat contacts"
    assert how in repairs["fused-shells"].message
    if seams:
        assert_cut_across(solid, seams)


def _box(lo, hi, uv_from_xz=False):
    """A box as a SourceMesh input (points, counts, indices[, corner uvs = (x, z)])."""
    from manifold3d import Manifold

    points, counts, indices = _shell(Manifold.cube(np.subtract(hi, lo)).translate(lo))
    return (points, counts, indices) + ((points[indices][:, [0, 2]],) if uv_from_xz else ())


def test_a_cap_welded_onto_a_larger_one_keeps_its_attributes():
    """A small box on a large one, 1e-3 apart: the large top keeps its faces away from the small box, the band
    between is new, and its corner UVs (a planar x, z projection here) are interpolated on the top they replace."""
    parts = [_box((0, 0, 0), (4, 1, 4), True), _box((1, 1.001, 1.5), (3, 2, 2.5), True)]
    meshes = [SourceMesh(f"/Prop/Part_{k}", *part[:3], False, "none", uvs=part[3]) for k, part in enumerate(parts)]
    solid, repairs = one_solid(meshes, "/Prop")
    assert "welded at their flat contacts" in repairs["fused-shells"].message
    assert not mesh_defects(solid.positions, solid.triangles)
    corners = solid.positions[solid.triangles]
    assert np.abs(solid.corner_uvs - corners[:, :, [0, 2]]).max() < 1e-9
    assert solid.volume == pytest.approx(16 + 2 * 0.999 + 2 * 1e-3, rel=1e-9)  # the gap is filled, nothing else
    assert_cut_across(solid, [1.0], cells=16)


def test_equal_caps_stacked_flush_are_merged_rim_to_rim():
    """Two equal boxes, one on the other 1e-3 apart (a stack of crates): their caps' outlines match vertex for
    vertex; both caps go and the rims become one."""
    meshes = [SourceMesh(f"/Prop/Part_{k}", *part, False, "none")
              for k, part in enumerate([_box((0, 0, 0), (2, 1, 2)), _box((0, 1.001, 0), (2, 2, 2))])]
    solid, repairs = one_solid(meshes, "/Prop")
    assert "welded at their flat contacts" in repairs["fused-shells"].message
    assert not mesh_defects(solid.positions, solid.triangles)
    assert len(solid.positions) == 12 and solid.volume == pytest.approx(8.0, rel=1e-12)
    assert_cut_across(solid, [1.0], cells=16)


@pytest.mark.parametrize("layout", ["two on a top", "table on four legs"])
def test_parts_on_one_cap_are_welded_together(layout):
    """Two boxes on one top, and a table top (its underside two triangles) on four leg shells: one larger cap in
    several contacts, welded in one band around all the smaller outlines."""
    if layout == "two on a top":
        parts = [_box((0, 0, 0), (4, 1, 2)), _box((0.5, 1.001, 0.5), (1.5, 2, 1.5)),
                 _box((2.5, 1.001, 0.5), (3.5, 2, 1.5))]
    else:
        parts = [_box((0, 3.001, 0), (4, 3.3, 2))] + [_box((x, 0, z), (x + 0.3, 3, z + 0.3))
                                                       for x in (0.2, 3.5) for z in (0.2, 1.5)]
    meshes = [SourceMesh(f"/Prop/Part_{k}", *part, False, "none") for k, part in enumerate(parts)]
    solid, repairs = one_solid(meshes, "/Prop")
    fused = repairs["fused-shells"].message
    assert "welded at their flat contacts" in fused and f"{len(parts)} shells became 1" in fused
    assert not mesh_defects(solid.positions, solid.triangles)
    separate = sum(abs(extract([m], prim="/Prop")[0].volume) for m in meshes)
    assert solid.volume == pytest.approx(separate, rel=1e-3)
    assert_cut_across(solid, [1.0] if layout == "two on a top" else [3.0], cells=24)


def test_crossing_outlines_fuse_by_a_flat_slab():
    """A square on a square turned 45 degrees (outlines that cross; both caps refined, so faces lie wholly in the
    overlap): not welded, fused by the slab union, the flat patch bridged by a prism on its outline."""
    from manifold3d import Manifold

    lower = Manifold.cube([2, 1, 2], center=True).refine(8)
    upper = Manifold.cube([2, 1, 2], center=True).refine(8).rotate([0, 45, 0]).translate([0, 1.001, 0])
    meshes = [SourceMesh(f"/Prop/Part_{k}", *_shell(p), False, "none") for k, p in enumerate([lower, upper])]
    solid, repairs = one_solid(meshes, "/Prop")
    assert "by slabs across the gaps" in repairs["fused-shells"].message
    census = edge_census(solid.triangles)
    assert (census.uses == 2).all() and (census.forward == 1).all()
    separate = sum(abs(extract([m], prim="/Prop")[0].volume) for m in meshes)
    assert solid.volume == pytest.approx(separate, rel=2e-3)
    assert_cut_across(solid, [0.5], cells=16)


@pytest.mark.parametrize("seed", range(40))
def test_random_stacks_weld_into_one_closed_solid(seed):
    """Random stacks of 2-4 prisms (3 to 64 sides, random radii and turns, 1e-5 to 1e-3 apart, each cap inside the one
    it meets or equal to it), the whole stack turned any way and sometimes far from the origin: welded into one
    closed, consistently wound solid with no float32 slivers, holding the parts' volume and the gaps'. (Outlines that
    cross, a triangle on a disc it overhangs, are beyond the weld: pillars bridge them,
    test_touching_shells_fuse_across_curved_and_holed_contacts.)"""
    from manifold3d import Manifold

    rng = np.random.default_rng(seed)
    parts, z, top, sides, turn = [], 0.0, None, None, 0.0
    for _ in range(rng.integers(2, 5)):
        height, n, bottom, layout = rng.uniform(0.3, 2.0), int(rng.integers(3, 65)), rng.uniform(0.5, 2.0), rng.random()
        if top is not None and layout < 0.4:  # this bottom inside the top below
            bottom = top * np.cos(np.pi / sides) * rng.uniform(0.5, 0.9)
        elif top is not None and layout < 0.8:  # the top below inside this bottom
            bottom = top / np.cos(np.pi / n) * rng.uniform(1.1, 1.5)
        elif top is not None:  # equal caps, turned alike
            bottom, n = top, sides
        if top is None or layout < 0.8:
            turn = rng.uniform(0, 360)
        top, sides = rng.uniform(0.5, 2.0), n
        parts.append(Manifold.cylinder(height, bottom, top, n).rotate([0, 0, turn]).translate([0, 0, z]))
        z += height + rng.choice([1e-5, 1e-4, 1e-3])
    solid, repairs = placed_stack(parts, rng, far=1000)
    assert "welded at their flat contacts" in repairs["fused-shells"].message
    assert not mesh_defects(solid.positions, solid.triangles)


def placed_stack(parts, rng, *, far):
    """The parts turned any way and, 3 times in 10, moved up to `far` from the origin, as one prim's shells: its
    solid (one closed, consistently wound shell of the parts' volume and the gaps') and repairs."""
    place = rng.uniform(0, 360, 3), rng.uniform(-far, far, 3) * (rng.random() < 0.3)
    meshes = [SourceMesh(f"/Stack/Part_{k}", *_shell(p.rotate(list(place[0])).translate(list(place[1]))), False,
                         "none") for k, p in enumerate(parts)]
    solid, repairs = one_solid(meshes, "/Stack")
    census = edge_census(solid.triangles)
    assert (census.uses == 2).all() and (census.forward == 1).all()
    separate = sum(abs(extract([m], prim="/Stack")[0].volume) for m in meshes)
    assert solid.volume == pytest.approx(separate, rel=2e-3)
    return solid, repairs


@pytest.mark.parametrize("seed", range(16))
def test_random_crossing_caps_fuse_into_one_solid(seed):
    """A coarse prism (3 or 4 sides) on another (4 to 8 sides), 1e-5 to 1e-3 apart, turned so that their caps'
    outlines cross (the upper's corners overhang the lower, the lower's corners stick out past the upper's sides): no
    face of either lies wholly within the contact (pillars bridge it) unless the lower cap's triangulation puts one
    inside the upper (a slab). One closed solid of the parts' volume and the gap's, whose fracture merges whole into
    one authorable mesh; sometimes 100 units from the origin (at 1,000 a gap of 1e-5 is below float32's step)."""
    from manifold3d import Manifold

    rng = np.random.default_rng(seed)
    upper = int(rng.integers(3, 5))
    lower = int(rng.integers(upper + 1, 9))
    r1 = rng.uniform(0.5, 2.0)
    # Crossing: r2 > r1 puts the upper's corners past the lower's; r2 cos(pi / upper) < r1 cos(pi / lower) brings its
    # sides inside the lower's corners.
    r2 = r1 * rng.uniform(1.05, 0.95 * np.cos(np.pi / lower) / np.cos(np.pi / upper))
    gap = rng.choice([1e-5, 1e-4, 1e-3])
    base = Manifold.cylinder(rng.uniform(0.3, 2.0), r1, r1, lower)
    top = Manifold.cylinder(rng.uniform(0.3, 2.0), r2, r2, upper).rotate([0, 0, rng.uniform(0, 360)])
    parts = [base, top.translate([0, 0, base.bounding_box()[5] + gap])]
    solid, repairs = placed_stack(parts, rng, far=100)
    assert "by slabs across the gaps" in repairs["fused-shells"].message
    result = fracture(solid, sample_sites(solid, 16, seed=0))
    whole = result.merge(np.arange(len(result.pieces)))
    assert mesh_defects(whole.positions, whole.triangles, volume=solid.volume) == []
