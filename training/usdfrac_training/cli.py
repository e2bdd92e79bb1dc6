"""`usdfrac-train`: generate the physics dataset, summarise it, and score clustering methods against it.

Each command parses its options, makes one library call, and turns library errors into messages and exit codes
(0 ok, 1 a library error such as a mismatched dataset folder, 2 bad usage).
"""
from __future__ import annotations

import logging
import os
import sys
import time

import click

from .dataset import DatasetError, GeneratorConfig, generate
from .shapes import FAMILIES


class _Commands(click.Group):
    """The command group; `train` and `export` (train.py, which imports torch) are loaded only when used, so the
    data commands start without importing torch."""

    lazy = {"train": "train_command", "export": "export_command"}

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*super().list_commands(ctx), *self.lazy})

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name in self.lazy and name not in self.commands:
            from . import train

            return getattr(train, self.lazy[name])
        return super().get_command(ctx, name)


@click.group(cls=_Commands)
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def main(verbose: int) -> None:
    """Physics-based training data and evaluation for usdfrac's clustering."""
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(verbose, 2)],
                        format="%(levelname)s %(name)s: %(message)s")


@main.command("gen-data")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Dataset folder.")
@click.option("--shapes", default=80, show_default=True, type=click.IntRange(min=1),
              help="Number of shapes (families in turn).")
@click.option("--jobs", default=1, show_default=True, type=click.IntRange(min=1), help="Worker processes.")
@click.option("--tessellations", default=GeneratorConfig.tessellations, show_default=True,
              type=click.IntRange(min=1), help="Voronoi tessellations (examples) per shape.")
@click.option("--seed", default=0, show_default=True, type=int, help="Base seed of the whole dataset.")
@click.option("--families", default=",".join(GeneratorConfig.families), show_default=True,
              help="Comma-separated shape families (default: dataset v1's ten); also available: "
                   + ", ".join(f for f in FAMILIES if f not in GeneratorConfig.families) + ".")
@click.option("--mesh", "meshes", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="A closed mesh file (.obj, .stl, ...) to use instead of the families (repeatable; all in "
                   "--mesh-split).")
@click.option("--mesh-split", default=GeneratorConfig.mesh_split, show_default=True,
              type=click.Choice(["train", "val", "test"]),
              help="The split of every --mesh shape: 'test' holds them out; 'train' makes a folder to train on.")
@click.option("--split", "only_split", type=click.Choice(["train", "val", "test"]), default=None,
              help="Make only the shapes of this split (the same files a full run makes for them).")
@click.option("--target-tets", default=GeneratorConfig.target_tets, show_default=True, type=click.IntRange(min=100),
              help="Tets of each shape's volume mesh: more resolve thinner parts (legs ~1 voxel thick are lost).")
def gen_data(out: str, shapes: int, jobs: int, tessellations: int, seed: int, families: str,
             meshes: tuple[str, ...], mesh_split: str, only_split: str | None, target_tets: int) -> None:
    """Generate (or resume) a dataset: shapes -> fracture modes -> impacts -> labelled Voronoi pieces.

    A killed run continues where it stopped when started again with the same options.
    """
    config = GeneratorConfig(seed=seed, families=tuple(f.strip() for f in families.split(",") if f.strip()),
                             tessellations=tessellations, meshes=tuple(os.path.abspath(m) for m in meshes),
                             mesh_split=mesh_split, target_tets=target_tets)
    start = time.perf_counter()

    def progress(done: int, total: int, summary: dict) -> None:
        elapsed = time.perf_counter() - start
        click.echo(f"[{done}/{total}] {summary['shape_id']}: {summary['fractures']} fractures, "
                   f"{summary['labellings']} labellings, {summary['seconds']:.1f} s (elapsed {elapsed / 60:.1f} min)",
                   err=True)

    try:
        made = generate(out, shapes, config=config, jobs=jobs, progress=progress, split=only_split)
    except (DatasetError, KeyError, ValueError) as error:
        click.echo(f"error: {error}", err=True)
        sys.exit(1)
    click.echo(f"made {made} shapes in {(time.perf_counter() - start) / 60:.1f} min into {out}", err=True)


@main.command("eval")
@click.option("--data", "data_dir", required=True, type=click.Path(exists=True, file_okay=False),
              help="Dataset folder (from gen-data).")
@click.option("--split", default="test", show_default=True, type=click.Choice(["train", "val", "test", "all"]),
              help="Held-out split to score (by shape).")
@click.option("--methods", "names", default="random,voronoi,kmeans,modes-graph,modes,impacts,physics,oracle",
              show_default=True, help="Comma-separated methods (add 'neural' or 'hybrid' to score the shipped model).")
@click.option("--samples", default=10, show_default=True, type=click.IntRange(min=2), help="Seeds per cell.")
@click.option("--ks-per-example", default=3, show_default=True, type=click.IntRange(min=1),
              help="Group counts K scored per example.")
@click.option("--limit", default=0, type=click.IntRange(min=0), help="Score at most this many examples (0: all).")
@click.option("--tessellations", default=0, type=click.IntRange(min=0),
              help="Score only the first N tessellations of each shape (0: all).")
@click.option("--report", type=click.Path(dir_okay=False), default=None, help="Write the tables as markdown here.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Write the per-cell scores as JSON here.")
@click.option("--model", "model_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Weights for 'neural' (a model.pt with its model.json beside it, from `export --out`); "
                   "default: the shipped ones.")
def eval_command(data_dir: str, split: str, names: str, samples: int, ks_per_example: int, limit: int,
                 tessellations: int, report: str | None, json_path: str | None, model_path: str | None) -> None:
    """Score clustering methods against the physics labels: set-level plausibility, coverage, diversity."""
    import dataclasses
    import itertools
    import json
    from pathlib import Path

    from .dataset import iter_dataset
    from .evaluate import ORACLE, ci_table, evaluate, markdown_table, methods, summarise, summarise_weak_spots

    wanted = [n.strip() for n in names.split(",") if n.strip()]
    model = None
    if model_path:
        from usdfrac.model import load_model

        model = load_model(model_path)
    table = methods(neural=bool({"neural", "hybrid"} & set(wanted)), model=model)
    unknown = [n for n in wanted if n not in table and n != ORACLE]
    if unknown:
        raise click.UsageError(f"unknown method(s) {', '.join(unknown)}; known: {', '.join(table)}, {ORACLE}")
    table = {n: table[n] for n in wanted if n != ORACLE}
    examples = iter_dataset(data_dir, split=None if split == "all" else split)
    if tessellations:
        examples = (e for e in examples if e.meta["tessellation"] < tessellations)
    if limit:
        examples = itertools.islice(examples, limit)
    start = time.perf_counter()
    try:
        result = evaluate(examples, table, samples=samples, ks_per_example=ks_per_example, oracle=ORACLE in wanted)
    except (DatasetError, RuntimeError) as error:
        click.echo(f"error: {error}", err=True)
        sys.exit(1)
    cells = result.cells
    if not cells:
        click.echo(f"error: no scorable examples in {data_dir} (split {split})", err=True)
        sys.exit(1)
    summary = summarise(cells)
    text = [f"Scored {len({c.shape_id for c in cells})} shapes, {summary['overall'][wanted[0]]['cells']} cells "
            f"(example x K), {samples} samples each, split '{split}', in {time.perf_counter() - start:.0f} s.", ""]
    text += ["### overall, 95 % confidence intervals (bootstrap over shapes)", "",
             ci_table(cells, baseline="modes" if "modes" in wanted else None), ""]
    for group in summary:
        text += [f"### {group}", "", markdown_table(summary, group), ""]
    if result.weak_spots:
        text += ["### weak spots: share of K = 2 samples whose cut lies at the neck (within 0.1)", "",
                 summarise_weak_spots(result.weak_spots), ""]
    click.echo("\n".join(text))
    if report:
        Path(report).write_text("\n".join(text))
    if json_path:
        Path(json_path).write_text(json.dumps([dataclasses.asdict(c) for c in cells], indent=1))


@main.command("stats")
@click.option("--data", "data_dir", required=True, type=click.Path(exists=True, file_okay=False))
def stats_command(data_dir: str) -> None:
    """Counts and histograms of a dataset: examples per family and split, fragment counts, groups per labelling."""
    from .dataset import dataset_stats

    click.echo(dataset_stats(data_dir))


from .train import export_command, train_command  # noqa: E402  (issue 4: the neural model's commands)

main.add_command(train_command)
main.add_command(export_command)


@main.command("import-bb")
@click.option("--root", required=True, type=click.Path(exists=True, file_okay=False),
              help="Breaking Bad folder: <subset>/<Category>/<object_id>/{fractured_k,mode_k}/piece_i.obj")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Dataset folder to write.")
@click.option("--tessellations", default=GeneratorConfig.tessellations, show_default=True,
              type=click.IntRange(min=1), help="Voronoi tessellations (examples) per object.")
@click.option("--seed", default=0, show_default=True, type=int)
def import_bb(root: str, out: str, tessellations: int, seed: int) -> None:
    """Turn real Breaking Bad fractures into examples of the same format as gen-data (resumable)."""
    from .breakingbad import import_dataset

    try:
        written = import_dataset(root, out, tessellations=tessellations, seed=seed)
    except (DatasetError, ValueError) as error:
        click.echo(f"error: {error}", err=True)
        sys.exit(1)
    click.echo(f"wrote {written} examples into {out}", err=True)


@main.command("calibrate")
@click.option("--data", "data_dir", required=True, type=click.Path(exists=True, file_okay=False),
              help="Dataset folder (only read).")
@click.option("--shapes", default=10, show_default=True, type=click.IntRange(min=1),
              help="Shapes to re-simulate (families in turn).")
@click.option("--split", "only_split", type=click.Choice(["train", "val", "test"]), default=None,
              help="Re-simulate only shapes of this split (e.g. val: members 5 and 13 of each family).")
@click.option("--variants", default="", help="Semicolon-separated variant names (default: all; see calibration.VARIANTS).")
@click.option("--no-diversity", is_flag=True, help="Skip the tessellation and the ground-truth diversity columns.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, help="Write the rows as JSON here.")
def calibrate_command(data_dir: str, shapes: int, only_split: str | None, variants: str, no_diversity: bool,
                      json_path: str | None) -> None:
    """Re-simulate stored shapes with variants of the impact thresholds and compare fragment counts, breaks at
    the weakest cut and the ground truth's diversity (one tessellation per shape)."""
    import json
    from pathlib import Path

    from .calibration import VARIANTS, calibrate, markdown

    names = [v.strip() for v in variants.split(";") if v.strip()] or None
    unknown = [n for n in names or [] if n not in VARIANTS]
    if unknown:
        raise click.UsageError(f"unknown variant(s) {', '.join(unknown)}; known: {'; '.join(VARIANTS)}")

    def progress(row: dict) -> None:
        click.echo(f"{row['variant']}: {row['fractures_per_shape']:.0f} fractures/shape, diversity "
                   f"{row['diversity']:.3f}, {row['seconds']:.0f} s", err=True)

    rows = calibrate(data_dir, shapes=shapes, split=only_split, variants=names, diversity=not no_diversity,
                     progress=progress)
    click.echo(markdown(rows))
    for r in rows:
        click.echo(f"{r['variant']}: fragments 2..20 {r['histogram']}")
    if json_path:
        Path(json_path).write_text(json.dumps(rows, indent=1))
