"""A mixture measured for issue 11 (training/EVAL.md, "Ten more real meshes"): even seeds from `impacts`, odd seeds
from `modes`, each exactly as the pipeline runs it, scored by the harness as `usdfrac-train eval` scores a runtime
method (10 seeds per (example, K) cell, the same cells). Not a runtime method; writes the per-cell JSON of `eval
--json`, to pair with an `eval --methods modes,impacts` run on the same folder and tessellations:

    python training/experiments/impacts_modes_mix.py --data training/data/cgal-test --split test --json mix.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json

from usdfrac_training import evaluate as E
from usdfrac_training.dataset import iter_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test", choices=["train", "val", "test"])
    parser.add_argument("--tessellations", type=int, default=0, help="the first N of each shape (0: all)")
    parser.add_argument("--json", required=True)
    args = parser.parse_args()
    graphs: dict = {}  # the fracture modes, shared by the two methods
    impacts, modes = E.runtime_method("impacts", graphs=graphs), E.runtime_method("modes", graphs=graphs)
    table = {"impacts+modes": lambda fr, k, seed: (impacts if seed % 2 == 0 else modes)(fr, k, seed)}
    examples = [e for e in iter_dataset(args.data, split=args.split)
                if not args.tessellations or e.meta["tessellation"] < args.tessellations]
    cells = E.evaluate(examples, table, oracle=False).cells
    with open(args.json, "w") as out:
        json.dump([dataclasses.asdict(c) for c in cells], out, indent=1)


if __name__ == "__main__":
    main()
