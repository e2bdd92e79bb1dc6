"""Do the sample props' seed variants stand whole at rest in Newton, and break when hit, over more seeds than
tests/test_sim.py checks?

Builds the sample scene with seeds 0..N-1, fractures it with one clustering (usdfrac:clustering authored on every
prop), and runs test_sim's rest check on each (prop, seed): 1 s of XPBD on a ground plane, at most 1 mm of
displacement, 0.05 m/s of speed and no bond broken (tests/sim_helpers.py). Prints one line per variant. Needs the
`sim` extra (NVIDIA Newton). `--newton-defaults` steps XPBD with Newton's own settings (2 iterations) instead of
the tests' 16 iterations: what a user who does not tune the solver gets. `--hits` runs test_sim's hit check
instead: a steel ball dropped from above and one thrown from the side, each counted when it breaks bonds and moves
fragments apart. `--mujoco` runs either check in Newton's SolverMuJoCo (MuJoCo's C solver) instead of XPBD.
`--reuse` simulates FOLDER's fractured scene again without fracturing.

    python samples/rest_survey.py impacts build/rest_impacts --seeds 6
    python samples/rest_survey.py impacts build/rest_impacts --seeds 6 --reuse --hits
    python samples/rest_survey.py physics build/rest_physics --seeds 6 --mujoco
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent / "tests")]
from build_samples import SAMPLES, build_scene  # noqa: E402

import sim_helpers  # noqa: E402
import usdfrac  # noqa: E402
from sim_helpers import REST_SECONDS  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("clustering")
    parser.add_argument("folder", type=Path)
    parser.add_argument("--seeds", type=int, default=6)
    parser.add_argument("--newton-defaults", action="store_true", help="Newton's own XPBD settings")
    parser.add_argument("--reuse", action="store_true", help="simulate FOLDER's fractured scene as it is")
    parser.add_argument("--hits", action="store_true", help="the hit check instead of the rest check")
    parser.add_argument("--mujoco", action="store_true", help="Newton's SolverMuJoCo instead of XPBD")
    args = parser.parse_args()
    from pxr import Usd

    seeds = list(range(args.seeds))
    output = args.folder / "props.fractured.usda"
    if not args.reuse:
        args.folder.mkdir(parents=True, exist_ok=True)
        scene = build_scene(args.folder / "props.usda", seeds=seeds)
        stage = Usd.Stage.Open(str(scene))
        for prop in stage.GetPrimAtPath("/World").GetChildren():
            prop.GetAttribute("usdfrac:clustering").Set(args.clustering)
        stage.Save()
        report = usdfrac.process(str(scene), output=str(output), physics_scene=True)
        if report.exit_code:
            raise SystemExit(f"usdfrac process exited {report.exit_code}")
    if args.hits:
        hits(output, seeds, args.clustering, stock=args.newton_defaults, engine="mujoco" if args.mujoco else "xpbd")
        return
    failed = 0
    for name in SAMPLES:
        for seed in seeds:
            prop, state = sim_helpers.load_prop(sim_helpers.open_variant(output, f"/World/{name}", f"seed_{seed}"),
                                                f"/World/{name}", mujoco=args.mujoco)
            run = (sim_helpers.simulate_in_mujoco(prop, state, REST_SECONDS) if args.mujoco
                   else sim_helpers.simulate(prop, state, REST_SECONDS, stock=args.newton_defaults))
            rests = sim_helpers.rests(run)
            failed += not rests
            print(f"{args.clustering} {name} seed_{seed}: {'rests' if rests else 'FAILS'}, "
                  f"{run.max_displacement * 1e3:.2f} mm, {run.max_speed:.3f} m/s, {len(run.broken)} bonds broke",
                  flush=True)
    print(f"{failed} of {len(SAMPLES) * len(seeds)} variants fail the rest check")


def hits(output: Path, seeds: list[int], clustering: str, *, stock: bool, engine: str) -> None:
    broke = {"above": 0, "side": 0, "either": 0}
    unstable = 0
    for name in SAMPLES:
        for seed in seeds:
            results = []
            for ball_from in ("above", "side"):
                try:
                    prop, run = sim_helpers.hit(output, f"/World/{name}", f"seed_{seed}", ball_from, stock=stock,
                                                engine=engine)
                except RuntimeError as error:  # the solver blew up (simulate_in_mujoco): counted, not a break
                    unstable += 1
                    results.append((f"from {ball_from} {error}", False))
                    continue
                results.append((f"from {ball_from} {len(run.broken)} of {len(prop.bonds)} bonds broke, peak load "
                                f"{run.peak_load.max():.2f}", sim_helpers.came_apart(run)))
                broke[ball_from] += results[-1][1]
            broke["either"] += any(apart for _, apart in results)
            print(f"{clustering} {name} seed_{seed}: " + "; ".join(text for text, _ in results), flush=True)
    total = len(SAMPLES) * len(seeds)
    print(f"the ball breaks {broke['above']} of {total} variants from above, {broke['side']} from the side, "
          f"{broke['either']} one way or the other; {unstable} hits blew the solver up")


if __name__ == "__main__":
    main()
