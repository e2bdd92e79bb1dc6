"""The `usdfrac` command: a thin layer over the Python API.

Each command parses its options, makes one library call, and turns library errors into clear
messages and the stable exit codes (0 done, 1 some prims failed, 2 usage or input error,
3 internal error).
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import signal
import sys
import traceback
from pathlib import Path

import click

from . import author, discover, pipeline
from .report import ERROR, EXIT_INPUT_ERROR, EXIT_INTERNAL_ERROR, EXIT_PRIM_FAILED, InputError, Issue
from .schema import ALLOWED_TOKENS
from .workers import STOPS_RECEIVED, Interrupted, raise_interrupted

INTERRUPTED = "the input is untouched and no file is half-written; run again to finish"
_LISTED_CANDIDATES = 20  # prims `inspect` suggests tagging in an untagged scene


def _seed_list(ctx, param, value):
    if value is None:
        return None
    try:
        seeds = tuple(int(part) for part in value.split(",") if part.strip())
    except ValueError:
        raise click.BadParameter(f"{value!r}: give comma-separated integers, e.g. 0,1,2") from None
    if not seeds:
        raise click.BadParameter("give at least one seed")
    if len(set(seeds)) != len(seeds):
        raise click.BadParameter(f"{value!r} repeats a seed; each seed makes one variant")
    if min(seeds) < 0 or len(seeds) > discover.MAX_SEEDS:
        raise click.BadParameter(f"{value!r}: give 1 to {discover.MAX_SEEDS} seeds, each >= 0")
    outside = [seed for seed in seeds if not 0 <= seed <= discover.MAX_SEED]
    if outside:
        raise click.BadParameter(f"{outside[0]} is outside 0..{discover.MAX_SEED} (seeds are stored as 32-bit "
                                 "integers)")
    return seeds


INT32 = click.IntRange(-2**31, 2**31 - 1)  # what USD's int holds


def _shard(ctx, param, value):
    if value is None:
        return None
    index, _, count = value.partition("/")
    try:
        shard = int(index), int(count)
    except ValueError:
        raise click.BadParameter(f"{value!r}: give I/N, e.g. 2/4") from None
    if not 1 <= shard[0] <= shard[1]:
        raise click.BadParameter(f"{value!r}: I/N needs 1 <= I <= N")
    return shard


def _report_target(path: str | None) -> None:
    """Make the report's folder, or stop with exit code 2 before any work."""
    if not path or path == "-":
        return
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        _fail(f"--report {path}: cannot create its folder: {error.strerror or error}")
    if target.is_dir():
        _fail(f"--report {path} is a folder; give a file name")
    if not os.access(target.parent, os.W_OK) or (target.exists() and not os.access(target, os.W_OK)):
        _fail(f"--report {path}: {target.parent} is not writable")


def _fail(message: str, code: int = EXIT_INPUT_ERROR):
    click.echo(f"usdfrac: error: {message}", err=True)
    sys.exit(code)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="usdfrac")
@click.option("-v", "--verbose", count=True, help="More log output on stderr (-vv for debug).")
def main(verbose: int) -> None:
    """Prefracture tagged USD prims into geometry-collection variant sets."""
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(verbose, 2)],
                        format="%(levelname)s %(name)s: %(message)s")


@main.command()
@click.argument("scenes", nargs=-1, required=True, type=click.Path(), metavar="SCENE_OR_FOLDER...")
@click.option("-o", "--output", type=click.Path(),
              help="One scene file: the output layer (default: SCENE's name + .fractured.usda, beside it). "
              "Several scenes or a folder: the output folder, mirroring the input tree (default: beside each).")
@click.option("--include", multiple=True, metavar="GLOB", help="In folders, only USD files matching GLOB "
              "(relative path or name; repeatable).")
@click.option("--exclude", multiple=True, metavar="GLOB", help="In folders, skip USD files matching GLOB.")
@click.option("--shard", callback=_shard, metavar="I/N", help="Process only part I of N (CI matrices): N runners "
              "together write exactly what one runner would.")
@click.option("--seeds", callback=_seed_list, help="Comma-separated seeds for every prim, e.g. 0,1,2 "
              "(default: each prim's usdfrac:seeds).")
@click.option("--dry-run", is_flag=True, help="Discover and validate; write nothing.")
@click.option("--report", "report_path", type=click.Path(dir_okay=False, allow_dash=True),
              help="Write the JSON report to this file, or - for stdout.")
@click.option("--report-html", "report_html", type=click.Path(dir_okay=False),
              help="Write the report as one HTML page with the previews embedded (one scene; the preview extra).")
@click.option("-j", "--jobs", type=click.IntRange(1, 256), default=os.cpu_count() or 1,
              show_default="the number of cores", help="Prims processed in parallel (output is identical for any value).")
@click.option("--time", "time_code", type=float, help="Time code for animated points (default: the default time).")
@click.option("--force", is_flag=True, help="Rebuild payloads (and solve their fracture modes) even when the cache has them.")
@click.option("--cache-dir", type=click.Path(file_okay=False),
              help="Cache of payloads and fracture modes (default: $XDG_CACHE_HOME/usdfrac or ~/.cache/usdfrac).")
@click.option("--no-cache", is_flag=True, help="Neither read nor write the cache.")
@click.option("--dask", "dask_address", metavar="ADDRESS", help="Run the prims on a Dask cluster (e.g. "
              "tcp://host:8786; the distributed extra) instead of local worker processes.")
@click.option("--strict", is_flag=True, help="No mesh repair: any defect is an error (as usdfrac:repair = strict).")
@click.option("--max-memory", type=click.FloatRange(min=0, min_open=True), metavar="GIB",
              help="Refuse prims whose estimated peak memory exceeds this (default: 3/4 of the memory the run may "
              "use: physical, cgroup or ulimit -v, shared by the jobs).")
@click.option("--physics-scene", is_flag=True, help="Add /PhysicsScene with Earth gravity in stage units to the "
              "output (for previews and tests; a level normally brings its own).")
def process(scenes, output, include, exclude, shard, seeds, dry_run, report_path, report_html, jobs, time_code,
            force, cache_dir, no_cache, dask_address, strict, max_memory, physics_scene):
    """Fracture every tagged prim of the scenes (files, or folders searched recursively) and write the
    fractured layers. One line per prim is printed as it finishes."""
    _report_target(report_path)
    summary_to_stderr = report_path == "-"
    library = len(scenes) > 1 or shard is not None or any(Path(scene).is_dir() for scene in scenes)
    if library and report_html:
        _fail("--report-html takes one scene; for a library, use --report and render each scene's report")
    progress = (lambda message: click.echo(message, err=True)) if sys.stderr.isatty() else None

    def finished(report, prim):
        groups = ", ".join(f"{name}: {count} groups" for name, count in prim.groups.items())
        where = f"  [{report.inputs[0]['path']}]" if library and report.inputs else ""
        line = f"{prim.status:7s} {prim.prim}" + (f"  ({prim.pieces} pieces; {groups})" if groups else "") + where
        click.echo(line, err=summary_to_stderr)

    options = dict(seeds=seeds, dry_run=dry_run, jobs=jobs, time=time_code, force=force, strict=strict,
                   memory_limit=None if max_memory is None else int(max_memory * 2**30), cache=not no_cache,
                   cache_dir=cache_dir, physics_scene=physics_scene, report_path=report_path, progress=progress,
                   on_prim=finished)
    STOPS_RECEIVED.clear()  # a signal handled by an earlier call in this process is not this run's
    previous = {number: signal.signal(number, raise_interrupted) for number in (signal.SIGTERM, signal.SIGINT)
                if signal.getsignal(number) in (signal.SIG_DFL, signal.default_int_handler)}
    try:
        with pipeline.dask_executor(dask_address) if dask_address else contextlib.nullcontext() as executor:
            if library:
                report = pipeline.process_many(scenes, output=output, include=include, exclude=exclude, shard=shard,
                                               executor=executor, **options)
            else:
                report = pipeline.process(scenes[0], output=output, executor=executor, **options)
    except InputError as error:
        _fail(str(error))
    except Interrupted as stop:
        _fail(f"interrupted: {INTERRUPTED}", 128 + stop.args[0])
    except Exception:  # a bug: say so with the traceback, and use the internal-error code
        if STOPS_RECEIVED:  # unless a library turned the interrupt into an error of its own
            _fail(f"interrupted: {INTERRUPTED}", 128 + STOPS_RECEIVED[0])
        _fail(f"internal error, please report it:\n{traceback.format_exc()}", EXIT_INTERNAL_ERROR)
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
    if report_path == "-":
        click.echo(report.to_json(), nl=False)
    elif report_path:
        try:
            report.write(report_path)
        except OSError as error:
            report.issues.append(Issue(ERROR, "write-failed", "", f"could not write the report: {error}"))
    html_failed = False
    if report_html:
        from .report_html import write_html_report

        try:
            write_html_report(report, report_html)
        except OSError as error:  # the fractured output is written: say so, and fail the run
            click.echo(f"usdfrac: error: could not write {report_html}: {error}", err=True)
            html_failed = True
    reports = report.reports if library else [report]
    for error in getattr(report, "errors", []):
        click.echo(f"error: {error['scene']}: {error['message']}", err=True)
    for one in reports:
        for issue in one.all_issues:
            click.echo(f"{issue.severity}: {issue.prim or '(stage)'}: [{issue.code}] {issue.message}", err=True)
        if not dry_run and any(p.status in ("done", "cached", "shared") for p in one.prims):
            click.echo(f"wrote {one.output}", err=summary_to_stderr)
    if not any(one.prims for one in reports):
        click.echo("no tagged prims found (apply UsdFracFractureAPI, e.g. with `usdfrac tag`)", err=True)
    sys.exit(max(report.exit_code, EXIT_PRIM_FAILED) if html_failed else report.exit_code)


@main.command()
@click.argument("scene", type=click.Path(exists=True, dir_okay=False))
@click.argument("prim_paths", nargs=-1, required=True, metavar="PRIM_PATH...")
@click.option("--cells", type=INT32, help="usdfrac:cellCount")
@click.option("--groups", type=INT32, help="usdfrac:groupCount")
@click.option("--seeds", callback=_seed_list, help="usdfrac:seeds, comma-separated")
@click.option("--clustering", type=click.Choice(ALLOWED_TOKENS["usdfrac:clustering"]), help="usdfrac:clustering")
@click.option("--density", type=float, help="usdfrac:density in kg/m^3")
@click.option("--strength", type=float, help="usdfrac:strength in Pa")
@click.option("--min-fragment-size", type=float, help="usdfrac:minFragmentSize, a fraction of the volume")
@click.option("--levels", type=click.IntRange(1, 2), help="usdfrac:levels")
@click.option("--collision", type=click.Choice(ALLOWED_TOKENS["usdfrac:collisionApproximation"]),
              help="usdfrac:collisionApproximation")
@click.option("--site-distribution", type=click.Choice(ALLOWED_TOKENS["usdfrac:siteDistribution"]),
              help="usdfrac:siteDistribution")
@click.option("--repair", type=click.Choice(ALLOWED_TOKENS["usdfrac:repair"]), help="usdfrac:repair")
@click.option("--subdivision", type=click.Choice(ALLOWED_TOKENS["usdfrac:subdivision"]), help="usdfrac:subdivision")
@click.option("--interior-material", metavar="PATH", help="usdfrac:interiorMaterial: the Material for cut faces")
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Write the tags to a layer that sublayers SCENE: a new one, or add to OUTPUT if it exists "
              "(default: edit SCENE in place).")
def tag(scene, prim_paths, cells, groups, seeds, clustering, density, strength, min_fragment_size, levels,
        collision, site_distribution, repair, subdivision, interior_material, output):
    """Apply UsdFracFractureAPI to the prims PRIM_PATH... of SCENE (paths, or globs such as
    '/World/Props/*'), with optional parameters. Values are checked before anything is written.

    In place, the file keeps its mode, hardlinks, symlink and text or binary format, but USD drops its
    `#` comments; -o leaves SCENE's bytes alone."""
    try:
        written = author.tag(scene, prim_paths, output=output, cell_count=cells, group_count=groups, seeds=seeds,
                             clustering=clustering, density=density, strength=strength,
                             min_fragment_size=min_fragment_size, levels=levels, collision_approximation=collision,
                             site_distribution=site_distribution, repair=repair, subdivision=subdivision,
                             interior_material=interior_material)
    except InputError as error:
        _fail(str(error))
    except OSError as error:  # a full disk, a read-only folder: the file is as it was
        _fail(f"[write-failed] {error}; {scene} is unchanged", EXIT_PRIM_FAILED)
    click.echo(f"tagged {', '.join(prim_paths)} in {written}")


@main.command()
@click.argument("scene", type=click.Path(exists=True, dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of text.")
def inspect(scene, as_json):
    """List tagged prims, their resolved parameters and existing fracture variants."""
    try:
        entries = discover.inspect(scene)
    except InputError as error:
        _fail(str(error))
    if as_json:
        click.echo(json.dumps(entries, indent=2, sort_keys=True))
        return
    if not entries:
        stage = discover.open_stage(scene)  # once, for the candidates and what did not load
        found = discover.tag_candidates(stage)
        candidates = [c for c in found if "problem" not in c]
        click.echo("no tagged prims" + (f"; these prims hold visible geometry (tag one: usdfrac tag {scene} PRIM_PATH)"
                                        if candidates else ""))
        for candidate in candidates[:_LISTED_CANDIDATES]:
            held = [f"{candidate['meshes']} {'mesh' if candidate['meshes'] == 1 else 'meshes'}, "
                    f"{candidate['faces']:,} faces"] if candidate["meshes"] else []
            if candidate["shapes"]:
                held.append(f"{candidate['shapes']} implicit {'shape' if candidate['shapes'] == 1 else 'shapes'}")
            click.echo(f"  {candidate['prim']}  ({', '.join(held)})")
        if len(candidates) > _LISTED_CANDIDATES:
            click.echo(f"  and {len(candidates) - _LISTED_CANDIDATES} more")
        for blocked in [c for c in found if "problem" in c][:_LISTED_CANDIDATES]:
            click.echo(f"  {blocked['prim']} cannot be tagged: it {blocked['problem']}")
        # What did not load is missing from the lists (Newton's ant_multi copied without the ant.usda it references).
        unloaded = {}  # per layer (its @path@), the messages naming it
        for issue in discover.composition_issues(stage):
            layer = re.search(r"@[^@]*@", issue.message)
            unloaded.setdefault(layer.group(0) if layer else issue.message, []).append(issue.message)
        for messages in list(unloaded.values())[:_LISTED_CANDIDATES]:
            more = f" (and {len(messages) - 1} more prims)" if len(messages) > 1 else ""
            click.echo(f"  not loaded, so missing here: {messages[0]}{more}")
    for entry in entries:
        click.echo(entry["prim"])
        if entry.get("problem"):
            click.echo(f"  problem: {entry['problem']}")
        for name, value in (entry.get("parameters") or {}).items():
            click.echo(f"  {name} = {value}")
        variants = entry.get("variants")
        if variants:
            click.echo(f"  fracture variants: {', '.join(variants)} (selected: {entry.get('selection')})")


@main.command("select")
@click.argument("scene", type=click.Path(exists=True, dir_okay=False))
@click.option("--variant", required=True, help="The fracture variant to select, e.g. seed_0 or intact.")
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="The view layer (default: SCENE's name + .VARIANT.usda, beside it).")
@click.option("--flatten", is_flag=True, help="Write one self-contained layer (payloads and sublayers baked in).")
def select(scene, variant, output, flatten):
    """Write a layer that selects VARIANT on every fractured prim, for importers without variants."""
    from .variants import select_variant

    try:
        selection = select_variant(scene, variant, output=output, flatten=flatten)
    except InputError as error:
        _fail(str(error))
    for path in selection.missing:
        click.echo(f"warning: {path} has no variant {variant}: left as it is", err=True)
    click.echo(f"selected {variant} on {len(selection.selected)} prim(s) in {selection.output}")


@main.command()
@click.argument("scene", type=click.Path(exists=True, dir_okay=False))
@click.option("--prim", "prim_path", help="Only this tagged prim (default: all).")
@click.option("--out", type=click.Path(file_okay=False),
              help="Folder for the PNGs (default: SCENE's name + _previews, beside it).")
def preview(scene, prim_path, out):
    """Render PNG previews of each fractured prim: intact, exploded per seed, a contact sheet of methods."""
    from .preview import preview as render_previews

    try:
        previews = render_previews(scene, prim=prim_path, out=out)
    except InputError as error:
        _fail(str(error))
    for item in previews:
        for name, path in item.files.items():
            click.echo(f"{item.prim} {name}: {path}")
        if item.problem:
            click.echo(f"error: {item.prim}: no preview: {item.problem}", err=True)
    if not previews:
        _fail("no tagged prims found", EXIT_PRIM_FAILED)
    sys.exit(EXIT_PRIM_FAILED if any(item.problem for item in previews) else 0)


_SIZE_UNITS = {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}
_DURATION_UNITS = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 7 * 86400}


def _amount(value: str | None, units: dict, hint: str, suffix: str = "") -> float | None:
    """A number with one of `units`' keys after it (5G, 30d) as the number times that unit; BadParameter else."""
    if value is None:
        return None
    match = re.fullmatch(rf"(\d+(?:\.\d+)?)\s*({'|'.join(units)}){suffix}", value.strip().lower())
    if not match:
        raise click.BadParameter(f"{value!r}: {hint}")
    return float(match.group(1)) * units[match.group(2)]


def _size(ctx, param, value):
    size = _amount(value, _SIZE_UNITS, "give bytes with an optional unit, e.g. 500M or 5G", suffix="(?:i?b)?")
    return None if size is None else int(size)


def _duration(ctx, param, value):
    return _amount(value, _DURATION_UNITS, "give a number and a unit (s, m, h, d or w), e.g. 30d")


def _bytes(size: int) -> str:
    return f"{size / 2**20:,.1f} MiB" if size < 2**30 else f"{size / 2**30:,.2f} GiB"


@main.command("cache")
@click.option("--cache-dir", type=click.Path(file_okay=False),
              help="The cache (default: $XDG_CACHE_HOME/usdfrac or ~/.cache/usdfrac).")
@click.option("--max-size", callback=_size, metavar="SIZE",
              help="Remove the entries used longest ago until the cache holds at most SIZE (e.g. 5G).")
@click.option("--unused-for", callback=_duration, metavar="AGE",
              help="Remove the entries neither written nor hit for AGE (e.g. 30d).")
@click.option("--dry-run", is_flag=True, help="Say what would be removed; remove nothing.")
def cache_command(cache_dir, max_size, unused_for, dry_run):
    """Say what the cache holds; with --max-size or --unused-for, prune it (a build restoring an entry as it is
    removed fractures that prim afresh)."""
    from .cache import default_cache_dir, prune, usage

    folder = Path(cache_dir) if cache_dir else default_cache_dir()
    if not folder.is_dir():
        click.echo(f"{folder}: no cache yet")
        return
    held = usage(folder)
    click.echo(f"{folder}: {held.entries} entries, {_bytes(held.size)}")
    if max_size is None and unused_for is None:
        return
    try:
        gone = prune(folder, max_size=max_size, unused_for=unused_for, dry_run=dry_run)
    except OSError as error:
        _fail(f"could not prune {folder}: {error}")
    click.echo(f"{'would remove' if dry_run else 'removed'} {gone.entries} entries, {_bytes(gone.size)}; "
               f"{held.entries - gone.entries} entries, {_bytes(held.size - gone.size)} left")


@main.command("plugin-path")
def plugin_path():
    """Print the folder to add to PXR_PLUGINPATH_NAME so DCCs register the schema at start-up."""
    from .schema import plugin_path as schema_plugin_path

    click.echo(str(schema_plugin_path()))


if __name__ == "__main__":
    main()
