"""Previews are real renders (content, one colour per group, darker cut faces), and the HTML report
shows them in a real browser (headless Chromium, started here with no network)."""
import re
import shutil
import subprocess

import numpy as np
import pytest
from click.testing import CliRunner

import usdfrac
from usdfrac import preview as previews
from usdfrac.cli import main
from usdfrac.cluster import METHODS
from usdfrac.report import EXIT_OK

Image = pytest.importorskip("PIL.Image", reason="previews need Pillow (the preview extra)")


def hsv(path):
    rgb = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255
    high, low = rgb.max(axis=2), rgb.min(axis=2)
    delta = np.where(high > low, high - low, 1)
    r, g, b = np.moveaxis(rgb, 2, 0)
    hue = np.select([high == r, high == g], [(g - b) / delta % 6, (b - r) / delta + 2], (r - g) / delta + 4) / 6
    return hue % 1, np.where(high > 0, (high - low) / np.maximum(high, 1e-9), 0), high


def group_pixels(path, groups):
    """Pixels per group colour (by hue; outlines and background are grey), and how many of them are
    in the cut-face shading band."""
    hue, saturation, value = hsv(path)
    coloured = (saturation > 0.5) & (value > 0.1)
    palette = np.arange(groups) / groups  # previews.group_colors: evenly spaced hues
    distance = np.abs((hue[coloured][:, None] - palette[None, :] + 0.5) % 1 - 0.5)
    nearest = distance.argmin(axis=1)
    assert distance.min(axis=1).max() < 0.02, "a colour that is no group's"
    shade = value[coloured] / 0.95
    per_group = np.bincount(nearest, minlength=groups)
    cut = (shade < previews.CUT_SHADE + 0.01).sum()
    assert ((shade > previews.CUT_SHADE + 0.01) & (shade < previews.EXTERIOR_SHADE - 0.01)).sum() == 0
    return per_group, cut, coloured.sum()


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from build_samples import build_scene

    folder = tmp_path_factory.mktemp("preview")
    scene = build_scene(folder / "props.usda", cell_count=16, group_count=3, seeds=(0, 1), clustering="impacts")
    report = usdfrac.process(scene)
    assert report.exit_code == EXIT_OK
    return report, previews.preview(folder / "props.fractured.usda", out=folder / "previews")


def test_previews_are_real_renders(rendered):
    report, items = rendered
    assert [item.prim for item in items] == ["/World/Hourglass", "/World/Table", "/World/Mug", "/World/Creature"]
    groups = {prim.prim: prim.groups for prim in report.prims}
    for item in items:
        assert not item.problem and set(item.files) == {"intact", "seed_0", "seed_1", "sheet"}
        assert item.groups == groups[item.prim]  # as many groups drawn as the variant holds
        intact = np.asarray(Image.open(item.files["intact"]).convert("RGB"))
        assert intact.shape == (previews.VIEW_SIZE[1], previews.VIEW_SIZE[0], 3)
        foreground = (intact < 250).any(axis=2).mean()
        assert 0.05 < foreground < 0.9, item.prim  # something fills the frame, not everything
        hue, saturation, value = hsv(item.files["intact"])
        assert np.median(value[saturation > 0.2]) > 0.5  # lit, one colour, no cut faces
        for variant in ("seed_0", "seed_1"):
            per_group, cut, coloured = group_pixels(item.files[variant], groups[item.prim][variant])
            visible = (per_group >= 20).sum()
            # Every group shows, bar a sliver hidden behind a larger one.
            assert visible >= groups[item.prim][variant] - 1 and visible >= 2, (item.prim, variant, per_group)
            assert cut > 0.002 * coloured, (item.prim, variant)  # the cut faces show, darker


def test_big_fragments_show_every_group_colour(rendered):
    """The table's legs and the hourglass's bulbs are large: every group is seen, each in its colour."""
    report, items = rendered
    for item in items:
        if item.prim in ("/World/Table", "/World/Hourglass"):
            for variant, count in item.groups.items():
                per_group, _, _ = group_pixels(item.files[variant], count)
                assert (per_group >= 50).all(), (item.prim, variant, per_group)


def test_contact_sheet_has_a_row_per_method_and_a_column_per_seed(rendered):
    _, items = rendered
    width, height = previews.CELL_SIZE
    # The authored variants (by the prim's `impacts`) first, then neural and the other baselines; not the volume
    # mesh's methods (physics, volume-impacts), which cost more than the rest together.
    rows = 1 + 1 + len([m for m in METHODS if m not in ("volume-impacts", "impacts")])
    for item in items:
        sheet = np.asarray(Image.open(item.files["sheet"]).convert("RGB"))
        assert sheet.shape == (previews.LABEL_HEIGHT + rows * (height + previews.LABEL_HEIGHT), 2 * width, 3)
        for row in range(rows):
            top = previews.LABEL_HEIGHT + row * (height + previews.LABEL_HEIGHT)
            for column in range(2):
                cell = sheet[top + previews.LABEL_HEIGHT:top + previews.LABEL_HEIGHT + height,
                             column * width:(column + 1) * width]
                assert (cell < 250).any(axis=2).mean() > 0.03  # each cell holds a render
            label = sheet[top:top + previews.LABEL_HEIGHT]
            assert (label < 100).all(axis=2).any()  # and a label


def test_rasterizer_keeps_the_nearest_triangle():
    near = [[0, 0, 1.0], [10, 0, 1.0], [0, 10, 1.0]]
    far = [[0, 0, 2.0], [10, 0, 2.0], [0, 10, 2.0]]
    index = previews.rasterize(np.array([far, near]), 8, 8)
    assert (index[index >= 0] == 1).all() and (index >= 0).sum() == 49  # 64 centres less 15 with x + y > 10


def run_chromium(*args, profile):
    command = ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
               *map(str, args)]
    return subprocess.run(command, capture_output=True, text=True, timeout=180, check=True)


@pytest.mark.skipif(shutil.which("chromium") is None,
                    reason="chromium is not installed (Debian: apt-get install chromium; `make test` does as root)")
def test_html_report_in_headless_chromium(tmp_path):
    from build_samples import build_scene

    scene = build_scene(tmp_path / "props.usda", cell_count=8, group_count=2, seeds=(0, 1), clustering="impacts")
    result = CliRunner().invoke(main, ["process", str(scene), "--report-html", str(tmp_path / "report.html")])
    assert result.exit_code == 0, result.output
    page = (tmp_path / "report.html").as_uri()
    dom = run_chromium("--dump-dom", page, profile=tmp_path / "profile-dom").stdout
    assert '<b id="exit-code">0</b>' in dom
    table = dom[dom.index('id="prims"'):dom.index("</table>", dom.index('id="prims"'))]
    assert re.findall(r"<code>(/World/\w+)</code>", table) == ["/World/Creature", "/World/Hourglass",
                                                                 "/World/Mug", "/World/Table"]
    assert table.count(">done<") == 4
    images = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,', dom)
    assert len(images) == 4 * 4 and "/World/Mug seed_1" in images  # intact, two seeds, sheet per prim
    shot = tmp_path / "shot.png"
    run_chromium("--window-size=1000,2400", f"--screenshot={shot}", page, profile=tmp_path / "profile-shot")
    hue, saturation, value = hsv(shot)
    coloured = (saturation > 0.5) & (value > 0.3)
    assert coloured.mean() > 0.01  # the browser decoded and drew the previews
    assert len(np.unique(np.round(hue[coloured] * 12))) >= 2  # in the group colours (two groups each)
    assert ((value < 0.2) & (saturation < 0.1)).mean() > 0.001  # and the text of the tables


def test_html_report_escapes_and_says_why_pictures_are_missing(tmp_path):
    from usdfrac.report import ERROR, Issue, PrimResult, Report
    from usdfrac.report_html import render_html, write_html_report

    report = Report(output=str(tmp_path / "missing.usda"), prims=[
        PrimResult(prim="/World/A<b>", status="failed",
                   issues=[Issue(ERROR, "open-boundary", "/World/A<b>", "12 open edges & <script>")])])
    text = render_html(report, note="previews left out: a reason")
    assert "<script>" not in text and "12 open edges &amp; &lt;script&gt;" in text
    assert 'class="error">failed</td>' in text and "previews left out: a reason" in text
    assert '<b id="exit-code">1</b>' in text
    written = write_html_report(report, tmp_path / "report.html")  # no output scene: tables, no pictures
    page = written.read_text()
    assert "data:image/png" not in page and "/World/A&lt;b&gt;" in page and "no fractured output was written" in page


@pytest.mark.parametrize("up_axis", ["Y", "Z"])
def test_views_stand_on_the_stage_up_axis(up_axis):
    from manifold3d import Manifold

    from usd_helpers import manifold_arrays

    size = [1, 4, 1] if up_axis == "Y" else [1, 1, 4]  # a post standing on the up axis
    points, triangles = manifold_arrays(Manifold.cube(size, center=True))
    shape = previews.Shape(points[triangles], np.zeros(len(triangles), dtype=np.int64),
                           np.zeros(len(triangles), dtype=bool))
    image = previews.render(shape, up_axis=up_axis)
    rows, columns = np.nonzero((image < 250).any(axis=2))
    assert np.ptp(rows) > 2 * np.ptp(columns)  # drawn upright
