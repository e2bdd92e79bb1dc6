"""The run report as one self-contained HTML page: a per-prim table, the issues, and the previews
embedded as base64 PNGs, for CI to publish as an artifact (no files beside it, no network)."""
from __future__ import annotations

import base64
import html
import logging
import tempfile
from pathlib import Path
from typing import Sequence

from .files import write_atomically
from .report import InputError, Report

log = logging.getLogger(__name__)

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em; color: #222; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border: 1px solid #bbb; padding: 4px 8px; text-align: left; vertical-align: top; }
th { background: #eee; }
.error { color: #a00; font-weight: bold; }
.warning { color: #a60; }
figure { display: inline-block; margin: 0 1em 1em 0; vertical-align: top; }
figure.sheet { display: block; }
figcaption { font-size: 90%; color: #555; }
img { border: 1px solid #ddd; max-width: 100%; }
figure:not(.sheet) img { width: 384px; }
"""


def render_html(report: Report, previews: Sequence = (), *, note: str = "") -> str:
    """The page for `report`; `previews` are preview.PrimPreview entries whose files are embedded."""
    e = html.escape
    exit_code = report.exit_code
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             "<title>usdfrac report</title>", f"<style>{STYLE}</style></head><body>",
             "<h1>usdfrac report</h1>",
             f'<p id="summary">Output <code>{e(report.output)}</code>; exit code <b id="exit-code">{exit_code}</b>; '
             f"{len(report.prims)} tagged prim(s); {len(report.all_issues)} issue(s).</p>"]
    if note:
        parts.append(f'<p class="warning">{e(note)}</p>')
    parts += ['<h2>Prims</h2><table id="prims"><tr><th>prim</th><th>status</th><th>pieces</th>'
              "<th>groups per variant</th><th>issues</th><th>seconds</th></tr>"]
    for prim in report.prims:
        groups = ", ".join(f"{name}: {count}" for name, count in prim.groups.items())
        seconds = sum(prim.timings.values())
        css = "error" if prim.status == "failed" else ""
        parts.append(f'<tr><td><code>{e(prim.prim)}</code></td><td class="{css}">{e(prim.status)}</td>'
                     f"<td>{prim.pieces}</td><td>{e(groups)}</td><td>{len(prim.issues)}</td>"
                     f"<td>{seconds:.2f}</td></tr>")
    parts.append("</table>")
    parts.append('<h2>Issues</h2><table id="issues"><tr><th>severity</th><th>code</th><th>prim</th>'
                 "<th>message</th></tr>")
    for issue in report.all_issues:
        parts.append(f'<tr><td class="{e(issue.severity)}">{e(issue.severity)}</td><td>{e(issue.code)}</td>'
                     f"<td><code>{e(issue.prim or '(stage)')}</code></td><td>{e(issue.message)}</td></tr>")
    if not report.all_issues:
        parts.append('<tr><td colspan="4">none</td></tr>')
    parts.append("</table>")
    if previews:
        parts.append("<h2>Previews</h2>")
    for item in previews:
        parts.append(f'<section class="preview"><h3><code>{e(item.prim)}</code></h3>')
        if item.problem:
            parts.append(f'<p class="error">no preview: {e(item.problem)}</p>')
        for name, path in item.files.items():
            data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
            caption = {"intact": "intact", "sheet": "clustering methods (rows) by seed (columns)"}.get(
                name, f"{name}: {item.groups.get(name, '?')} groups, cut faces darker")
            css = ' class="sheet"' if name == "sheet" else ""
            parts.append(f'<figure{css}><img alt="{e(item.prim)} {e(name)}" src="data:image/png;base64,{data}">'
                         f"<figcaption>{e(caption)}</figcaption></figure>")
        parts.append("</section>")
    parts.append(f"<h2>Tool</h2><p>{e(', '.join(f'{k} {v}' for k, v in sorted(report.tool.items())))}</p>")
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_html_report(report: Report, path: str | Path, *, previews: bool = True) -> Path:
    """Write the HTML report atomically; with `previews`, render the output scene's previews into it
    (skipped, with a note on the page, for a dry run or without the `preview` extra)."""
    path = Path(path)
    rendered, note = [], ""
    with tempfile.TemporaryDirectory(prefix="usdfrac-previews-") as folder:
        output = Path(report.output)
        written = output.is_file() and any(p.status in ("done", "cached", "shared") for p in report.prims)
        if previews and not written:
            note = "previews left out: no fractured output was written (a dry run, or every prim failed)"
        elif previews:
            from .preview import preview

            try:
                rendered = preview(output, out=folder)
            except InputError as error:  # Pillow missing: the table and issues are still worth a page
                note = f"previews left out: {error}"
        text = render_html(report, rendered, note=note)
    write_atomically(path, text.encode("utf-8"))
    return path
