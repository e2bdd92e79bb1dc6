"""Simulation-ready output: colliders that follow the shape and do not interpenetrate, breakable joints
from the strength model, the intact variant as one rigid body, no dust, units and the physics scene."""
import math
from pathlib import Path

import numpy as np
import pytest
from manifold3d import Manifold, Mesh64
from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics

import usdfrac
from usdfrac.author import MJC_COLLISION_API, MJC_PRIORITY, MJC_SOLREF, MJC_WELD_API, MJC_WELD_SOLIMP
from usdfrac.collection import (BOND_AREA_FLOOR, break_limits, build_collection, cut_joints, cut_lever, joint_tree,
                                merge_small_groups, piece_colliders)
from usdfrac.fracture import Contacts
from usdfrac.discover import discover
from usdfrac.fracture import fracture, piece_to_manifold, sample_sites
from usdfrac.report import EXIT_OK
from usdfrac.solid import Solid

from usd_helpers import add_mesh, manifold_arrays, new_stage, tag_prim

PROPS = ("Hourglass", "Table", "Mug", "Creature")
SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def props(tmp_path_factory):
    """The four sample props (centimetres, Y up), three seeds, with a physics scene."""
    from build_samples import build_scene

    folder = tmp_path_factory.mktemp("physics")
    scene = build_scene(folder / "props.usda", cell_count=24, group_count=4, seeds=SEEDS, clustering="impacts")
    report = usdfrac.process(scene, physics_scene=True)
    assert report.exit_code == EXIT_OK, report.to_json()
    return folder / "props.fractured.usda", report


def test_colliders_of_different_fragments_do_not_overlap(props):
    """Summed hull-hull intersection volume between fragments under 0.5 % of the object, every prop and seed,
    the hollow mug and the concave creature included; the hulls also follow the object closely."""
    from physics_check import check_scene

    output, _ = props
    checks = check_scene(output)
    assert sorted((c.prim, c.variant) for c in checks) == sorted(
        (f"/World/{p}", f"seed_{s}") for p in PROPS for s in SEEDS)
    for check in checks:
        assert check.overlap < 0.005, check
        assert check.hull_excess < 0.15, check  # a hull per fine piece, split where the piece is concave


def test_overlap_measure_sees_one_hull_per_fragment_interpenetrate(props):
    """The same measure on what was authored before (one convex hull per merged fragment) is far over the
    limit on the mug, so the figure above is not zero by construction of the measure."""
    from physics_check import closed_volume, mesh_arrays, overlap_volume, render_meshes

    output, _ = props
    stage = Usd.Stage.Open(str(output))
    prim = stage.GetPrimAtPath("/World/Mug")
    prim.GetVariantSets().SetSelection("fracture", "seed_0")
    bodies = [c for c in prim.GetChild("Fracture").GetChildren() if c.HasAPI(UsdPhysics.RigidBodyAPI)]
    meshes = [render_meshes(body)[0] for body in bodies]
    volume = sum(closed_volume(*mesh_arrays(m)) for m in meshes)
    whole_hulls = [[Manifold.hull_points(mesh_arrays(m)[0])] for m in meshes]
    assert overlap_volume(whole_hulls) / volume > 0.05


def test_hulls_cover_concave_pieces_and_stay_in_their_cell():
    """A thick-walled tube cut into few cells: every piece's hulls cover it, each part's hull is within the
    excess bound (or was split as deep as allowed), and hulls of pieces in different cells do not overlap."""
    tube = Manifold.cylinder(4, 5, 5, 48) - Manifold.cylinder(4, 4, 4, 48).translate([0, 0, 0])
    tube = tube - Manifold.cube([12, 12, 1], center=True)  # open at the bottom: a hollow, concave solid
    points, triangles = manifold_arrays(tube)
    result = fracture(Solid(points, triangles), sample_sites(Solid(points, triangles), 6, seed=1))
    colliders = piece_colliders(result, max_excess=0.1, max_depth=4, max_vertices=10**6)
    limited = piece_colliders(result, max_excess=0.1, max_depth=4, max_vertices=24)
    excess = 0.0
    for piece, hulls, few in zip(result.pieces, colliders, limited):
        assert (piece_to_manifold(piece) - _union(hulls)).volume() < 1e-9 * piece.volume
        excess += sum(h.volume for h in hulls) - piece.volume
        # fewer vertices: each hull inside its full one, and the piece still almost covered
        assert all(len(h.positions) <= 24 for h in few) and len(few) == len(hulls)
        assert (_union(few) - _union(hulls)).volume() < 1e-9 * piece.volume
        assert (piece_to_manifold(piece) - _union(few)).volume() < 0.02 * piece.volume
    single = sum(piece_to_manifold(p).hull().volume() - p.volume for p in result.pieces)
    assert excess < 0.5 * single  # the split hulls fit the curved wall much better than one hull per piece
    flat = [(p.cell, Manifold.hull_points(h.positions)) for p, hulls in zip(result.pieces, colliders) for h in hulls]
    for i, (cell, a) in enumerate(flat):
        for other_cell, b in flat[i + 1:]:
            if other_cell != cell:
                assert (a ^ b).volume() < 1e-9 * tube.volume()


def test_hulls_have_no_triangle_float32_flattens():
    """A hull vertex a hair off another's edge (2.5e-10 m on a 3 mm piece of Newton's crazyflie, tests/data) makes a
    triangle of no area once USD stores the points as float32 (omniverse-asset-validator's ZeroAreaFaceChecker named
    20 of the crazyflie's hulls). Such vertices are dropped: the hull loses less than the tolerance."""
    from usdfrac.collection import _without_slivers
    from usdfrac.solid import mesh_defects, triangle_heights

    rows = np.loadtxt(Path(__file__).parent / "data" / "sliver_hull.txt")  # 3 mm across, 2 cm from the origin
    hull = Manifold(Mesh64(np.ascontiguousarray(rows[:17]), np.ascontiguousarray(rows[17:], dtype=np.uint64)))
    positions, triangles = manifold_arrays(hull)
    stored = positions.astype(np.float32).astype(np.float64)
    assert (triangle_heights(stored, triangles) == 0).any()  # the problem, as authored before
    clean = _without_slivers(hull)
    positions, triangles = manifold_arrays(clean)
    assert mesh_defects(positions, triangles) == [] and len(positions) < 17
    assert clean.volume() == pytest.approx(hull.volume(), rel=1e-6)


def _union(hulls) -> Manifold:
    union = Manifold()
    for hull in hulls:
        union = union + Manifold.hull_points(hull.positions)
    return union


def test_fragment_layout_colliders_and_joints(props):
    """Render meshes without collision API; guide hulls with it; breakable fixed joints along a maximum spanning
    tree of the bonds above the area floor, each at its own bond's centroid, with the area and limits of the whole
    cut it holds from usdfrac:strength in stage units."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    output, report = props
    stage = Usd.Stage.Open(str(output))
    dropped = folded = 0
    for name in PROPS:
        prim = stage.GetPrimAtPath(f"/World/{name}")
        for seed in SEEDS:
            prim.GetVariantSets().SetSelection("fracture", f"seed_{seed}")
            assert not prim.HasAPI(UsdPhysics.RigidBodyAPI)
            root = prim.GetChild("Fracture")
            groups = [c for c in root.GetChildren() if c.GetName().startswith("Group_")]
            for group in groups:
                assert group.HasAPI(UsdPhysics.RigidBodyAPI)
                for descendant in Usd.PrimRange(group):
                    collider = descendant.HasAPI(UsdPhysics.CollisionAPI)
                    guide = UsdGeom.Imageable(descendant).GetPurposeAttr().Get() == UsdGeom.Tokens.guide
                    assert collider == (descendant.GetParent().GetName() == "Collision") == (
                        descendant.IsA(UsdGeom.Mesh) and guide)
                pieces = set(group.GetAttribute("usdfrac:pieces").Get())
                hulls = group.GetChild("Collision").GetChildren()
                assert {h.GetAttribute("usdfrac:piece").Get() for h in hulls} == pieces
                assert all(len(UsdGeom.Mesh(h).GetPointsAttr().Get()) <= 64 for h in hulls)  # PhysX's default
            pairs = np.array(root.GetAttribute("usdfrac:bonds:pairs").Get()).reshape(-1, 2)
            area = np.array(root.GetAttribute("usdfrac:bonds:area").Get())
            centroid = np.array(root.GetAttribute("usdfrac:bonds:centroid").Get()).reshape(-1, 3)
            volume = sum(UsdPhysics.MassAPI(g).GetMassAttr().Get() for g in groups) * 1000  # 1000 kg/m^3, cm
            kept = area >= BOND_AREA_FLOOR * volume ** (2 / 3)
            joints = root.GetChild("Bonds").GetChildren()
            rows = [j.GetAttribute("usdfrac:bond").Get() for j in joints]
            assert kept[rows].all() and len(set(rows)) == len(rows)

            def components(edges):
                edges = np.asarray(edges, dtype=int).reshape(-1, 2)
                graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(len(groups),) * 2)
                return connected_components(graph, directed=False)[1]

            # a forest joining exactly the groups the kept bonds join
            together = components(pairs[kept])
            assert (components(pairs[rows]) == together).all()
            assert len(rows) == len(groups) - len(set(together.tolist()))
            dropped += int((~kept).sum())
            folded += int(kept.sum()) - len(rows)
            for joint_prim, row in zip(joints, rows):
                joint = UsdPhysics.FixedJoint(joint_prim)
                a, b = pairs[row]
                assert a < b
                assert joint.GetBody0Rel().GetTargets() == [groups[a].GetPath()]
                assert joint.GetBody1Rel().GetTargets() == [groups[b].GetPath()]
                # its cut: the kept bonds between the two sides the tree falls into without this joint
                side = components([pairs[r] for r in rows if r != row])
                cut = np.flatnonzero(kept & (side[pairs[:, 0]] != side[pairs[:, 1]]))
                assert sorted(joint_prim.GetAttribute("usdfrac:cutBonds").Get()) == cut.tolist()
                assert row in cut and all(area[c] <= area[row] for c in cut)  # widest across it: a maximum tree
                cut_area = area[cut].sum()
                assert joint_prim.GetAttribute("usdfrac:area").Get() == pytest.approx(cut_area, rel=1e-6)
                assert np.allclose(joint.GetLocalPos0Attr().Get(), centroid[row], atol=1e-4)
                assert joint.GetLocalPos1Attr().Get() == joint.GetLocalPos0Attr().Get()
                assert joint.GetLocalRot0Attr().Get() == Gf.Quatf(1, 0, 0, 0) == joint.GetLocalRot1Attr().Get()
                assert joint.GetExcludeFromArticulationAttr().Get() is True
                # MuJoCo's weld schema, as its exporter writes it, with the stiffest softness (see author.py)
                assert MJC_WELD_API in joint_prim.GetPrimTypeInfo().GetAppliedAPISchemas()
                assert tuple(joint_prim.GetAttribute("mjc:solref").Get()) == MJC_SOLREF
                assert tuple(joint_prim.GetAttribute("mjc:solimp").Get()) == MJC_WELD_SOLIMP
                # strength 1e6 Pa over area cm^2 = 1e-4 m^2 -> 100 N per cm^2; stage force unit kg cm / s^2
                newtons = joint.GetBreakForceAttr().Get() * 1.0 * 0.01
                assert newtons == pytest.approx(1e6 * cut_area * 1e-4, rel=1e-5)
                newton_metres = joint.GetBreakTorqueAttr().Get() * 1.0 * 0.01 ** 2
                centre = (area[cut, None] * centroid[cut]).sum(axis=0) / cut_area  # the section bends about it
                lever_m = cut_lever(area[cut], centroid[cut] - centre) * 0.01
                assert newton_metres == pytest.approx(newtons * lever_m, rel=1e-4)
    assert dropped == sum(r.dust[v]["droppedBonds"] for r in report.prims for v in r.dust)
    assert folded == sum(r.dust[v]["foldedBonds"] for r in report.prims for v in r.dust) > 0


def test_intact_variant_is_one_rigid_body_with_the_whole_mass(props):
    """intact: the tagged prim is the rigid body, with the mass, centre of mass and inertia of the whole solid
    (equal to the seed's fragments combined) and the same hulls; seed variants leave it a plain Xform."""
    output, _ = props
    stage = Usd.Stage.Open(str(output))
    for name in PROPS:
        prim = stage.GetPrimAtPath(f"/World/{name}")
        prim.GetVariantSets().SetSelection("fracture", "seed_1")
        groups = [c for c in prim.GetChild("Fracture").GetChildren() if c.HasAPI(UsdPhysics.MassAPI)]
        masses = np.array([UsdPhysics.MassAPI(g).GetMassAttr().Get() for g in groups])
        centers = np.array([UsdPhysics.MassAPI(g).GetCenterOfMassAttr().Get() for g in groups])
        inertia = sum(_inertia_tensor(UsdPhysics.MassAPI(g)) for g in groups)
        center = (masses[:, None] * centers).sum(axis=0) / masses.sum()
        inertia = inertia + sum(m * _parallel_axis(c - center) for m, c in zip(masses, centers))
        hull_count = sum(len(g.GetChild("Collision").GetChildren()) for g in groups)

        prim.GetVariantSets().SetSelection("fracture", "intact")
        assert prim.HasAPI(UsdPhysics.RigidBodyAPI) and prim.HasAPI(UsdPhysics.MassAPI)
        whole = UsdPhysics.MassAPI(prim)
        assert whole.GetMassAttr().Get() == pytest.approx(masses.sum(), rel=1e-6)
        assert np.allclose(whole.GetCenterOfMassAttr().Get(), center, atol=1e-4)
        assert np.allclose(_inertia_tensor(whole), inertia, rtol=1e-4, atol=1e-6 * np.abs(inertia).max())
        hulls = prim.GetPrimAtPath("Fracture/Collision").GetChildren()
        assert len(hulls) == hull_count
        assert all(h.HasAPI(UsdPhysics.CollisionAPI) for h in hulls)
        # MuJoCo's contact softness on every hull, the bonds' (see author.py), winning over the other geom's
        for hull in hulls:
            assert MJC_COLLISION_API in hull.GetPrimTypeInfo().GetAppliedAPISchemas()
            assert tuple(hull.GetAttribute("mjc:solref").Get()) == MJC_SOLREF
            assert hull.GetAttribute("mjc:priority").Get() == MJC_PRIORITY
        # nothing else in the prop collides or is a body: one body, its compound collider
        others = [p for p in Usd.PrimRange(prim) if p != prim and p.GetParent().GetName() != "Collision"]
        assert not any(p.HasAPI(UsdPhysics.RigidBodyAPI) or p.HasAPI(UsdPhysics.CollisionAPI) for p in others)


def test_usd_physics_parser_reads_bodies_colliders_and_loose_joints(props):
    """USD's own UsdPhysics parser (what Newton's importer calls) sees, per seed, one body per group with its
    hulls as convexHull mesh shapes, one fixed joint per authored bond between two of those bodies, and no
    articulation; in intact, one body per prop owning all the hulls."""
    output, report = props
    stage = Usd.Stage.Open(str(output))
    groups = {r.prim: r.groups for r in report.prims}
    for variant in ("seed_2", "intact"):
        for name in PROPS:
            stage.GetPrimAtPath(f"/World/{name}").GetVariantSets().SetSelection("fracture", variant)
        for name in PROPS:
            prim = stage.GetPrimAtPath(f"/World/{name}")
            parsed = {str(kind).rsplit(".", 1)[-1]: dict(zip(map(str, paths), descs))
                      for kind, (paths, descs) in UsdPhysics.UsdPhysicsLoadStageFromPrimRange(
                          stage, [prim.GetPath()]).items()}
            assert "Articulation" not in parsed
            bodies = set(parsed["RigidBody"])
            hulls = [p for p in Usd.PrimRange(prim) if p.GetParent().GetName() == "Collision"]
            assert {path: str(d.rigidBody) for path, d in parsed["MeshShape"].items()} == {
                str(h.GetPath()): _body_of(h) for h in hulls}
            assert all(d.approximation == "convexHull" for d in parsed["MeshShape"].values())
            if variant == "intact":
                assert bodies == {str(prim.GetPath())} and "FixedJoint" not in parsed
                continue
            assert len(bodies) == groups[str(prim.GetPath())][variant]
            joints = parsed.get("FixedJoint", {})
            assert len(joints) == len(prim.GetPrimAtPath("Fracture/Bonds").GetChildren())
            for joint in joints.values():
                assert {str(joint.body0), str(joint.body1)} <= bodies and joint.excludeFromArticulation
                assert 0 < joint.breakForce < math.inf and 0 < joint.breakTorque < math.inf


def _body_of(prim) -> str:
    while not prim.HasAPI(UsdPhysics.RigidBodyAPI):
        prim = prim.GetParent()
    return str(prim.GetPath())


def _inertia_tensor(mass_api) -> np.ndarray:
    q = mass_api.GetPrincipalAxesAttr().Get()
    rotation = np.array(Gf.Matrix3d(Gf.Rotation(Gf.Quatd(q.GetReal(), Gf.Vec3d(q.GetImaginary()))))).T
    return rotation @ np.diag(mass_api.GetDiagonalInertiaAttr().Get()) @ rotation.T


def _parallel_axis(offset: np.ndarray) -> np.ndarray:
    return np.dot(offset, offset) * np.eye(3) - np.outer(offset, offset)


def test_units_and_physics_scene(props, tmp_path, cube_arrays):
    output, _ = props
    layer = Sdf.Layer.FindOrOpen(str(output))
    assert layer.pseudoRoot.GetInfo("kilogramsPerUnit") == 1.0
    stage = Usd.Stage.Open(str(output))
    scene = UsdPhysics.Scene(stage.GetPrimAtPath("/PhysicsScene"))
    assert scene.GetGravityMagnitudeAttr().Get() == pytest.approx(981)  # 9.81 m/s^2 in cm/s^2
    assert scene.GetGravityDirectionAttr().Get() == Gf.Vec3f(0, -1, 0)

    # A Z-up stage in metres and grams, without the option: no scene, units carried over.
    stage = new_stage(tmp_path / "box.usda")
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 0.001)
    prop = UsdGeom.Xform.Define(stage, "/World/Box").GetPrim()
    tag_prim(prop, cellCount=6, groupCount=2, clustering="kmeans")
    add_mesh(stage, "/World/Box/Geom", *cube_arrays)
    stage.Save()
    assert usdfrac.process(tmp_path / "box.usda").exit_code == EXIT_OK
    out = Usd.Stage.Open(str(tmp_path / "box.fractured.usda"))
    assert not out.GetPrimAtPath("/PhysicsScene")
    assert UsdPhysics.GetStageKilogramsPerUnit(out) == 0.001
    box = out.GetPrimAtPath("/World/Box")
    # 2 x 1 x 1 m of 1000 kg/m^3 = 2000 kg = 2e6 g
    assert UsdPhysics.MassAPI(box).GetMassAttr().Get() == pytest.approx(2e6, rel=1e-6)
    del out, box  # or reopening would give the layer held in memory
    assert usdfrac.process(tmp_path / "box.usda", physics_scene=True, force=True).exit_code == EXIT_OK
    out = Usd.Stage.Open(str(tmp_path / "box.fractured.usda"))
    scene = UsdPhysics.Scene(out.GetPrimAtPath("/PhysicsScene"))
    assert scene.GetGravityDirectionAttr().Get() == Gf.Vec3f(0, 0, -1)
    assert scene.GetGravityMagnitudeAttr().Get() == pytest.approx(9.81)


def test_cli_physics_scene_flag(tmp_path, cube_arrays):
    from click.testing import CliRunner

    from usdfrac.cli import main

    stage = new_stage(tmp_path / "box.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Box").GetPrim()
    tag_prim(prop, cellCount=4, groupCount=2, clustering="voronoi")
    add_mesh(stage, "/World/Box/Geom", *cube_arrays)
    stage.Save()
    result = CliRunner().invoke(main, ["process", str(tmp_path / "box.usda"), "--physics-scene"])
    assert result.exit_code == 0, result.output
    out = Usd.Stage.Open(str(tmp_path / "box.fractured.usda"))
    assert out.GetPrimAtPath("/PhysicsScene").IsA(UsdPhysics.Scene)


@pytest.mark.parametrize("name, value", [("usdfrac:strength", -1.0), ("usdfrac:strength", math.nan),
                                         ("usdfrac:strength", math.inf), ("usdfrac:strength", 0.0),
                                         ("usdfrac:minFragmentSize", -0.01), ("usdfrac:minFragmentSize", math.nan),
                                         ("usdfrac:minFragmentSize", math.inf), ("usdfrac:minFragmentSize", 1.0)])
def test_bad_strength_or_minimum_size_is_a_parameter_error(cube_arrays, name, value):
    stage = new_stage()
    for prim_name in ("Bad", "Good"):
        prop = UsdGeom.Xform.Define(stage, f"/World/{prim_name}").GetPrim()
        tag_prim(prop, cellCount=4, groupCount=2)
        add_mesh(stage, f"/World/{prim_name}/Geom", *cube_arrays)
    type_name = Sdf.ValueTypeNames.Float if name == "usdfrac:strength" else Sdf.ValueTypeNames.Double
    stage.GetPrimAtPath("/World/Bad").CreateAttribute(name, type_name).Set(value)
    tagged, issues = discover(stage)
    assert [p.path for p in tagged] == ["/World/Good"]
    assert [(i.code, i.prim) for i in issues] == [("bad-parameter", "/World/Bad")]
    assert f"/World/Bad.{name} = " in issues[0].message


def test_a_cut_bends_like_one_section():
    # one bond: break_limits' own lever, sqrt(A / pi) / 4
    assert cut_lever(np.array([4.0]), np.zeros((1, 3))) == pytest.approx(np.sqrt(4.0 / np.pi) / 4)
    # a disc of radius 1 cut into many small patches bends like the disc itself (to the patches' discretisation)
    x, y = np.meshgrid(np.linspace(-1, 1, 81), np.linspace(-1, 1, 81))
    inside = x**2 + y**2 <= 1
    patches = np.stack([x[inside], y[inside], np.zeros(inside.sum())], axis=1)
    area = np.full(len(patches), (2 / 80) ** 2)
    assert cut_lever(area, patches - patches.mean(axis=0)) == pytest.approx(1 / 4, rel=0.05)
    # two patches far apart resist bending about the line through them only by their own sections
    apart = cut_lever(np.array([1.0, 1.0]), np.array([[-5.0, 0, 0], [5.0, 0, 0]]))
    assert apart == pytest.approx(2 * np.sqrt(1 / np.pi) ** 2 / 4 / (5 + np.sqrt(1 / np.pi)) / 2)


def test_strength_scales_break_limits_and_units():
    area = np.array([1.0, 4.0])
    force, torque = break_limits(area, strength=2e6, meters_per_unit=0.01, kilograms_per_unit=0.001)
    # area cm^2 -> 1e-4 m^2; force 200 N per cm^2; stage force unit = 1 g cm / s^2 = 1e-5 N
    assert force == pytest.approx(2e6 * area * 1e-4 / 1e-5)
    assert torque == pytest.approx(force * np.sqrt(area / np.pi) / 4)


def test_small_groups_merge_into_the_neighbour_sharing_most_area():
    points, triangles = manifold_arrays(Manifold.cube([2, 2, 2]))
    solid = Solid(points, triangles)
    result = fracture(solid, sample_sites(solid, 12, seed=3))
    volumes = np.array([p.volume for p in result.pieces])
    smallest, second = np.argsort(volumes)[:2]
    labels = np.arange(len(volumes))  # every piece a group of its own
    fraction = (volumes[smallest] + volumes[second]) / 2 / volumes.sum()  # only the smallest is under it
    merged, count = merge_small_groups(result, labels, fraction)
    assert count == 1 and len(set(merged.tolist())) == len(volumes) - 1
    pairs, area = result.contacts.pairs, result.contacts.area
    touching = (pairs == smallest).any(axis=1)
    neighbour = pairs[touching][np.argmax(area[touching])]
    neighbour = neighbour[neighbour != smallest][0]
    assert merged[smallest] == merged[neighbour]
    same, none = merge_small_groups(result, labels, 0.0)
    assert none == 0 and (same == labels).all()
    collection = build_collection(result, labels, seed=0, density=1000, min_fragment_size=fraction)
    assert collection.merged_groups == 1 and len(collection.groups) == len(volumes) - 1
    assert sum(g.mass.mass for g in collection.groups) == pytest.approx(8000)


def test_the_joint_tree_holds_each_cut_with_all_the_bonds_across_it():
    # groups 0-1-2 in a triangle (0-2 the weakest side), 2-3 on a bond of its own, 4-5 apart from the rest
    pairs = np.array([[0, 1], [1, 2], [0, 2], [2, 3], [4, 5]])
    area = np.array([10.0, 8.0, 2.0, 0.5, 3.0])
    tree, sides = joint_tree(pairs, area)
    assert tree.tolist() == [0, 1, 3, 4]  # 0-2 closes the cycle: the one bond with no joint of its own
    cuts = [np.flatnonzero(side[pairs[:, 0]] != side[pairs[:, 1]]).tolist() for side in sides]
    assert cuts == [[0, 2], [1, 2], [3], [4]]
    # a cycle of equal bonds still gives a tree, chosen by index: the same tree on every run
    assert joint_tree(np.array([[0, 1], [1, 2], [0, 2]]), np.ones(3))[0].tolist() == [0, 1]
    assert joint_tree(np.zeros((0, 2), int), np.zeros(0))[0].tolist() == []


def test_a_cut_joint_carries_the_whole_cut():
    # a triangle: the tree keeps 0-1 and 1-2, and 0-2 crosses both their cuts ({0} | {1, 2} and {0, 1} | {2})
    pairs = np.array([[0, 1], [0, 2], [1, 2]])
    bonds = Contacts(pairs, np.array([4.0, 1.0, 2.0]), np.array([[0.0, 0, 0], [0, 2, 0], [2, 0, 0]]),
                     np.array([[1.0, 0, 0], [0, 1, 0], [0, 1, 0]]))
    kept = np.arange(3)
    tree, sides = joint_tree(pairs, bonds.area)
    joints = cut_joints(bonds, kept, tree, sides, strength=1.0)
    assert joints.rows.tolist() == [0, 2] and [c.tolist() for c in joints.cuts] == [[0, 1], [1, 2]]
    np.testing.assert_allclose(joints.bonds.area, [5.0, 3.0])
    np.testing.assert_allclose(joints.bonds.centroid, bonds.centroid[[0, 2]])  # where each joint's own bond is
    np.testing.assert_allclose(joints.break_force, [5.0, 3.0])
    centre = (4.0 * bonds.centroid[0] + 1.0 * bonds.centroid[1]) / 5.0
    lever = cut_lever(np.array([4.0, 1.0]), bonds.centroid[[0, 1]] - centre)
    assert joints.break_torque[0] == pytest.approx(5.0 * lever)
    # normals point from the joint's lower group's side: 0 -> 1 along x and 0 -> 2 along y, weighted by area
    np.testing.assert_allclose(joints.bonds.normal, [np.array([4.0, 1, 0]) / np.sqrt(17), [0, 1, 0]])
