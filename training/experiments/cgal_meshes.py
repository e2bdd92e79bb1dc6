"""The real meshes from CGAL's data folder, as training/EVAL.md uses them ("Ten more real meshes"): ten held out,
seventeen to train on. None of them was made by this team; the folder is not redistributed here.

Get the folder (Debian's libcgal-demo 5.5.1; its data.tar.gz holds data/meshes/*.off):

    apt-get download libcgal-demo && dpkg-deb -x libcgal-demo_*.deb x
    tar -xzf x/usr/share/doc/libcgal-dev/data.tar.gz      # -> data/meshes/
    python training/experiments/cgal_meshes.py --meshes data/meshes [--jobs 2]

Of the folder's 70 meshes between 20 kB and 3 MB, 42 load through usdfrac_training.shapes.load_mesh as closed
manifolds. Left out of those: copies of the shared held-out six (cow, fandisk, fandisk_large, homer), plain solids
(cube-meshed, sphere966, larger_sphere, ellipe0.003, oblong), and the second of near-duplicates (anchor_dense,
bear_bis, knot, knot2, pinion_small, rotor_small). The held-out ten mix organic and mechanical shapes.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HELD_OUT = ("armadillo", "bull", "camel", "couplingdown", "elk", "hand", "knot1", "rotor", "triceratops", "turbine")
TRAINING = ("anchor", "bear", "blobby", "bones", "bunny00", "cactus", "cheese", "dino", "diplodocus", "elephant",
            "femur", "handle", "helmet", "man", "pinion", "retinal", "spool")


def gen_data(out: Path, names: tuple[str, ...], meshes: Path, jobs: int, extra: list[str]) -> None:
    paths = [meshes / f"{name}.off" for name in names]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        sys.exit(f"not in {meshes}: {', '.join(missing)}")
    command = ["usdfrac-train", "gen-data", "--out", str(out), "--jobs", str(jobs), *extra]
    subprocess.run(command + [arg for p in paths for arg in ("--mesh", str(p))], check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meshes", type=Path, required=True, help="CGAL's data/meshes folder")
    parser.add_argument("--data", type=Path, default=Path("training/data"), help="where the two datasets go")
    parser.add_argument("--jobs", type=int, default=1)
    args = parser.parse_args()
    gen_data(args.data / "cgal-test", HELD_OUT, args.meshes, args.jobs, ["--tessellations", "4"])  # 2 min
    gen_data(args.data / "cgal-train", TRAINING, args.meshes, args.jobs, ["--mesh-split", "train"])  # 3.8 min


if __name__ == "__main__":
    main()
