"""Preview renderer: usdfrac's numpy z-buffer rasteriser against matplotlib's Poly3DCollection (Agg, no display).

The same exploded view (the sample mug cut into 64 and 512 pieces, grouped by k-means into 8) is drawn at
512 x 384 by both, each in a fresh subprocess so its peak memory (max RSS) is its own. Times are medians of
--repeats renders after one warm-up, wall-clock seconds with CPU seconds in brackets; the ratio is
matplotlib / numpy. Measured on 2 shared cores: 9k triangles 0.14 s numpy against 0.13 s matplotlib (0.9x),
42k triangles 0.42 s against 0.71 s (1.7x), peak RSS 204-251 MiB against 220-276 MiB. Speed is a draw at
preview sizes; the choice rests on depth: matplotlib sorts whole polygons (painter's algorithm), which can
draw interlocking pieces through each other and shows seams between triangles, while the numpy renderer
resolves depth per pixel, draws exact colours (no blending, so tests can count groups and cut faces in the
PNG) and needs only Pillow beside numpy.

    python benchmarks/preview.py [--repeats 3]   (needs Pillow and matplotlib)
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import timed  # noqa: E402

CELLS = (64, 512)
RENDERERS = ("numpy", "matplotlib")


def shape(cells: int):
    sys.path.insert(0, "samples")
    from build_samples import mug

    from usdfrac import preview
    from usdfrac.cluster import kmeans_labels
    from usdfrac.fracture import fracture, sample_sites
    from usdfrac.solid import Solid

    mesh = mug().to_mesh64()
    solid = Solid(np.array(mesh.vert_properties)[:, :3], np.array(mesh.tri_verts, dtype=np.int64))
    pieces = fracture(solid, sample_sites(solid, cells, seed=0))
    return preview.pieces_shape(pieces, kmeans_labels(pieces, 8, seed=0))


def render_matplotlib(shape, size):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from usdfrac import preview

    normal = np.cross(shape.corners[:, 1] - shape.corners[:, 0], shape.corners[:, 2] - shape.corners[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    colors = preview.group_colors(int(shape.group.max()) + 1)[shape.group]
    shade = preview.EXTERIOR_SHADE + (1 - preview.EXTERIOR_SHADE) * np.clip(normal @ [0.3, 0.8, 0.5], 0, 1)
    shade = np.where(shape.interior, preview.CUT_SHADE * shade, shade)
    figure = plt.figure(figsize=(size[0] / 100, size[1] / 100), dpi=100)
    axes = figure.add_subplot(projection="3d")
    axes.add_collection3d(Poly3DCollection(shape.corners[:, :, [0, 2, 1]], facecolors=colors * shade[:, None]))
    low, high = shape.corners.reshape(-1, 3).min(axis=0), shape.corners.reshape(-1, 3).max(axis=0)
    axes.set_xlim(low[0], high[0]), axes.set_ylim(low[2], high[2]), axes.set_zlim(low[1], high[1])
    axes.set_axis_off()
    figure.canvas.draw()
    image = np.asarray(figure.canvas.buffer_rgba())[..., :3].copy()
    plt.close(figure)
    return image


def measure(renderer: str, cells: int, repeats: int) -> dict:
    from usdfrac import preview

    view = shape(cells)
    draw = (lambda: preview.render(view)) if renderer == "numpy" else (lambda: render_matplotlib(view, (512, 384)))
    draw()  # warm-up: imports, caches
    wall, cpu = timed(draw, repeats)
    return {"triangles": len(view.corners), "wall": wall, "cpu": cpu,
            "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--one", nargs=2, help=argparse.SUPPRESS)  # RENDERER CELLS, in a subprocess
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure(args.one[0], int(args.one[1]), args.repeats)))
        return
    print(f"{'cells':>5} {'triangles':>9} {'numpy s (cpu)':>16} {'matplotlib s (cpu)':>19} {'ratio':>6} "
          f"{'numpy MiB':>9} {'mpl MiB':>8}")
    for cells in CELLS:
        runs = {}
        for renderer in RENDERERS:
            output = subprocess.run([sys.executable, __file__, "--repeats", str(args.repeats), "--one", renderer,
                                     str(cells)], capture_output=True, text=True, check=True).stdout
            runs[renderer] = json.loads(output.splitlines()[-1])
        n, m = runs["numpy"], runs["matplotlib"]
        print(f"{cells:>5} {n['triangles']:>9} {n['wall']:>8.3f} ({n['cpu']:.3f}) {m['wall']:>10.3f} ({m['cpu']:.3f}) "
              f"{m['wall'] / n['wall']:>6.1f} {n['rss_mib']:>9.0f} {m['rss_mib']:>8.0f}")


if __name__ == "__main__":
    main()
