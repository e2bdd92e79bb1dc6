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
from hypothesis import HealthCheck, Phase, event, example, given, settings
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


# Two open triangles sharing a vertex: manifold3d 4 raises where 3 returned a Manifold with a bad status.
TWO_OPEN_TRIANGLES = [(np.array([[0, 1, 0], [1, 0, 0], *[[0, 0, 0]] * 5, [0, 0, 1], *[[0, 0, 0]] * 5, [0, 0, 4], [1, 0, 1]],
                                dtype=np.float64), np.array([[0, 1, 7], [0, 2, 14]]))]


@settings(FUZZ, max_examples=max(1, EXAMPLES // 4))
@given(parts=soups(), repair=st.booleans())
@example(parts=TWO_OPEN_TRIANGLES, repair=True)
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


# Hostile layer graphs and damaged caches (issue 14): whatever the graph, the attribute types, the output paths
# and the state of the cache, usdfrac.process either refuses up front (InputError, nothing written) or runs with
# a known outcome per prim; no input layer's bytes ever change and nothing is left half-written.

BAD_VALUES = [
    ("usdfrac:density", Sdf.ValueTypeNames.String, "heavy"), ("usdfrac:seeds", Sdf.ValueTypeNames.String, "0"),
    ("usdfrac:cellCount", Sdf.ValueTypeNames.Float, 6.0), ("usdfrac:seeds", Sdf.ValueTypeNames.Int64Array, [2**40]),
    ("usdfrac:strength", Sdf.ValueTypeNames.Double, float("nan")), ("usdfrac:groupCount", Sdf.ValueTypeNames.Bool, 1),
    ("usdfrac:clustering", Sdf.ValueTypeNames.Int, 2), ("usdfrac:seeds", Sdf.ValueTypeNames.FloatArray, [0.5]),
]
CORRUPTIONS = ["none", "flip", "zero", "truncate", "swap", "record"]


@st.composite
def layer_graphs(draw):
    """Up to four layers below a root: each a sublayer, reference or payload of an earlier one; one may be a FIFO;
    the output, the report or the payload folder may point into the graph."""
    count = draw(st.integers(1, 4))
    arcs = [(draw(st.integers(0, i)), draw(st.sampled_from(["sublayer", "reference", "payload"])))
            for i in range(count)]
    fifo = draw(st.sampled_from([None] * 2 * count + list(range(1, count + 1))))
    output = draw(st.sampled_from(["fresh"] * 4 + ["layer", "report-on-layer", "payloads-hold-layer", "usdz"]))
    target = draw(st.integers(0, count))
    bad = draw(st.sampled_from([None] + list(range(len(BAD_VALUES)))))
    corruption = draw(st.sampled_from(CORRUPTIONS))
    return arcs, fifo, output, target, bad, corruption


def _write_graph(folder, arcs, fifo, bad):
    """Layers written with Sdf (a stage would compose a FIFO, and hang); the root holds two tagged cubes."""
    points, triangles = manifold_arrays(Manifold.cube([1, 1, 1], center=True))
    names = ["scene.usda"] + [f"layer_{i}.usda" for i in range(1, len(arcs) + 1)]
    layers = {}
    for i, name in enumerate(names):
        if i == fifo:
            os.mkfifo(folder / name)
            continue
        layers[i] = Sdf.Layer.CreateNew(str(folder / name))
    stage = new_stage()
    for j, name in enumerate(("A", "B")):
        prop = UsdGeom.Xform.Define(stage, f"/World/{name}").GetPrim()
        tag_prim(prop, cellCount=4, groupCount=2, clustering="kmeans")
        add_mesh(stage, f"/World/{name}/Geom", points * (1 + 0.5 * j), triangles, uvs=False)
    layers[0].TransferContent(stage.GetRootLayer())
    if bad is not None:
        name, type_name, value = BAD_VALUES[bad]
        spec = layers[0].GetPrimAtPath("/World/A")
        if name in spec.attributes:
            spec.RemoveProperty(spec.attributes[name])
        Sdf.AttributeSpec(spec, name, type_name).default = value
    for child, (parent, arc) in enumerate(arcs, start=1):
        if parent not in layers:
            continue
        path = f"./{names[child]}"
        if arc == "sublayer":
            layers[parent].subLayerPaths.append(path)
        else:
            spec = Sdf.CreatePrimInLayer(layers[parent], f"/Arc_{child}")
            spec.specifier = Sdf.SpecifierDef
            items = spec.referenceList if arc == "reference" else spec.payloadList
            items.Prepend(Sdf.Reference(path) if arc == "reference" else Sdf.Payload(path))
    for layer in layers.values():
        layer.Save()
    return [folder / name for name in names]


def _corrupt(folder, corruption):
    payloads = sorted((folder / "scene.fractured_payloads").glob("*.usdc"))
    if corruption == "none" or not payloads:
        return
    first = payloads[0]
    data = bytearray(first.read_bytes())
    if corruption == "flip":
        data[len(data) // 3] ^= 0x5A
    elif corruption == "zero":
        data[64:256] = bytes(192)
    elif corruption == "truncate":
        data = data[: len(data) // 2]
    elif corruption == "swap" and len(payloads) > 1:
        data = bytearray(payloads[1].read_bytes())
    elif corruption == "record":
        layer = Sdf.Layer.OpenAsAnonymous(str(first))
        layer.customLayerData = {"usdfrac": {"contentHash": 3, "groups": "many", "pieces": -1}}
        layer.Export(str(folder / "forged.usdc"))
        data = bytearray((folder / "forged.usdc").read_bytes())
        (folder / "forged.usdc").unlink()
    first.write_bytes(bytes(data))


@settings(FUZZ, max_examples=max(1, EXAMPLES // 20))
@given(graph=layer_graphs())
def test_hostile_layer_graphs_and_damaged_caches(tmp_path_factory, graph):
    from usdfrac.report import InputError

    arcs, fifo, output, target, bad, corruption = graph
    folder = tmp_path_factory.mktemp("graph")
    paths = _write_graph(folder, arcs, fifo, bad)
    scene = paths[0]
    layer_files = [p for p in paths if p.is_file()]
    aimed = paths[target]
    options = {"fresh": {}, "layer": {"output": aimed}, "report-on-layer": {"report_path": aimed},
               "payloads-hold-layer": {"output": folder / "layer.usda"}, "usdz": {"output": folder / "x.usdz"}}
    if output == "payloads-hold-layer":
        (folder / "layer_payloads").symlink_to(folder)
    kwargs = options[output]
    before = {p: p.read_bytes() for p in layer_files}
    reachable = {0}
    for child, (parent, _) in enumerate(arcs, start=1):
        if parent in reachable and parent != fifo:
            reachable.add(child)
    for run in range(2):  # the second run meets the cache, damaged or not
        try:
            report = usdfrac.process(scene, **kwargs)
        except InputError as error:
            event("refused: FIFO" if "FIFO" in str(error) else "refused: output")
            assert output != "fresh" or fifo in reachable, error
            break
        assert output == "fresh" and fifo not in reachable, kwargs
        assert report.exit_code in (0, 1), report.to_json()
        assert "internal-error" not in {i.code for i in report.all_issues}, report.to_json()
        if bad is not None:
            assert {r.prim: r.status for r in report.prims}["/World/A"] == "failed"
        event(f"run {run}: exit {report.exit_code}" + (f", cache {corruption}" if run else ""))
        if run == 0:
            _corrupt(folder, corruption)
        else:  # what the output layer uses is what it recorded: no damaged payload was served from the cache
            from usdfrac.author import recorded_payloads
            from usdfrac.report import sha256_file

            for path, digest in recorded_payloads(folder / "scene.fractured.usda").items():
                assert sha256_file(path) == digest, (path, corruption)
    assert {p: p.read_bytes() for p in layer_files} == before
    for path in folder.rglob("*"):
        assert ".tmp" not in path.name, path
