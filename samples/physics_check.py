"""Check a fractured scene's physics output: collider overlap between fragments, collider fit, dust.

For every tagged prop and seed variant of a `usdfrac process` output, reads the authored colliders
(the guide-purpose hull Meshes under each Group's Collision scope), intersects every pair of hulls of
different fragments with manifold3d and sums the intersection volumes, as a share of the object's
volume; also the hulls' total volume against the object's (how closely they follow it), the joint
count and the dust counts the payload records.

    python samples/physics_check.py build/props.fractured.usda     # prints a Markdown table
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from manifold3d import Manifold


@dataclass(frozen=True)
class VariantCheck:
    prim: str
    variant: str
    groups: int
    joints: int
    hulls: int
    object_volume: float  # the fragments' render meshes together, stage units^3
    overlap: float  # summed hull intersections between different fragments / object volume
    hull_excess: float  # summed hull volume / object volume - 1
    merged_groups: int
    dropped_bonds: int
    folded_bonds: int


def mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """Points and triangles of a triangulated UsdGeom.Mesh, in its own frame."""
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    return points, np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64).reshape(-1, 3)


def closed_volume(points: np.ndarray, triangles: np.ndarray) -> float:
    a, b, c = (points[triangles[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def fragment_colliders(fracture_prim) -> list[list[Manifold]]:
    """Per Group body under `fracture_prim`, its hull colliders as manifolds (the group frames are the identity)."""
    from pxr import UsdGeom, UsdPhysics

    bodies = [c for c in fracture_prim.GetChildren() if c.HasAPI(UsdPhysics.RigidBodyAPI)]
    colliders = []
    for body in bodies:
        hulls = []
        for prim in body.GetChild("Collision").GetChildren():
            if prim.HasAPI(UsdPhysics.CollisionAPI):
                points, _ = mesh_arrays(UsdGeom.Mesh(prim))
                hulls.append(Manifold.hull_points(points))
        colliders.append(hulls)
    return colliders


def render_meshes(body) -> list:
    """The default-purpose Meshes under a body (the render mesh, or the fine pieces at levels = 2)."""
    from pxr import Usd, UsdGeom

    return [UsdGeom.Mesh(p) for p in Usd.PrimRange(body) if p.IsA(UsdGeom.Mesh)
            and UsdGeom.Imageable(p).GetPurposeAttr().Get() == UsdGeom.Tokens.default_]


def overlap_volume(colliders: list[list[Manifold]]) -> float:
    """Summed intersection volume of every pair of hulls that belong to different fragments."""
    boxes = [[np.asarray(h.bounding_box()).reshape(2, 3) for h in hulls] for hulls in colliders]
    total = 0.0
    for g, hulls in enumerate(colliders):
        for h, hull in enumerate(hulls):
            lo, hi = boxes[g][h]
            for other in range(g + 1, len(colliders)):
                for k, candidate in enumerate(colliders[other]):
                    lo2, hi2 = boxes[other][k]
                    if (lo < hi2).all() and (lo2 < hi).all():
                        total += (hull ^ candidate).volume()
    return total


def check_variant(stage, prim_path: str, variant: str) -> VariantCheck:
    from pxr import UsdPhysics

    prim = stage.GetPrimAtPath(prim_path)
    prim.GetVariantSets().SetSelection("fracture", variant)
    fracture = prim.GetChild("Fracture")
    bodies = [c for c in fracture.GetChildren() if c.HasAPI(UsdPhysics.RigidBodyAPI)]
    volume = sum(closed_volume(*mesh_arrays(m)) for body in bodies for m in render_meshes(body))
    colliders = fragment_colliders(fracture)
    hull_volume = sum(h.volume() for hulls in colliders for h in hulls)
    joints = [p for p in fracture.GetChild("Bonds").GetChildren() if p.IsA(UsdPhysics.FixedJoint)]
    payload = fracture.GetPrimStack()[-1].layer  # the weakest opinion: the payload layer, which holds the record
    dust = dict(dict(payload.customLayerData or {}).get("usdfrac", {}).get("dust", {}))
    return VariantCheck(prim_path, variant, len(bodies), len(joints), sum(len(h) for h in colliders), volume,
                        overlap_volume(colliders) / volume, hull_volume / volume - 1,
                        int(dust.get("mergedGroups", 0)), int(dust.get("droppedBonds", 0)),
                        int(dust.get("foldedBonds", 0)))


def check_scene(path: str | Path) -> list[VariantCheck]:
    import usdfrac  # noqa: F401  (registers the schema)
    from pxr import Usd

    stage = Usd.Stage.Open(str(path))
    checks = []
    for prim in stage.Traverse():
        if not prim.GetVariantSets().HasVariantSet("fracture"):
            continue
        variant_set = prim.GetVariantSets().GetVariantSet("fracture")
        for variant in variant_set.GetVariantNames():
            if variant.startswith("seed_"):
                checks.append(check_variant(stage, str(prim.GetPath()), variant))
        variant_set.SetVariantSelection("intact")
    return checks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", type=Path, help="a usdfrac process output layer")
    args = parser.parse_args()
    print("| prop | variant | fragments | joints | hulls | collider overlap | hull volume over the object | merged groups | "
          "dropped bonds | folded bonds |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for c in check_scene(args.scene):
        print(f"| {c.prim.rsplit('/', 1)[-1]} | {c.variant} | {c.groups} | {c.joints} | {c.hulls} | {100 * c.overlap:.2g} % | "
              f"+{100 * c.hull_excess:.1f} % | {c.merged_groups} | {c.dropped_bonds} | "
              f"{c.folded_bonds} |")


if __name__ == "__main__":
    main()
