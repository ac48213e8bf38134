"""The documentation: it builds with warnings as errors, holds every public name, every option and every
TOML key of the code, its internal links resolve, every example ran, and its pages and a comparison's
``report.html`` render in headless Chromium.

One test, so that the build (a few minutes) runs once whatever the number of pytest-xdist workers; its
checks are collected and reported together. Select it with ``pytest -m docs``. Chromium is Debian's
``chromium`` package (``.ci/run`` installs it when missing).
"""

from __future__ import annotations

import html
import html.parser
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync")
#: Pages opened in Chromium: path in the build, the heading (h1) it must show, and headings (h2) it must have.
PAGES = {
    "index.html": ("wmr-mpc: model predictive control of wheeled mobile robots", ()),
    "api/generated/mpc.NonlinearMPC.html": ("mpc.NonlinearMPC", ()),
    "auto_examples/own_loop.html": ("Your own control loop", ()),
}

pytestmark = pytest.mark.docs


# ---------------------------------------------------------------------------------------------- HTML parsing


class Page(html.parser.HTMLParser):
    """What the checks read from a page: ids, links, images, headings and tables (by class)."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.ids: set[str] = set()
        self.links: list[str] = []
        self.images: list[str] = []
        self.headings: list[tuple[str, str]] = []
        self.tables: dict[str, list[list[str]]] = {}
        self._heading: str | None = None
        self._text: list[str] = []
        self._table: list[list[str]] | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        if a.get("id"):
            self.ids.add(str(a["id"]))
        if tag == "a" and a.get("href"):
            self.links.append(str(a["href"]))
        if tag == "img" and a.get("src") is not None:
            self.images.append(str(a["src"]))
        if tag in ("link", "script") and (a.get("href") or a.get("src")):
            self.links.append(str(a.get("href") or a.get("src")))
        if tag in ("h1", "h2", "h3"):
            self._heading, self._text = tag, []
        if tag == "table":
            classes = (a.get("class") or "").split()
            key = next((c for c in classes if c.startswith("wmr-") and c != "wmr-keys"), None)
            self._table = [] if key else None
            if key:
                self.tables[key] = self._table  # type: ignore[assignment]
        if tag == "tr" and self._table is not None:
            self._table.append([])
        if tag in ("td", "th") and self._table is not None:
            self._cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag == self._heading:
            self.headings.append((tag, " ".join("".join(self._text).split()).rstrip("#¶ ").strip()))
            self._heading = None
        if tag in ("td", "th") and self._cell is not None and self._table:
            self._table[-1].append(" ".join("".join(self._cell).split()))
            self._cell = None
        if tag == "table":
            self._table = None

    def handle_data(self, data: str) -> None:
        if self._heading is not None:
            self._text.append(data)
        if self._cell is not None:
            self._cell.append(data)


def parse(path: Path) -> Page:
    page = Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


def first_column(page: Page, table: str) -> list[str]:
    """The first cell of each body row of the table with class ``table`` (the header row dropped)."""
    rows = page.tables.get(table.replace("_", "-"))  # docutils writes class names with hyphens
    if rows is None:
        raise LookupError(f"no table {table!r}")
    return [row[0] for row in rows[1:] if row]


# ---------------------------------------------------------------------------------------------- checks


def check_api(out: Path) -> list[str]:
    """Every name of each package's ``__all__`` has its page (or is linked to the page of the same object)."""
    import importlib

    sys.path.insert(0, str(DOCS / "_ext"))
    from wmr_docs import API_PACKAGES, api_entries

    problems = []
    entries = api_entries()
    for package in API_PACKAGES:
        own, again = entries[package]
        names = set(own) | {name for name, _ in again}
        missing = set(importlib.import_module(package).__all__) - names
        problems += [f"{package}.{name}: not in the API reference" for name in sorted(missing)]
        for name in own:
            page = out / "api" / "generated" / f"{package}.{name}.html"
            if not page.is_file():
                problems.append(f"{package}.{name}: no page {page.relative_to(out)}")
            elif f"{package}.{name}" not in parse(page).ids:
                problems.append(f"{package}.{name}: its page does not describe it")
        listing = parse(out / "api" / f"{package}.html")
        for name, target in again:
            if not any(link.endswith(f"#{target}") for link in listing.links):
                problems.append(f"{package}.{name}: not linked to {target}")
    return problems


def check_tables(out: Path) -> list[str]:
    """The generated option and key tables list exactly the code's options and keys, in order."""
    import mpc
    from experiments.campaign.sampling import DISTRIBUTIONS
    from experiments.campaign.spec import CAMPAIGN_KEYS, CONTROLLER_KEYS, PLANT_KEYS
    from experiments.scenario_files import MPC_KEYS, PARAMS_KEYS, SCENARIO_KEYS
    from experiments.scenarios import ESTIMATOR_OPTIONS
    from models import REFERENCES

    expected: dict[str, dict[str, list[str]]] = {
        "guide/controllers.html": {f"wmr-options-{name}": list(table) for name, table in mpc.SOLVER_OPTIONS.items()},
        "guide/experiments.html": {"wmr-scenario-keys": list(SCENARIO_KEYS), "wmr-mpc-keys": list(MPC_KEYS),
                                   "wmr-estimator-keys": list(ESTIMATOR_OPTIONS),
                                   "wmr-reference-keys": list(REFERENCES),
                                   **{f"wmr-params-{robot}": list(keys) for robot, keys in PARAMS_KEYS.items()}},
        "guide/campaigns.html": {"wmr-campaign-keys": list(CAMPAIGN_KEYS), "wmr-controller-keys": list(CONTROLLER_KEYS),
                                 "wmr-plant-keys": list(PLANT_KEYS), "wmr-distributions": list(DISTRIBUTIONS)},
    }
    expected["guide/controllers.html"]["wmr-options-osqp"] = list(mpc.OSQP_OPTIONS)
    problems = []
    for page_name, tables in expected.items():
        page = parse(out / page_name)
        for table, keys in tables.items():
            try:
                shown = first_column(page, table)
            except LookupError as err:
                problems.append(f"{page_name}: {err}")
                continue
            if shown != keys:
                problems.append(f"{page_name} {table}: shows {shown}, the code has {keys}")
            rows = page.tables[table.replace("_", "-")]
            if rows[0][-1].startswith("what") and not all(row[-1] not in ("", "-") for row in rows[1:]):
                problems.append(f"{page_name} {table}: a row without a description")
    return problems


def check_generated_tables() -> list[str]:
    """The result tables in docs/generated/ have the columns the code prints now (else: rerun the script)."""
    from experiments.bench.controllers import BENCH_COLUMNS
    from experiments.compare import SUMMARY_COLUMNS

    problems = []
    for name, titles in (("compare", [t for t, _, _ in SUMMARY_COLUMNS]),
                         ("compare_car", [t for t, _, _ in SUMMARY_COLUMNS]),
                         ("bench", [t for t, _, _ in BENCH_COLUMNS]),
                         ("bench_saturation", [t for t, _, _ in BENCH_COLUMNS])):
        path = DOCS / "generated" / f"{name}.md"
        if not path.is_file():
            problems.append(f"{path.relative_to(ROOT)} is missing: run python docs/generate_tables.py {name}")
            continue
        head = next(line for line in path.read_text().splitlines() if line.startswith("|"))
        cells = [c.strip().replace("\\|", "|") for c in head.strip("|").split(" | ")]
        if cells != titles:
            problems.append(f"{path.relative_to(ROOT)} has columns {cells}, the code prints {titles}: "
                            f"run python docs/generate_tables.py {name}")
    return problems


def check_gallery(out: Path) -> list[str]:
    """Every script of examples/ has its gallery page, with the figures it drew."""
    problems = []
    for script in sorted((ROOT / "examples").rglob("*.py")):
        relative = script.relative_to(ROOT / "examples").with_suffix(".html")
        page = out / "auto_examples" / relative
        if not page.is_file():
            problems.append(f"examples/{script.relative_to(ROOT / 'examples')}: no gallery page")
            continue
        figures = [src for src in parse(page).images if "sphx_glr_" in src and "_thumb" not in src]
        if not figures:
            problems.append(f"{page.relative_to(out)}: no figure (did the example run?)")
    return problems


def check_links(out: Path) -> list[str]:
    """Every relative link and image of every page points to a file of the build (and to an id in it)."""
    problems = []
    pages = {path: parse(path) for path in out.rglob("*.html")}
    for path, page in pages.items():
        for link in page.links + page.images:
            parts = urlsplit(link)
            if parts.scheme or link.startswith(("//", "data:", "mailto:")):
                continue
            target = (path.parent / unquote(parts.path)).resolve() if parts.path else path
            if target.is_dir():
                target = target / "index.html"
            if not target.exists():
                problems.append(f"{path.relative_to(out)}: broken link {link}")
            elif parts.fragment and target.suffix == ".html":
                ids = pages[target].ids if target in pages else parse(target).ids
                if unquote(parts.fragment) not in ids:
                    problems.append(f"{path.relative_to(out)}: no anchor #{parts.fragment} in {link}")
    return problems


# ---------------------------------------------------------------------------------------------- Chromium

#: A page that opens another in a frame, waits for its images and writes what it found into its own DOM.
PROBE = """<!DOCTYPE html><html><body><pre id="result">pending</pre>
<iframe id="page" src="{url}" width="1280" height="2400"></iframe>
<script>
const frame = document.getElementById("page");
frame.addEventListener("load", () => {{
  const doc = frame.contentDocument;
  const images = Array.from(doc.images);
  const waits = images.map(img => {{
    img.loading = "eager";
    return img.complete ? Promise.resolve() : new Promise(done => {{
      img.addEventListener("load", done); img.addEventListener("error", done); setTimeout(done, 8000); }});
  }});
  Promise.all(waits).then(() => {{
    const broken = images.filter(img => !(img.complete && img.naturalWidth > 0)).map(img => img.src.slice(0, 80));
    const headings = Array.from(doc.querySelectorAll("h1, h2")).map(h => [h.tagName.toLowerCase(),
      h.textContent.replace(/[#\\u00b6]/g, "").trim()]);
    document.getElementById("result").textContent = JSON.stringify({{images: images.length, broken, headings}});
  }});
}});
</script></body></html>
"""


def chromium() -> str:
    path = shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(path).exists():
        pytest.fail("headless Chromium is missing: Debian's chromium package, which .ci/run installs when missing "
                    "(apt-get install -y chromium)")
    return path


def run_chromium(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile:  # a new empty profile each time
        return subprocess.run([chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                              capture_output=True, text=True, timeout=timeout)


def render(page: Path, work: Path) -> tuple[dict, Path]:
    """Open ``page`` in headless Chromium: what its DOM holds once its images loaded, and a screenshot."""
    probe = work / f"probe-{page.stem}.html"
    probe.write_text(PROBE.format(url=page.as_uri()))
    done = run_chromium("--allow-file-access-from-files", "--virtual-time-budget=20000", "--dump-dom",
                        probe.as_uri())
    dom = done.stdout
    start, end = dom.find('<pre id="result">'), dom.find("</pre>")
    text = html.unescape(dom[start + len('<pre id="result">'):end]) if start >= 0 else "pending"
    if text == "pending":
        raise AssertionError(f"{page}: Chromium did not report the page (exit {done.returncode}): {done.stderr[-800:]}")
    shot = work / f"{page.stem}.png"
    done = run_chromium("--window-size=1280,1600", "--hide-scrollbars", f"--screenshot={shot}", page.as_uri())
    if not shot.is_file():
        raise AssertionError(f"{page}: no screenshot (exit {done.returncode}): {done.stderr[-800:]}")
    return json.loads(text), shot


def blank(shot: Path) -> bool:
    """A screenshot that is one colour, or nearly (less than 1 % of its pixels differ from the commonest)."""
    from PIL import Image

    image = Image.open(shot).convert("L").resize((320, 400))
    histogram = image.histogram()
    return max(histogram) > 0.99 * sum(histogram)


def check_rendering(out: Path, report: Path, work: Path) -> list[str]:
    """The pages of :data:`PAGES` and ``report`` render: their headings, no broken image, not blank."""
    problems = []
    pages = {out / name: spec for name, spec in PAGES.items()}
    pages[report] = ("Comparison of controllers", ("Summary", "Scenario nominal", "All runs", "Versions", "Machine"))
    for page, (title, sections) in pages.items():
        try:
            found, shot = render(page, work)
        except (AssertionError, subprocess.TimeoutExpired) as err:
            problems.append(str(err))
            continue
        h1 = [text for tag, text in found["headings"] if tag == "h1"]
        h2 = [text for tag, text in found["headings"] if tag == "h2"]
        if title not in h1:
            problems.append(f"{page.name}: no heading {title!r} (h1: {h1})")
        problems += [f"{page.name}: no section {s!r} (h2: {h2})" for s in sections if s not in h2]
        if found["broken"]:
            problems.append(f"{page.name}: broken images {found['broken']}")
        if blank(shot):
            problems.append(f"{page.name}: the screenshot is blank")
        if page == report and found["images"] < 3:
            problems.append(f"{page.name}: {found['images']} images; the run drew more figures")
    return problems


def comparison_report(work: Path) -> Path:
    """``report.html`` of a short comparison run by the command line."""
    out = work / "results"
    done = subprocess.run([sys.executable, "-m", "experiments", "compare", "--scenarios", "nominal,offset",
                           "--controllers", "open_loop,nmpc", "--duration", "1", "--jobs", "1", "--quiet",
                           "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return out / "report.html"


# ---------------------------------------------------------------------------------------------- the test


def test_the_documentation_builds_and_renders(tmp_path):
    chromium()  # fail first, before minutes of building, when it is missing
    out, doctrees = tmp_path / "html", tmp_path / "doctrees"
    build = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
                            "-d", str(doctrees), str(DOCS), str(out)], cwd=ROOT, capture_output=True, text=True,
                           timeout=1800)
    assert build.returncode == 0, f"sphinx-build -W failed:\n{build.stderr[-6000:]}"
    report = comparison_report(tmp_path)
    problems = (check_api(out) + check_tables(out) + check_generated_tables() + check_gallery(out)
                + check_links(out) + check_rendering(out, report, tmp_path))
    assert not problems, "\n".join(problems)


def test_the_page_parser_reads_tables_links_and_headings():
    page = Page()
    page.feed('<h1>Title<a class="headerlink" href="#t">#</a></h1><table class="x wmr-keys wmr-a"><tr><th>key</th>'
              '<th>what</th></tr><tr><td><code>k1</code></td><td>one</td></tr><tr><td>k2</td><td>two</td></tr>'
              '</table><img src="a.png"><p id="p1">x</p>')
    assert page.headings == [("h1", "Title")]
    assert first_column(page, "wmr-a") == ["k1", "k2"]
    assert page.images == ["a.png"] and "#t" in page.links and "p1" in page.ids


def test_a_blank_screenshot_is_told_from_a_page(tmp_path):
    from PIL import Image, ImageDraw

    white = Image.new("RGB", (640, 800), "white")
    white.save(tmp_path / "white.png")
    drawn = white.copy()
    ImageDraw.Draw(drawn).rectangle((40, 40, 600, 300), fill="black")
    drawn.save(tmp_path / "drawn.png")
    assert blank(tmp_path / "white.png") and not blank(tmp_path / "drawn.png")
