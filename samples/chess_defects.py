"""Procedural props with the defects of a real chess set (issue 10), as plain mesh arrays and a USD scene.

Each builder returns (points (n, 3), face_counts (f,), face_indices (c,)) of a polygon mesh, like a Mesh prim holds:

    turned_cage(profile, segments)   a closed quad cage turned around +Y (the profile's ends are n-gon caps), to be
                                     refined as subdivisionScheme = catmullClark (the king: 20k quads)
    rook_shells(...)                 closed shells stacked along +Y, each one's top a hair (gap) below the next one's
                                     bottom: they touch without overlapping (the rook's five shells, gaps ~1e-5 m);
                                     as catmullClark cages they need rings on their caps (rings >= 3), or refining
                                     each shell apart rounds them off each other
    pawn_shells(...)                 a body and a top shell that share the vertices and edges of one ring (the pawn:
                                     96 edges shared by four faces)

Sizes are in centimetres (metersPerUnit = 0.01), Y up, like the chess set.

    python samples/chess_defects.py --out build/chess.usda
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

KING_PROFILE = [(0.0, 0.0), (2.6, 0.0), (2.6, 0.5), (2.2, 0.9), (1.5, 1.4), (1.1, 3.0), (0.9, 5.0), (1.6, 5.4),
                (1.6, 5.7), (1.0, 6.0), (1.3, 7.0), (0.7, 7.6), (0.0, 7.8)]


def turned_cage(profile, segments: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed polygon mesh turned around +Y from `profile` [(radius, height), ...] (first and last radius 0: the
    poles become one n-gon cap each), outward and counter-clockwise (rightHanded)."""
    rings = [(r, y) for r, y in profile if r > 0]
    angle = 2 * np.pi * np.arange(segments) / segments
    points = np.array([[r * np.cos(a), y, -r * np.sin(a)] for r, y in rings for a in angle])
    counts, indices = [], []
    for ring in range(len(rings) - 1):
        for k in range(segments):
            a, b = ring * segments + k, ring * segments + (k + 1) % segments
            indices += [a, b, b + segments, a + segments]  # counter-clockwise seen from outside
            counts.append(4)
    bottom = list(range(segments))[::-1]
    top = list(range((len(rings) - 1) * segments, len(rings) * segments))
    for cap in (bottom, top):
        indices += cap
        counts.append(segments)
    return points, np.array(counts, dtype=np.int64), np.array(indices, dtype=np.int64)


def cage_with_quads(quads: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The king's cage with about `quads` quads: the profile resampled finely, 4 segments per ring sample."""
    radius, height = np.array(KING_PROFILE).T
    length = np.concatenate([[0], np.cumsum(np.hypot(np.diff(radius), np.diff(height)))])
    segments = max(8, int(round(np.sqrt(quads * 4))) // 2 * 2)
    rings = max(3, quads // segments + 1)
    along = np.linspace(0, length[-1], rings + 2)[1:-1]
    profile = [(0.0, 0.0)] + list(zip(np.interp(along, length, radius), np.interp(along, length, height))) + [(0.0, 7.8)]
    return turned_cage(profile, segments)


def _shell(radius_bottom: float, radius_top: float, y0: float, y1: float, segments: int, rings: int):
    """A closed frustum: `rings` concentric rings on each cap and along the side."""
    steps = np.linspace(0, 1, rings + 1)[1:]
    side = [(radius_bottom + (radius_top - radius_bottom) * t, y0 + (y1 - y0) * t) for t in steps[:-1]]
    profile = ([(0.0, y0)] + [(radius_bottom * t, y0) for t in steps] + side
               + [(radius_top * t, y1) for t in steps[::-1]] + [(0.0, y1)])
    return turned_cage(profile, segments)


def rook_shells(*, gap: float = 1e-3, segments: int = 48, rings: int = 1):
    """Five closed shells stacked along +Y with `gap` (cm) between one's top and the next one's bottom:
    a base, a thin ring, the tower, a collar ring and the crown (the rook's thin rings came off as arcs).
    `rings` > 1 tessellates caps and sides finely (polygonal, subdivisionScheme none)."""
    levels = [(2.4, 2.4, 0.0, 0.5), (2.2, 2.2, 0.5, 0.7), (1.6, 1.3, 0.7, 4.0), (1.7, 1.7, 4.0, 4.2),
              (1.8, 1.8, 4.2, 5.0)]
    return [_shell(rb, rt, y0 + (gap if k else 0.0), y1, segments, rings)
            for k, (rb, rt, y0, y1) in enumerate(levels)]


def pawn_shells(*, segments: int = 48, dip: float = 0.2):
    """A body and a head that share one ring of vertices: the body's top cap and the head's bottom are on the same
    ring, so its `segments` edges are each used by four faces (two of each shell). The head's bottom is a cone
    reaching `dip` (cm) down into the body (0: a flat cap on the body's, coincident but fanned differently). One
    mesh, one point array."""
    body = [(1.8, 0.0), (1.2, 1.0), (0.6, 2.4), (0.9, 2.6)]  # the top ring (0.9, 2.6) is shared
    head = [(0.9, 2.6), (1.0, 3.2), (0.6, 3.8)]
    ring_points = []
    for r, y in body + head[1:]:
        ring_points += [[r * np.cos(a), y, -r * np.sin(a)] for a in 2 * np.pi * np.arange(segments) / segments]
    points = np.array(ring_points)
    counts, indices = [], []

    def band(first_ring: int, last_ring: int):
        for ring in range(first_ring, last_ring):
            for k in range(segments):
                a, b = ring * segments + k, ring * segments + (k + 1) % segments
                indices.extend([a, b, b + segments, a + segments])
                counts.append(4)

    def cap(ring: int, up: bool):
        ids = list(range(ring * segments, (ring + 1) * segments))
        indices.extend(ids if up else ids[::-1])
        counts.append(segments)

    shared = len(body) - 1
    band(0, shared)  # the body: bottom cap, bands, top cap on the shared ring
    cap(0, up=False)
    cap(shared, up=True)
    band(shared, len(body) + len(head) - 2)  # the head: bottom cone on the shared ring, bands, top cap
    apex = len(points)
    points = np.vstack([points, [[0.0, body[-1][1] - dip, 0.0]]])
    for k in range(segments):
        indices.extend([shared * segments + (k + 1) % segments, shared * segments + k, apex])
        counts.append(3)
    cap(len(body) + len(head) - 2, up=True)
    return points, np.array(counts, dtype=np.int64), np.array(indices, dtype=np.int64)


def build_scene(path: Path, *, king_quads: int = 2000, cells: int = 24, groups: int = 4, clustering: str = "neural"):
    """A stage with three tagged props: /World/King (one catmullClark cage), /World/Rook (five stacked catmullClark
    shells as five meshes, caps with rings so that the refined shells still touch) and /World/Pawn (two shells sharing
    a ring, one mesh); metersPerUnit 0.01, Y up."""
    import usdfrac  # noqa: F401  (registers the schema before the stage is opened)
    from pxr import Sdf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())

    def mesh(prim_path: str, arrays, scheme: str, offset=(0.0, 0.0, 0.0)):
        points, counts, indices = arrays
        m = UsdGeom.Mesh.Define(stage, prim_path)
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy((points + offset).astype(np.float32)))
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts.astype(np.int32)))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(indices.astype(np.int32)))
        m.CreateSubdivisionSchemeAttr(scheme)

    props = {"King": (-8.0, [("Geom", cage_with_quads(king_quads), "catmullClark")]),
             "Rook": (0.0, [(f"Shell_{k}", shell, "catmullClark") for k, shell in enumerate(rook_shells(rings=3))]),
             "Pawn": (8.0, [("Geom", pawn_shells(), "none")])}
    for name, (x, meshes) in props.items():
        prop = UsdGeom.Xform.Define(stage, f"/World/{name}")
        prop.AddTranslateOp().Set((x, 0.0, 0.0))
        for child, arrays, scheme in meshes:
            mesh(f"/World/{name}/{child}", arrays, scheme)
        prop.GetPrim().ApplyAPI("UsdFracFractureAPI")
        for attribute, kind, value in (("cellCount", Sdf.ValueTypeNames.Int, cells),
                                       ("groupCount", Sdf.ValueTypeNames.Int, groups),
                                       ("seeds", Sdf.ValueTypeNames.IntArray, [0]),
                                       ("clustering", Sdf.ValueTypeNames.Token, clustering)):
            prop.GetPrim().CreateAttribute(f"usdfrac:{attribute}", kind).Set(value)
    stage.Save()
    return path


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("build/chess.usda"))
    args = parser.parse_args()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    print(build_scene(args.out))
