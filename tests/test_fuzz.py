"""Fuzzing extraction, repair and fracture with hypothesis: random solids with random defects, random
triangle soups, degenerate faces, NaN and infinite points, tiny to huge scales, random parameters.

The property: a mesh is either refused with a PrimError (a known code, a message) or becomes a valid
solid whose pieces are valid manifolds with volumes summing to the solid's; nothing else is raised,
nothing hangs, and a whole run writes no half-written file. Derandomized, so CI sees the same cases
every time; USDFRAC_FUZZ_EXAMPLES=5000 USDFRAC_FUZZ_RANDOM=1 explores further.
"""
import os
from datetime import timedelta

import manifold3d
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, event, given, settings
from hypothesis import strategies as st
from manifold3d import Manifold
from pxr import Sdf, UsdGeom

import usdfrac
from usdfrac.discover import SourceMesh
from usdfrac.extract import extract
from usdfrac.fracture import fracture, piece_to_manifold, sample_sites
from usdfrac.report import PrimError

from usd_helpers import add_mesh, manifold_arrays, new_stage, tag_prim

EXAMPLES = int(os.environ.get("USDFRAC_FUZZ_EXAMPLES", "600"))
FUZZ = settings(max_examples=EXAMPLES, derandomize=not os.environ.get("USDFRAC_FUZZ_RANDOM"), database=None,
                deadline=timedelta(seconds=30),  # a hang, not a slow case on a loaded machine
                phases=[Phase.explicit, Phase.reuse, Phase.generate, Phase.shrink],
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# Every code extraction may refuse a mesh with (README, "What is rejected, and how").
REFUSALS = {"open-boundary", "non-manifold-edge", "inconsistent-winding", "inside-out", "zero-volume",
            "self-intersection", "non-finite-points", "bad-topology", "empty-mesh", "not-manifold", "non-orientable"}

BASES = {
    "cube": lambda: Manifold.cube([1, 1, 1], center=True),
    "sphere": lambda: Manifold.sphere(0.6, 24),
    "cylinder": lambda: Manifold.cylinder(1.0, 0.4, 0.2, 8),
    "tetrahedron": lambda: Manifold.tetrahedron(),
    "ring": lambda: Manifold.cylinder(0.3, 0.6, 0.6, 12) - Manifold.cylinder(0.3, 0.3, 0.3, 12),
}
# Repairable defects are drawn more often than the ones that are always refused (nan, inf).
DEFECTS = ["drop", "drop", "flip", "flip", "duplicate", "split", "crack", "crack", "collapse", "overlap", "overlap",
           "reverse", "sheet", "nan", "inf"]


@st.composite
def solids_with_defects(draw):
    """A small closed solid, stretched, scaled and moved, with up to three random defects."""
    points, triangles = manifold_arrays(BASES[draw(st.sampled_from(sorted(BASES)))]())
    scale = 10.0 ** draw(st.floats(-8, 8))
    stretch = np.array(draw(st.lists(st.floats(0.05, 20), min_size=3, max_size=3)))
    offset = np.array(draw(st.lists(st.floats(-100, 100), min_size=3, max_size=3)))
    points = (points * stretch + offset) * scale
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    meshes = []
    # Non-finite points last, so the other defects work on finite numbers.
    for defect in sorted(draw(st.lists(st.sampled_from(DEFECTS), max_size=3)), key=lambda d: d in ("nan", "inf")):
        t = len(triangles)
        if t == 0:
            break
        pick = rng.choice(t, size=min(t, int(rng.integers(1, 4))), replace=False)
        if defect == "drop":  # a few faces around one face: a small hole on a fine mesh, a large one on a coarse
            centres = points[triangles].mean(axis=1)
            near = np.argsort(np.linalg.norm(centres - centres[pick[0]], axis=1))[: int(rng.integers(1, 6))]
            triangles = np.delete(triangles, near, axis=0)
        elif defect == "flip":
            triangles[pick] = triangles[pick, ::-1]
        elif defect == "duplicate":
            triangles = np.vstack([triangles, triangles[pick]])
        elif defect == "reverse":
            triangles = triangles[:, ::-1].copy()
        elif defect == "collapse":
            triangles = np.vstack([triangles, [[triangles[0, 0], triangles[0, 0], triangles[0, 1]]]])
        elif defect in ("split", "crack"):  # a triangle soup, its vertices apart by nothing or by a crack
            soup = points[triangles].reshape(-1, 3)
            noise = 0.0 if defect == "split" else float(rng.choice([1e-9, 1e-5, 1e-3]))
            span = np.ptp(soup, axis=0).max() if len(soup) else 1.0
            points = soup + rng.normal(0, noise * span, soup.shape)
            triangles = np.arange(len(soup)).reshape(-1, 3)
        elif defect == "overlap":
            meshes.append((points + np.ptp(points, axis=0) * rng.uniform(-0.6, 0.6, 3), triangles.copy()))
        elif defect in ("nan", "inf") and len(points):
            points = points.copy()
            points[rng.integers(len(points)), rng.integers(3)] = np.nan if defect == "nan" else np.inf
        elif defect == "sheet":
            meshes.append((points[:3] + 1e-3 * scale, np.array([[0, 1, 2], [0, 2, 1]])))
    return [(points, triangles)] + meshes


@st.composite
def soups(draw):
    """Random points and random faces: mostly garbage, sometimes closed by chance."""
    n = draw(st.integers(3, 24))
    points = np.array(draw(st.lists(st.tuples(*[st.floats(-10, 10)] * 3), min_size=n, max_size=n)))
    faces = draw(st.lists(st.tuples(*[st.integers(0, n - 1)] * 3), min_size=1, max_size=40))
    return [(points * 10.0 ** draw(st.floats(-5, 5)), np.array(faces))]


def source_meshes(parts, scheme="none"):
    return [SourceMesh(f"/Fuzz/Geom_{i}", np.asarray(p, float), np.full(len(t), 3), np.asarray(t).ravel(), False,
                       scheme) for i, (p, t) in enumerate(parts)]


def check(parts, *, repair: bool, cells: int, seed: int, scheme: str = "none") -> str:
    """What became of the mesh: "clean", "repaired" or "refused: <code>" (hypothesis counts them)."""
    try:
        solid, repairs = extract(source_meshes(parts, scheme), prim="/Fuzz", repair=repair)
    except PrimError as error:
        assert error.issue.code in REFUSALS and error.issue.prim == "/Fuzz" and error.issue.message, error.issue
        return f"refused: {error.issue.code}"
    assert np.isfinite(solid.positions).all() and solid.volume > 0
    assert piece_to_manifold(solid).status() == manifold3d.Error.NoError
    assert all(r.count > 0 and r.message for r in repairs)
    if not repair:
        assert {r.code for r in repairs} <= {"subdivision-refined", "subdivision-cage"}
    result = fracture(solid, sample_sites(solid, cells, seed=seed))
    for piece in result.pieces:
        assert piece_to_manifold(piece).status() == manifold3d.Error.NoError and piece.volume > 0
    # manifold3d's volume, not Solid.volume: far from the origin the latter loses digits to cancellation.
    assert sum(p.volume for p in result.pieces) == pytest.approx(piece_to_manifold(solid).volume(), rel=1e-6)
    return "repaired" if repairs else "clean"


@FUZZ
@given(parts=solids_with_defects(), repair=st.booleans(), cells=st.integers(1, 8), seed=st.integers(0, 99),
       scheme=st.sampled_from(["none", "none", "catmullClark"]))
def test_solids_with_defects(parts, repair, cells, seed, scheme):
    event(check(parts, repair=repair, cells=cells, seed=seed, scheme=scheme))


@settings(FUZZ, max_examples=max(1, EXAMPLES // 4))
@given(parts=soups(), repair=st.booleans())
def test_random_soups(parts, repair):
    event(check(parts, repair=repair, cells=3, seed=0))


@settings(FUZZ, max_examples=max(1, EXAMPLES // 10))
@given(parts=solids_with_defects(), cells=st.integers(0, 10), groups=st.integers(0, 6),
       clustering=st.sampled_from(["kmeans", "voronoi", "magic"]), repair=st.sampled_from(["repair", "strict", ""]))
def test_whole_runs_write_nothing_half_written(tmp_path_factory, parts, cells, groups, clustering, repair):
    """Random meshes and random parameters through usdfrac.process: a known outcome per prim, never an
    internal error, no temporary file left, every written layer readable."""
    folder = tmp_path_factory.mktemp("run")
    stage = new_stage(folder / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=cells, groupCount=groups, clustering=clustering)
    if repair:
        prop.CreateAttribute("usdfrac:repair", Sdf.ValueTypeNames.Token).Set(repair)
    for i, (points, triangles) in enumerate(parts):
        if np.isfinite(points).all() and np.abs(points).max(initial=0) < 1e30:  # float32 in USD
            add_mesh(stage, f"/World/Prop/Geom_{i}", points, triangles, uvs=i == 0)
    stage.Save()
    report = usdfrac.process(folder / "scene.usda")
    assert report.exit_code in (0, 1), report.to_json()
    assert "internal-error" not in {i.code for i in report.all_issues}, report.to_json()
    for path in folder.rglob("*"):
        assert ".tmp" not in path.name, path
        if path.suffix in (".usda", ".usdc"):
            assert Sdf.Layer.OpenAsAnonymous(str(path)) is not None, path
