"""Build the sample props with obvious weak spots and write them, tagged, into a USD scene.

Each sample is a function returning a manifold3d.Manifold (like manifold3d's own examples);
`build_scene` writes them all into one stage; the tests check their invariants (volume, genus).
Sizes are in centimetres (metersPerUnit = 0.01), Y up, like many game assets.

    python samples/build_samples.py --out samples/props.usda
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from manifold3d import CrossSection, Manifold

SEGMENTS = 32  # circular segments: enough for round shapes, few triangles for quick tests


def hourglass() -> Manifold:
    """Two bulbs joined by a thin neck (radius 1.5 against 10): it should break at the neck."""
    profile = [(0, 0), (9, 0), (10, 4), (8, 10), (3, 14), (1.5, 16), (3, 18), (8, 22), (10, 28), (9, 32), (0, 32)]
    return CrossSection([profile]).revolve(SEGMENTS).rotate([-90, 0, 0])  # axis along +Y


def table() -> Manifold:
    """A top on four thin legs: the legs should come off."""
    top = Manifold.cube([60, 4, 40]).translate([-30, 40, -20])
    leg = Manifold.cylinder(40, 2, 2, SEGMENTS).rotate([-90, 0, 0])
    legs = [leg.translate([x, 0, z]) for x in (-26, 26) for z in (-16, 16)]
    return Manifold.batch_boolean([top, *legs], _add())


def mug(wall: float = 0.8, tube: float = 0.9) -> Manifold:
    """A cup with a handle: outer radius 5, height 12, a `wall` thick side, the handle a torus of tube radius
    `tube` joined to the wall at two roots. At the defaults (the sample scene's mug) the wall is the weak spot
    (see `sturdy_mug`)."""
    inner = 5 - wall
    body = Manifold.cylinder(12, 5, 5, SEGMENTS) - Manifold.cylinder(12, inner, inner, SEGMENTS).translate([0, 0, 1])
    ring = CrossSection.circle(tube, 16).translate([3.5, 0]).revolve(SEGMENTS)  # a torus
    inside = 5 - wall / 2  # the handle ends half-way into the wall
    handle = (ring.rotate([90, 0, 0]).translate([5.5, 0, 6]) - Manifold.cylinder(12, inside, inside, SEGMENTS))
    return (body + handle).rotate([-90, 0, 0])


def sturdy_mug() -> Manifold:
    """A mug whose handle is the weak spot: a 1.4 cm wall and a handle tube 1.2 cm across (the sample mug's wall
    is 0.8 cm and its tube 1.8 cm across, so it breaks through the wall). Not in SAMPLES: samples/weak_spots.py
    cuts it on its own."""
    return mug(wall=1.4, tube=0.6)


def bottle() -> Manifold:
    """A wine bottle: a body of radius 4 and a neck of radius 1.2 (y = 24 to 31.5, then a lip): it should break at
    the neck. (Not in SAMPLES: the sample scene keeps its four props; samples/weak_spots.py cuts it on its own.)"""
    profile = [(0, 0), (4, 0), (4, 18), (3.2, 21), (1.3, 24), (1.2, 31.5), (1.5, 31.5), (1.5, 32.5), (0, 32.5)]
    return CrossSection([profile]).revolve(SEGMENTS).rotate([-90, 0, 0])  # axis along +Y


def creature() -> Manifold:
    """A four-legged animal with a thin neck: legs and head are weak spots."""
    body = Manifold.sphere(1, SEGMENTS).scale([14, 7, 7]).translate([0, 18, 0])
    leg = Manifold.cylinder(14, 1.8, 1.5, SEGMENTS).rotate([90, 0, 0]).translate([0, 14, 0])
    legs = [leg.translate([x, 0, z]) for x in (-8, 8) for z in (-4, 4)]
    neck = Manifold.cylinder(12, 1.6, 1.4, SEGMENTS).rotate([-90, 0, 0]).rotate([0, 0, -40]).translate([11, 20, 0])
    head = Manifold.sphere(4, SEGMENTS).translate([19.5, 30, 0])
    return Manifold.batch_boolean([body, *legs, neck, head], _add())


def _add():
    from manifold3d import OpType

    return OpType.Add


SAMPLES = {"Hourglass": hourglass, "Table": table, "Mug": mug, "Creature": creature}


def box_uvs(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(t, 3, 2) per-corner UVs by projecting each face on the axis plane it faces most."""
    a, b, c = (points[triangles[:, k]] for k in range(3))
    axis = np.abs(np.cross(b - a, c - a)).argmax(axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # the two other axes
    corners = points[triangles]  # (t, 3, 3)
    size = np.ptp(points, axis=0).max()
    return np.take_along_axis(corners, keep[:, None, :].repeat(3, axis=1), axis=2) / size


def build_scene(path: Path, *, cell_count: int = 64, group_count: int = 8, seeds=(0, 1),
                clustering: str | None = None) -> Path:
    """Write all samples side by side under /World, each tagged with UsdFracFractureAPI (with `clustering`
    authored when given, else the schema's fallback)."""
    import usdfrac  # noqa: F401  (registers the schema before the stage is created)
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    for index, (name, build) in enumerate(SAMPLES.items()):
        solid = build().to_mesh64()
        points = np.asarray(solid.vert_properties)[:, :3]
        triangles = np.asarray(solid.tri_verts, dtype=np.int64)
        prop = UsdGeom.Xform.Define(stage, f"/World/{name}")
        prop.AddTranslateOp().Set(Gf.Vec3d(index * 80.0, 0, 0))
        Usd.ModelAPI(prop.GetPrim()).SetKind("component")
        prop.GetPrim().ApplyAPI("UsdFracFractureAPI")
        prop.GetPrim().CreateAttribute("usdfrac:cellCount", Sdf.ValueTypeNames.Int).Set(cell_count)
        prop.GetPrim().CreateAttribute("usdfrac:groupCount", Sdf.ValueTypeNames.Int).Set(group_count)
        prop.GetPrim().CreateAttribute("usdfrac:seeds", Sdf.ValueTypeNames.IntArray).Set(Vt.IntArray(list(seeds)))
        if clustering is not None:
            prop.GetPrim().CreateAttribute("usdfrac:clustering", Sdf.ValueTypeNames.Token).Set(clustering)
        mesh = UsdGeom.Mesh.Define(stage, f"/World/{name}/Geom")
        # The mug is authored leftHanded with an offset, as real assets often are.
        left_handed = name == "Mug"
        faces = triangles[:, ::-1] if left_handed else triangles
        if left_handed:
            mesh.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
            mesh.AddTranslateOp().Set(Gf.Vec3d(0, 2, 0))
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(faces)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.astype(np.int32).ravel()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(0), points.max(0)]).astype(np.float32)))
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.faceVarying)
        st.Set(Vt.Vec2fArray.FromNumpy(box_uvs(points, faces).reshape(-1, 2).astype(np.float32)))
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    stage.GetRootLayer().Export(str(temporary))
    os.replace(temporary, path)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("props.usda"))
    args = parser.parse_args()
    print(f"wrote {build_scene(args.out)}")


if __name__ == "__main__":
    main()
