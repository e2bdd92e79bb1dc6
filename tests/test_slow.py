"""Slow checks, run in CI by `make test-slow`: a large fracture's invariants, the benchmarks' smoke runs,
every closed real mesh of the shared asset collection through `usdfrac process`, and the installed packages' own
USD test assets through inspect, tag and process."""
import subprocess
import sys

import numpy as np
import pytest
from manifold3d import Error, Manifold

from usdfrac.fracture import fracture, piece_to_manifold, sample_sites
from usdfrac.solid import Solid

from usd_helpers import ROOT, manifold_arrays

pytestmark = pytest.mark.slow
SHARED_MESHES = ROOT.parent / "shared" / "assets" / "meshes"


def test_large_fracture_keeps_its_invariants():
    """1,024 cells of a 200k-triangle sphere, as in the benchmark."""
    points, triangles = manifold_arrays(Manifold.sphere(1.0, 632))
    assert len(triangles) > 190_000
    solid = Solid(points, triangles)
    result = fracture(solid, sample_sites(solid, 1024, seed=0))
    assert len(result.pieces) >= 1024
    assert all(piece_to_manifold(p).status() == Error.NoError for p in result.pieces)
    assert sum(p.volume for p in result.pieces) == pytest.approx(solid.volume, rel=1e-9)
    assert (result.contacts.area > 0).all() and (result.contacts.pairs[:, 0] < result.contacts.pairs[:, 1]).all()


@pytest.mark.parametrize("script", ["fracture.py --quick", "cluster.py --repeats 1"])
def test_benchmarks_run_and_print_ratios(script):
    name, *args = script.split()
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / name), *args], capture_output=True, text=True,
                         timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "MiB" in run.stdout  # peak memory is reported next to the times


@pytest.mark.skipif(not SHARED_MESHES.is_dir(), reason="../shared/assets is not beside this clone")
@pytest.mark.parametrize("name", ["cheburashka", "cow", "fandisk", "homer", "rocker-arm", "spot"])
def test_closed_real_meshes_process(tmp_path, name):
    from click.testing import CliRunner

    from usdfrac.cli import main

    from pxr import UsdGeom, Vt
    from objfile import read_obj
    from usd_helpers import new_stage, tag_prim

    # Our own OBJ reader: trimesh would load spot's texture and need Pillow, which usdfrac does not depend on.
    source = read_obj(SHARED_MESHES / f"{name}.obj")
    stage = new_stage(tmp_path / "scene.usda")
    prop = UsdGeom.Xform.Define(stage, "/World/Prop").GetPrim()
    tag_prim(prop, cellCount=128, groupCount=6, seeds=[0, 1])
    mesh = UsdGeom.Mesh.Define(stage, "/World/Prop/Geom")
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(source.points.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(source.face_counts.astype(np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(source.face_indices.astype(np.int32)))
    stage.Save()
    result = CliRunner().invoke(main, ["process", str(tmp_path / "scene.usda"), "--report", str(tmp_path / "r.json")])
    assert result.exit_code == 0, result.output


def test_the_weak_spot_checks_tell_a_cut_at_the_weak_spot_from_one_elsewhere():
    """samples/weak_spots.py (the issue's weak-spot check, run on the shipped model for the model card): a cut at
    the neck and legs apart from the top pass; a cut across a bulb and legs glued to the top fail."""
    sys.path.insert(0, str(ROOT / "samples"))
    import weak_spots as W

    glass = W.cut_fracture(W.hourglass, 0)
    y = np.array([p.centroid[1] for p in glass.pieces])
    assert W.cut_at_neck(glass, (y > W.NECK_Y).astype(int))
    assert not W.cut_at_neck(glass, (y > 26).astype(int)) and not W.cut_at_neck(glass, np.zeros(len(y), int))
    assert W.pass_rate("hourglass", "kmeans") == 1.0  # k-means halves a symmetric hourglass at its waist

    table = W.cut_fracture(W.table, 0)
    centroid = np.array([p.centroid for p in table.pieces])
    top_of_piece = np.array([p.positions[:, 1].max() for p in table.pieces])
    legs = 1 + (centroid[:, 0] > 0) + 2 * (centroid[:, 2] > 0)
    apart = np.where(top_of_piece > W.TABLE_UNDERSIDE_Y + 1e-3, 0, legs)  # straddling cells stay with the top
    assert W.legs_off_the_top(table, apart)
    assert not W.legs_off_the_top(table, legs)  # each leg glued to a corner of the top
    one_leg_on = np.where((legs == 1) & (centroid[:, 1] < 20), 0, apart)  # a leg's foot in the top's group
    assert not W.legs_off_the_top(table, one_leg_on)


def test_the_bottle_and_cup_checks_tell_the_weak_spot_from_elsewhere():
    """samples/weak_spots.py: a bottle cut across its neck passes, across its body fails; a cup whose handle is a
    group of its own passes, one whose handle stays with the wall fails."""
    sys.path.insert(0, str(ROOT / "samples"))
    import weak_spots as W

    bottle = W.cut_fracture(W.bottle, 0)
    y = np.array([p.centroid[1] for p in bottle.pieces])
    assert W.cut_at_bottle_neck(bottle, (y > 27).astype(int))
    assert not W.cut_at_bottle_neck(bottle, (y > 10).astype(int))

    cup = W.cut_fracture(W.sturdy_mug, 0)
    outside = np.array([np.hypot(p.positions[:, 0], p.positions[:, 2]).min() >= W.MUG_RADIUS - 1e-3
                        for p in cup.pieces])
    height = np.array([p.centroid[1] for p in cup.pieces])
    assert W.handle_off_the_cup(cup, np.where(outside, 2, (height > 6).astype(int)))
    assert not W.handle_off_the_cup(cup, (height > 6).astype(int))  # each half of the handle stays with the wall


def test_the_installed_packages_test_assets_get_an_answer_never_a_traceback(tmp_path):
    """Newton's, Warp's and the asset validator's own 248 USD test assets (malformed layers, placeholder meshes,
    negative scales, tet meshes, articulations), as samples/test_asset_survey.py runs them (~6 min on 2 cores):
    inspect, tag and process give every file an exit code and a message; none hits an internal error (exit 3) or
    prints a traceback, and some fracture."""
    import json

    pytest.importorskip("newton")
    pytest.importorskip("omni.capabilities")
    run = subprocess.run([sys.executable, str(ROOT / "samples" / "test_asset_survey.py"), str(tmp_path)],
                         capture_output=True, text=True, timeout=1800, cwd=ROOT / "samples")
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert run.returncode == 0 and summary["internal errors or tracebacks"] == 0, run.stdout[-3000:]
    assert summary["files"] > 200 and summary["fractured"] > 30
