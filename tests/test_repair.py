"""Repair of almost-solid meshes: each repair on a small synthetic case (and the strict refusal of the
same mesh), the refusals beyond safe repair, strict mode from the schema and the CLI, and the real
meshes of the common 3D test models collection and the USD working group's Teapot."""

import manifold3d
import numpy as np
import pytest
from click.testing import CliRunner
from manifold3d import Manifold
from pxr import Sdf, UsdGeom

import usdfrac
from usdfrac.cli import main
from usdfrac.discover import SourceMesh
from usdfrac.extract import extract
from usdfrac.fracture import fracture, piece_to_manifold, sample_sites
from usdfrac.report import EXIT_OK, EXIT_PRIM_FAILED, PrimError

from usd_helpers import add_mesh, manifold_arrays, new_stage, tag_prim, teapot_scene
from objfile import mesh_file, read_obj


def source(points, faces, path="/P/Geom", uvs=None):
    faces = np.asarray(faces)
    return SourceMesh(path, np.asarray(points, float), np.full(len(faces), 3), faces.ravel(), False, "none",
                      uvs=uvs)


def repaired(meshes):
    solid, repairs = extract(meshes, prim="/P")
    assert piece_to_manifold(solid).status() == manifold3d.Error.NoError
    return solid, {r.code: r for r in repairs}


def refused(meshes, *, repair=True):
    with pytest.raises(PrimError) as raised:
        extract(meshes, prim="/P", repair=repair)
    return raised.value.issue


@pytest.fixture
def cube():
    return manifold_arrays(Manifold.cube([2, 1, 1], center=True))


@pytest.fixture
def sphere():
    return manifold_arrays(Manifold.sphere(1.0, 48))


def test_clean_solid_needs_no_repair(cube):
    solid, repairs = repaired([source(*cube)])
    assert repairs == {} and solid.volume == pytest.approx(2.0)


def test_near_duplicate_vertices_are_welded(cube):
    points, triangles = cube
    soup = points[triangles].reshape(-1, 3)
    soup[0] += 2e-5  # a crack: far beyond the coincident-vertex weld (1e-6), within near_weld (1e-4)
    faces = np.arange(len(soup)).reshape(-1, 3)
    assert refused([source(soup, faces)], repair=False).code == "open-boundary"
    solid, repairs = repaired([source(soup, faces)])
    assert repairs["welded-vertices"].count == 1 and len(solid.positions) == len(points)
    assert solid.volume == pytest.approx(2.0, rel=1e-4)


def test_duplicate_and_internal_faces_are_dropped(cube):
    points, triangles = cube
    doubled = np.vstack([triangles, triangles[:2]])
    assert refused([source(points, doubled)], repair=False).code == "non-manifold-edge"
    solid, repairs = repaired([source(points, doubled)])
    assert repairs["dropped-duplicate-faces"].count == 2 and solid.volume == pytest.approx(2.0)
    # Two boxes glued face to face, each closed: the shared face twice, back to back (the right box
    # is the left one mirrored, so both triangulate the shared face alike).
    right = points * [-1, 1, 1] + [2, 0, 0]
    both = np.vstack([points, right])
    faces = np.vstack([triangles, triangles[:, ::-1] + len(points)])
    solid, repairs = repaired([source(both, faces)])
    assert repairs["dropped-internal-faces"].count == 4  # the two triangles of the shared face, twice
    assert solid.volume == pytest.approx(4.0) and len(solid.triangles) == 2 * len(triangles) - 4


def test_winding_is_made_consistent_and_outward(cube):
    points, triangles = cube
    flipped = triangles.copy()
    flipped[:3] = flipped[:3, ::-1]
    assert refused([source(points, flipped)], repair=False).code == "inconsistent-winding"
    solid, repairs = repaired([source(points, flipped)])
    assert repairs["reoriented-faces"].count == 3 and solid.volume == pytest.approx(2.0)
    assert refused([source(points, triangles[:, ::-1])], repair=False).code == "inside-out"
    solid, repairs = repaired([source(points, triangles[:, ::-1])])
    assert set(repairs) == {"flipped-shells"} and solid.volume == pytest.approx(2.0)


def test_small_hole_is_closed_with_a_report(sphere):
    points, triangles = sphere
    near_pole = np.argsort(-points[triangles].mean(axis=1)[:, 2])[:6]  # a small cap of faces
    open_faces = np.delete(triangles, near_pole, axis=0)
    uvs = points[open_faces][:, :, :2].reshape(-1, 2)
    mesh = source(points, open_faces, uvs=uvs)
    assert refused([mesh], repair=False).code == "open-boundary"
    solid, repairs = repaired([mesh])
    closed = repairs["closed-holes"]
    assert closed.count == 1 and "the largest spanned" in closed.message and "% of the object's size" in closed.message
    assert solid.volume == pytest.approx(Manifold.sphere(1.0, 48).volume(), rel=1e-3)
    # The new faces take the UVs of the boundary corners, so the corners stay where the texture was.
    assert solid.corner_uvs.shape == (len(solid.triangles), 3, 2)
    np.testing.assert_allclose(solid.corner_uvs, solid.positions[solid.triangles][:, :, :2], atol=1e-9)


def test_large_flat_hole_is_closed_but_a_large_curved_one_is_refused():
    points, triangles = manifold_arrays(Manifold.cylinder(3.0, 0.5, 0.5, 32))  # the cap spans 30% of the size
    top = np.flatnonzero((points[triangles][:, :, 2] > 2.99).all(axis=1))
    solid, repairs = repaired([source(points, np.delete(triangles, top, axis=0))])
    assert repairs["closed-holes"].count == 1
    assert solid.volume == pytest.approx(Manifold.cylinder(3.0, 0.5, 0.5, 32).volume())
    points, triangles = manifold_arrays(Manifold.sphere(1.0, 32))
    half = np.flatnonzero(points[triangles].mean(axis=1)[:, 2] > 0.3)
    issue = refused([source(points, np.delete(triangles, half, axis=0))])
    assert issue.code == "open-boundary" and issue.prim == "/P"
    for words in ("open boundary edges (1 holes) in /P/Geom", "beyond safe repair", "the largest spans",
                  "out of plane", "holes up to 10% are closed", "Close them in the DCC"):
        assert words in issue.message, issue.message


def test_overlapping_shells_are_united_and_cavities_kept(cube):
    points, triangles = cube
    shifted = points + [1.0, 0, 0]
    assert refused([source(points, triangles, "/P/A"), source(shifted, triangles, "/P/B")],
                   repair=False).code == "self-intersection"
    uvs = np.vstack([points[triangles], shifted[triangles]])[:, :, :2].reshape(-1, 2)
    both = source(np.vstack([points, shifted]), np.vstack([triangles, triangles + len(points)]), uvs=uvs)
    solid, repairs = repaired([both])
    assert repairs["unioned-shells"].count == 2 and solid.volume == pytest.approx(3.0)
    # UVs of the union are interpolated on the faces they came from: still the planar projection.
    np.testing.assert_allclose(solid.corner_uvs, solid.positions[solid.triangles][:, :, :2], atol=1e-9)
    cavity = source(points * 0.5, triangles[:, ::-1], "/P/Cavity")  # authored inward: a hollow, kept
    solid, repairs = repaired([source(points, triangles, "/P/A"), cavity])
    assert repairs == {} and solid.volume == pytest.approx(2.0 - 0.25)
    nested = source(points * 0.5, triangles, "/P/Inner")  # authored outward inside another: absorbed
    solid, repairs = repaired([source(points, triangles, "/P/A"), nested])
    assert repairs["unioned-shells"].count == 2 and solid.volume == pytest.approx(2.0)


def test_flat_shells_are_dropped(cube):
    points, triangles = cube
    # A closed shell with no inside: a tetrahedron flattened into a plane.
    sheet = source([[5, 0, 0], [6, 0, 0], [5, 1, 0], [5.3, 0.3, 0]], [[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]],
                   "/P/Card")
    solid, repairs = repaired([source(points, triangles), sheet])
    assert repairs["dropped-flat-shells"].count == 1 and solid.volume == pytest.approx(2.0)
    assert refused([sheet]).code == "zero-volume"


def test_shells_sharing_an_edge_are_split_and_a_fin_is_refused(cube):
    points, triangles = cube
    a, b = triangles[0, :2]
    n = len(points)
    hinged = np.vstack([points, [[0, 3, 0], [0, 3, 1]]])  # a closed tetrahedron hinged on one edge of the box
    faces = np.vstack([triangles, [[a, b, n], [b, a, n + 1], [a, n, n + 1], [b, n + 1, n]]])
    assert refused([source(hinged, faces)], repair=False).code == "non-manifold-edge"
    solid, repairs = repaired([source(hinged, faces)])
    assert repairs["split-non-manifold"].count == 1
    assert "split 1 non-manifold edge (shared by more than two faces" in repairs["split-non-manifold"].message
    tetra = abs(np.linalg.det(hinged[[b, n, n + 1]] - hinged[a])) / 6
    assert solid.volume == pytest.approx(2.0 + tetra)
    # A single face on an edge of the box: three faces there, which no pairing of shells explains.
    issue = refused([source(hinged, np.vstack([triangles, [[a, b, n]]]))])
    assert issue.code == "non-manifold-edge" and "1 non-manifold edges" in issue.message
    assert "1 by an odd number" in issue.message
    # A Moebius strip: no winding makes every edge agree.
    u = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = [np.stack([(1 + s * np.cos(u / 2)) * np.cos(u), (1 + s * np.cos(u / 2)) * np.sin(u),
                      s * np.sin(u / 2)], axis=1) for s in (-0.3, 0.3)]
    strip = np.vstack(ring)
    n = len(u)
    faces = []
    for i in range(n):
        j = (i + 1) % n
        a, b, c, d = i, j if j else n, n + i, (n + j) if j else 0  # the last seam joins the two sides crossed
        faces += [[a, b, c], [b, d, c]]
    assert refused([source(strip, faces)]).code == "non-orientable"


def scene_with_open_sphere(tmp_path, **tags):
    points, triangles = manifold_arrays(Manifold.sphere(1.0, 32))
    near_pole = np.argsort(-points[triangles].mean(axis=1)[:, 2])[:4]
    tmp_path.mkdir(exist_ok=True)
    stage = new_stage(tmp_path / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Ball").GetPrim()
    tag_prim(prop, cellCount=6, groupCount=2)
    for name, value in tags.items():
        prop.CreateAttribute(f"usdfrac:{name}", Sdf.ValueTypeNames.Token).Set(value)
    add_mesh(stage, "/World/Ball/Geom", points, np.delete(triangles, near_pole, axis=0))
    stage.Save()
    return tmp_path / "scene.usda"


def test_strict_from_the_schema_the_api_and_the_cli(tmp_path):
    scene = scene_with_open_sphere(tmp_path)
    report = usdfrac.process(scene, dry_run=True)
    assert report.exit_code == EXIT_OK and report.prims[0].status == "planned"
    assert [(i.severity, i.code) for i in report.all_issues] == [("warning", "closed-holes")]
    assert report.prims[0].parameters["repair"] == "repair"
    strict = usdfrac.process(scene, dry_run=True, strict=True)
    assert strict.exit_code == EXIT_PRIM_FAILED and [i.code for i in strict.all_issues] == ["open-boundary"]
    result = CliRunner().invoke(main, ["process", str(scene), "--dry-run", "--strict"])
    assert result.exit_code == EXIT_PRIM_FAILED and "[open-boundary]" in result.output
    tagged = scene_with_open_sphere(tmp_path / "strict", repair="strict")
    assert usdfrac.process(tagged, dry_run=True).exit_code == EXIT_PRIM_FAILED
    bad = scene_with_open_sphere(tmp_path / "bad", repair="maybe")
    (issue,) = usdfrac.process(bad, dry_run=True).all_issues
    assert issue.code == "bad-parameter" and "usdfrac:repair = 'maybe' is not one of repair, strict" in issue.message


# Real meshes: what each one is, and what repair does with it (README, "What is rejected, and how").
CLOSED = ["cheburashka", "fandisk", "homer", "rocker-arm", "spot"]
REPAIRED = {"stanford-bunny": {"closed-holes": 5},
            "teapot": {"split-non-manifold": 1, "closed-holes": 6, "unioned-shells": 4},
            "suzanne": {"dropped-internal-faces": 2, "split-non-manifold": 2, "closed-holes": 4, "unioned-shells": 3}}
PINCHED = {"cow": 1}  # closed, but two fans of faces meet at one vertex
REFUSED = {"beetle": ("non-manifold-edge", "47 non-manifold edges"),
           "woody": ("open-boundary", "the largest spans 100% of the object's size")}


def real_mesh(name):
    path = mesh_file(name)
    if path is None:
        pytest.skip(f"{name}.obj is neither in tests/data/meshes nor in ../shared/assets/meshes")
    return read_obj(path)


def assert_fractures(solid, cells=8):
    pieces = fracture(solid, sample_sites(solid, cells, seed=0)).pieces
    assert all(piece_to_manifold(p).status() == manifold3d.Error.NoError for p in pieces)
    assert sum(p.volume for p in pieces) == pytest.approx(solid.volume, rel=1e-9)


@pytest.mark.parametrize("name", CLOSED)
def test_closed_real_meshes_need_no_repair(name):
    solid, repairs = repaired([real_mesh(name)])
    assert repairs == {}
    assert_fractures(solid)


@pytest.mark.parametrize("name", sorted(PINCHED))
def test_pinched_real_meshes_are_split(name):
    solid, repairs = repaired([real_mesh(name)])
    assert {code: r.count for code, r in repairs.items()} == {"split-non-manifold": PINCHED[name]}
    assert "where the surface pinches" in repairs["split-non-manifold"].message
    assert_fractures(solid)


@pytest.mark.parametrize("name", sorted(REPAIRED))
def test_real_meshes_repaired_with_a_report(name):
    mesh = real_mesh(name)
    assert refused([mesh], repair=False).code == "open-boundary"
    solid, repairs = repaired([mesh])
    assert {code: r.count for code, r in repairs.items()} == REPAIRED[name]
    assert solid.volume > 0
    assert_fractures(solid)


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_real_meshes_refused_precisely(name):
    code, words = REFUSED[name]
    issue = refused([real_mesh(name)])
    assert issue.code == code and words in issue.message and f"/Prop/{name}" in issue.message, issue.message


@pytest.mark.parametrize("variant, repairs", [("Utah", {"closed-holes", "unioned-shells"}),
                                              ("Fancy", {"unioned-shells"})])
def test_teapot_processes_under_both_model_variants(tmp_path, variant, repairs):
    """Utah: open body, lid, spout and handle; Fancy: closed, but the lid sinks into the body."""
    report = usdfrac.process(teapot_scene(tmp_path, variant))
    assert report.exit_code == EXIT_OK and report.prims[0].status == "done", report.to_json()
    codes = {i.code for i in report.all_issues}
    # (volume-mesh: the Fancy teapot's walls are thinner than the default's volume mesh resolves;
    # tests/test_pipeline.py)
    assert codes - {"subdivision-refined", "missing-texture", "volume-mesh"} == repairs
    textures = [i.message for i in report.all_issues if i.code == "missing-texture"]
    assert any("cardTexture" in m and "does not resolve" in m for m in textures), textures
