"""The `usdfrac` command: a thin layer over the Python API.

Each command parses its options, makes one library call, and turns library errors into clear
messages and the stable exit codes (0 done, 1 some prims failed, 2 usage or input error,
3 internal error).
"""
from __future__ import annotations

import json
import logging
import signal
import sys
import traceback

import click

from . import author, discover, pipeline
from .report import EXIT_INPUT_ERROR, EXIT_INTERNAL_ERROR, InputError


def _seed_list(ctx, param, value):
    if value is None:
        return None
    try:
        seeds = tuple(int(part) for part in value.split(",") if part.strip())
    except ValueError:
        raise click.BadParameter(f"{value!r}: give comma-separated integers, e.g. 0,1,2") from None
    if not seeds:
        raise click.BadParameter("give at least one seed")
    return seeds


class Interrupted(BaseException):
    """SIGTERM or SIGINT: unwinds the run (so `finally` removes temporary files) past the
    `except Exception` that keeps one prim's bug from stopping the others."""


def _interrupt(number, frame):
    # Not KeyboardInterrupt: Python re-kills itself with SIGINT at exit when one passed through
    # code run by exec (as pxr and torch imports do), which would hide the exit code.
    raise Interrupted(number)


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
@click.argument("scene", type=click.Path(dir_okay=False))
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Output layer (default: SCENE's name + .fractured.usda, beside it).")
@click.option("--seeds", callback=_seed_list, help="Comma-separated seeds for every prim, e.g. 0,1,2 "
              "(default: each prim's usdfrac:seeds).")
@click.option("--dry-run", is_flag=True, help="Discover and validate; write nothing.")
@click.option("--report", "report_path", type=click.Path(dir_okay=False, allow_dash=True),
              help="Write the JSON report to this file, or - for stdout.")
@click.option("-j", "--jobs", type=click.IntRange(1, 256), default=1, show_default=True,
              help="Prims processed in parallel (output is identical for any value).")
@click.option("--time", "time_code", type=float, help="Time code for animated points (default: the default time).")
@click.option("--force", is_flag=True, help="Rebuild payloads even when the cache says they are current.")
@click.option("--strict", is_flag=True, help="No mesh repair: any defect is an error (as usdfrac:repair = strict).")
@click.option("--max-memory", type=click.FloatRange(min=0, min_open=True), metavar="GIB",
              help="Refuse prims whose estimated peak memory exceeds this (default: 3/4 of the machine's memory).")
def process(scene, output, seeds, dry_run, report_path, jobs, time_code, force, strict, max_memory):
    """Fracture every tagged prim of SCENE and write the fractured layer."""
    progress = (lambda message: click.echo(message, err=True)) if sys.stderr.isatty() else None
    previous = {number: signal.signal(number, _interrupt) for number in (signal.SIGTERM, signal.SIGINT)
                if signal.getsignal(number) in (signal.SIG_DFL, signal.default_int_handler)}
    try:
        report = pipeline.process(scene, output=output, seeds=seeds, dry_run=dry_run, jobs=jobs,
                             time=time_code, force=force, strict=strict,
                             memory_limit=None if max_memory is None else int(max_memory * 2**30),
                             progress=progress)
    except InputError as error:
        _fail(str(error))
    except Interrupted as stop:
        _fail("interrupted: the input is untouched and no file is half-written; run again to finish",
              128 + stop.args[0])
    except Exception:  # a bug: say so with the traceback, and use the internal-error code
        _fail(f"internal error, please report it:\n{traceback.format_exc()}", EXIT_INTERNAL_ERROR)
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
    if report_path == "-":
        click.echo(report.to_json(), nl=False)
    elif report_path:
        report.write(report_path)
    summary_to_stderr = report_path == "-"
    for prim in report.prims:
        groups = ", ".join(f"{name}: {count} groups" for name, count in prim.groups.items())
        line = f"{prim.status:7s} {prim.prim}" + (f"  ({prim.pieces} pieces; {groups})" if groups else "")
        click.echo(line, err=summary_to_stderr)
    for issue in report.all_issues:
        click.echo(f"{issue.severity}: {issue.prim or '(stage)'}: [{issue.code}] {issue.message}", err=True)
    if not report.prims:
        click.echo("no tagged prims found (apply UsdFracFractureAPI, e.g. with `usdfrac tag`)", err=True)
    elif not dry_run and any(p.status in ("done", "cached") for p in report.prims):
        click.echo(f"wrote {report.output}", err=summary_to_stderr)
    sys.exit(report.exit_code)


@main.command()
@click.argument("scene", type=click.Path(exists=True, dir_okay=False))
@click.argument("prim_path")
@click.option("--cells", type=int, help="usdfrac:cellCount")
@click.option("--groups", type=int, help="usdfrac:groupCount")
@click.option("--seeds", callback=_seed_list, help="usdfrac:seeds, comma-separated")
@click.option("--clustering", type=click.Choice(["neural", "modes", "kmeans", "voronoi"]), help="usdfrac:clustering")
@click.option("--density", type=float, help="usdfrac:density in kg/m^3")
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Write the tag to a new layer that sublayers SCENE (default: edit SCENE in place).")
def tag(scene, prim_path, cells, groups, seeds, clustering, density, output):
    """Apply UsdFracFractureAPI to PRIM_PATH in SCENE, with optional parameters."""
    try:
        written = author.tag(scene, prim_path, cell_count=cells, group_count=groups, seeds=seeds,
                          clustering=clustering, density=density, output=output)
    except InputError as error:
        _fail(str(error))
    click.echo(f"tagged {prim_path} in {written}")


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
        click.echo("no tagged prims")
    for entry in entries:
        click.echo(entry["prim"])
        if entry.get("problem"):
            click.echo(f"  problem: {entry['problem']}")
        for name, value in (entry.get("parameters") or {}).items():
            click.echo(f"  {name} = {value}")
        variants = entry.get("variants")
        if variants:
            click.echo(f"  fracture variants: {', '.join(variants)} (selected: {entry.get('selection')})")


@main.command("plugin-path")
def plugin_path():
    """Print the folder to add to PXR_PLUGINPATH_NAME so DCCs register the schema at start-up."""
    from .schema import plugin_path as schema_plugin_path

    click.echo(str(schema_plugin_path()))


if __name__ == "__main__":
    main()
