"""A generated asset library for batch runs: FILES scenes in nested folders, PROPS tagged props each.

Every prop is a different solid (a box, a cylinder or a rounded box of its own size), so no two
props share a cache entry. Small, few cells and kmeans clustering by default, so a run is quick.

    python samples/library.py --out build/library --files 10 --props 5
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from manifold3d import Manifold


def prop_solid(file_index: int, prop_index: int, *, segments: int = 48) -> Manifold:
    """A box with a ball, a capsule-like cylinder or a sphere; `segments` sets the mesh resolution."""
    size = 1.0 + 0.07 * file_index + 0.013 * prop_index
    kind = (file_index + prop_index) % 3
    if kind == 0:
        return Manifold.cube([size, 0.6 * size, 0.4 * size], center=True) + Manifold.sphere(0.3 * size, segments)
    if kind == 1:
        return (Manifold.cylinder(size, 0.3 * size, 0.3 * size, segments, center=True)
                + Manifold.sphere(0.3 * size, segments).translate([0, 0, 0.5 * size]))
    return Manifold.sphere(0.5 * size, segments)


def scene_path(folder: Path, file_index: int) -> Path:
    """Files spread over a small tree: props_00.usdc, set_1/props_01.usdc, set_2/props_02.usdc, ... (binary
    layers, as geometry usually is)."""
    sub = f"set_{file_index % 3}" if file_index % 3 else "."
    return folder / sub / f"props_{file_index:02d}.usdc"


def write_scene(path: Path, file_index: int, *, props: int, cells: int, groups: int, seeds=(0,),
                clustering: str = "kmeans", segments: int = 48) -> Path:
    import usdfrac  # noqa: F401  (registers the schema before the stage is created)
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    for index in range(props):
        solid = prop_solid(file_index, index, segments=segments).to_mesh64()
        points = np.asarray(solid.vert_properties)[:, :3]
        triangles = np.asarray(solid.tri_verts, dtype=np.int64)
        prop = UsdGeom.Xform.Define(stage, f"/World/Prop_{index:02d}")
        prop.AddTranslateOp().Set(Gf.Vec3d(3.0 * index, 0, 0))
        prim = prop.GetPrim()
        prim.ApplyAPI("UsdFracFractureAPI")
        prim.CreateAttribute("usdfrac:cellCount", Sdf.ValueTypeNames.Int).Set(cells)
        prim.CreateAttribute("usdfrac:groupCount", Sdf.ValueTypeNames.Int).Set(groups)
        prim.CreateAttribute("usdfrac:seeds", Sdf.ValueTypeNames.IntArray).Set(Vt.IntArray(list(seeds)))
        prim.CreateAttribute("usdfrac:clustering", Sdf.ValueTypeNames.Token).Set(clustering)
        mesh = UsdGeom.Mesh.Define(stage, f"/World/Prop_{index:02d}/Geom")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(triangles)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(triangles.astype(np.int32).ravel()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    stage.GetRootLayer().Export(str(temporary))
    os.replace(temporary, path)
    return path


def build_library(folder: Path, *, files: int = 10, props: int = 5, cells: int = 8, groups: int = 2,
                  seeds=(0,), clustering: str = "kmeans", segments: int = 48) -> list[Path]:
    return [write_scene(scene_path(folder, i), i, props=props, cells=cells, groups=groups, seeds=seeds,
                        clustering=clustering, segments=segments) for i in range(files)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("build/library"))
    parser.add_argument("--files", type=int, default=10)
    parser.add_argument("--props", type=int, default=5)
    parser.add_argument("--cells", type=int, default=8)
    parser.add_argument("--segments", type=int, default=48, help="Circular segments of the props' curves.")
    args = parser.parse_args()
    for path in build_library(args.out, files=args.files, props=args.props, cells=args.cells,
                              segments=args.segments):
        print(path)


if __name__ == "__main__":
    main()
