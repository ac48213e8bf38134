"""Tables and self-contained HTML reports of comparisons and campaigns.

Tables are rendered by `tabulate <https://pypi.org/project/tabulate/>`_ in one of
:data:`TABLE_FORMATS`: ``"text"`` (aligned columns for a terminal),
``"markdown"`` (a pipe table, as in the documentation) or ``"html"``.

A report is one HTML file readable without a server and without the folder
beside it: the figures (PNG) are embedded as base64 data URIs, animations (GIF)
are linked beside it. :func:`write_comparison_report` writes
``report.html`` of a comparison (:func:`experiments.compare.write_outputs`
calls it): the summary table, each scenario's description and settings and
its figures, the figures of all runs, the package versions and the machine.
:func:`write_campaign_report` writes ``report.html`` into a campaign's folder
from the files the campaign left there (``campaign.json``, ``summary.json``,
``results.csv``, the figures).
"""

from __future__ import annotations

import base64
import csv
import html
import json
import math
import os
import platform
import subprocess
import sys
from dataclasses import fields, is_dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from tabulate import tabulate

#: Table formats of :func:`render_table` (the ``--format`` of ``compare`` and ``bench``) -> tabulate's names.
TABLE_FORMATS: dict[str, str] = {"text": "simple", "markdown": "pipe", "html": "html"}
#: Packages whose versions a report lists (those installed).
REPORTED_PACKAGES = ("wmr-mpc", "casadi", "numpy", "scipy", "osqp", "daqp", "control", "matplotlib", "dask",
                     "distributed", "pyarrow", "tabulate")
#: File name of a report.
REPORT_NAME = "report.html"


def render_table(headers: Sequence[str], rows: Iterable[Sequence[Any]], fmt: str = "text",
                 align: Sequence[str] | None = None) -> str:
    """``rows`` under ``headers`` as a table in format ``fmt`` (a key of :data:`TABLE_FORMATS`).

    Cells are shown as given (``str(cell)``: format numbers before), so every format shows the same
    digits; in markdown a ``|`` inside a cell is escaped (``\\|``). ``align`` holds one of
    ``"left"``, ``"right"``, ``"center"`` per column (default: left).

    Raises
    ------
    ValueError
        ``fmt`` is not a table format, or ``align`` has not one entry per column.
    """
    if fmt not in TABLE_FORMATS:
        raise ValueError(f"fmt={fmt!r}: expected one of {tuple(TABLE_FORMATS)}")
    cells = [[str(c) for c in row] for row in rows]
    headers = [str(h) for h in headers]
    if align is not None and len(align) != len(headers):
        raise ValueError(f"align has {len(align)} entries; expected one per column ({len(headers)})")
    if fmt == "markdown":  # a bar inside a cell would end it
        cells = [[c.replace("|", "\\|") for c in row] for row in cells]
        headers = [h.replace("|", "\\|") for h in headers]
    return tabulate(cells, headers=headers, tablefmt=TABLE_FORMATS[fmt], disable_numparse=True,
                    colalign=tuple(align) if align is not None else None)


# ---------------------------------------------------------------------------------------------- environment


def environment() -> dict[str, dict[str, str]]:
    """The versions of Python and the reported packages and a description of the machine.

    Returns ``{"versions": {name: version}, "machine": {what: value}}``; the source's git commit is
    among the versions when the package runs from a git checkout.
    """
    versions = {"python": sys.version.split()[0]}
    for name in REPORTED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    commit = _git_commit()
    if commit:
        versions["source commit"] = commit
    machine = {"platform": platform.platform(), "processor": _processor_name(),
               "cores": str(os.cpu_count() or "?"), "memory": _memory()}
    return {"versions": versions, "machine": machine}


def _git_commit() -> str:
    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return ""
    try:
        done = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty"], capture_output=True,
                              text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return ""
    return done.stdout.strip() if done.returncode == 0 else ""


def _processor_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory() -> str:
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):
        return "?"
    return f"{total / 2**30:.1f} GiB"


# ---------------------------------------------------------------------------------------------- HTML pieces

_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2rem auto; max-width: 80rem;
       padding: 0 1rem; color: #1a1a1a; background: #ffffff; line-height: 1.45; }
h1 { border-bottom: 2px solid #2a5db0; padding-bottom: .3rem; }
h2 { margin-top: 2.2rem; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: .8rem 0; font-size: .88rem; }
th, td { border: 1px solid #c8c8c8; padding: .25rem .5rem; text-align: left; vertical-align: top; }
th { background: #eef2f8; }
tr:nth-child(even) td { background: #fafafa; }
figure { display: inline-block; margin: .5rem 1rem .5rem 0; }
figure img { max-width: 38rem; width: 100%; border: 1px solid #ddd; }
figcaption { font-size: .85rem; color: #444; }
nav ul { columns: 3; }
.wide { overflow-x: auto; }
.meta { color: #555; font-size: .9rem; }
code { background: #f3f3f3; padding: 0 .2rem; }
"""


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _value(value: Any) -> str:
    """A setting as short text: numbers with up to 6 significant digits, dataclasses by their fields."""
    if isinstance(value, float):
        return "inf" if math.isinf(value) else f"{value:.6g}"
    if isinstance(value, (tuple, list)):
        return "(" + ", ".join(_value(v) for v in value) + ")" if value else "()"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_value(v)}" for k, v in value.items()) + "}" if value else "{}"
    if is_dataclass(value) and not isinstance(value, type):
        return f"{type(value).__name__}(" + ", ".join(f"{f.name}={_value(getattr(value, f.name))}"
                                                      for f in fields(value)) + ")"
    if value is None:
        return "-"
    return str(value)


def _key_value_table(items: Mapping[str, Any]) -> str:
    rows = "".join(f"<tr><th>{_e(k)}</th><td>{_e(_value(v))}</td></tr>" for k, v in items.items())
    return f"<table>{rows}</table>"


def _image(path: Path, caption: str) -> str:
    """A figure: a PNG embedded as base64, anything else (a GIF animation) linked beside the report."""
    if path.suffix.lower() == ".png":
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        img = f'<img src="data:image/png;base64,{data}" alt="{_e(caption)}">'
    else:
        img = f'<a href="{_e(path.name)}">{_e(path.name)} (beside this report)</a>'
    return f"<figure>{img}<figcaption>{_e(caption)}</figcaption></figure>"


def _environment_section(env: Mapping[str, Mapping[str, str]]) -> str:
    return (f'<h2 id="versions">Versions</h2>{_key_value_table(env["versions"])}'
            f'<h2 id="machine">Machine</h2>{_key_value_table(env["machine"])}')


def _page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n<title>{_e(title)}</title>\n'
            f"<style>{_STYLE}</style>\n</head>\n<body>\n{body}\n</body>\n</html>\n")


def _write(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (a temporary name beside it, then renamed)."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------------------------------------- comparison


def scenario_settings(scenario: Any) -> dict[str, Any]:
    """The settings of a :class:`experiments.scenarios.Scenario` shown in a report, by field name.

    Every field but the name and the description; ``mpc`` is the configuration the controllers get
    (``scenario.mpc_config()``), the reference its name or repr.
    """
    out: dict[str, Any] = {}
    for f in fields(scenario):
        if f.name in ("name", "description"):
            continue
        value = getattr(scenario, f.name)
        if f.name == "mpc":
            value = scenario.mpc_config()
        elif f.name == "reference" and not isinstance(value, str):
            value = getattr(value, "name", repr(value))
        out[f.name] = value
    return out


def write_comparison_report(runs: Sequence[Any], out_dir: Path, files: Sequence[Path], summary_table: str,
                            title: str = "Comparison of controllers") -> Path:
    """Write ``report.html`` of a comparison into ``out_dir`` and return its path.

    Parameters
    ----------
    runs : sequence of Run
        The runs (:class:`experiments.compare.Run`: ``scenario``, ``record``), in the order of the
        summary (this module does not import :mod:`experiments.compare`, which imports it).
    out_dir : Path
        The comparison's folder; the report is written there (atomically).
    files : sequence of Path
        The comparison's files: every PNG among them is embedded (a figure named
        ``<scenario>_*.png`` in that scenario's section, the others under "All runs"), every GIF linked.
    summary_table : str
        The summary table as HTML (``format_table(rows, "html")`` of :mod:`experiments.compare`).
    title : str
    """
    out_dir = Path(out_dir)
    scenarios = list(dict.fromkeys(run.record.scenario for run in runs))
    figures = [Path(f) for f in files if Path(f).suffix.lower() in (".png", ".gif")]
    by_scenario: dict[str, list[Path]] = {s: [] for s in scenarios}
    common: list[Path] = []
    for path in figures:
        owner = max((s for s in scenarios if path.name.startswith(f"{s}_")), key=len, default=None)
        (by_scenario[owner] if owner is not None else common).append(path)
    nav = "".join(f'<li><a href="#scenario-{_e(s)}">{_e(s)}</a></li>' for s in scenarios)
    parts = [f"<h1>{_e(title)}</h1>",
             f'<p class="meta">Written {_e(_now())}; {len(runs)} run(s) on {len(scenarios)} scenario(s); '
             f"the files are in the folder of this report.</p>",
             f'<nav><ul><li><a href="#summary">Summary</a></li>{nav}<li><a href="#all-runs">All runs</a></li>'
             f'<li><a href="#versions">Versions</a></li><li><a href="#machine">Machine</a></li></ul></nav>',
             f'<h2 id="summary">Summary</h2><div class="wide">{summary_table}</div>']
    for name in scenarios:
        scenario = next(run.scenario for run in runs if run.record.scenario == name)
        controllers = [run.record.controller for run in runs if run.record.scenario == name]
        parts.append(f'<h2 id="scenario-{_e(name)}">Scenario {_e(name)}</h2>')
        parts.append(f"<p>{_e(scenario.description or '(no description)')}</p>")
        seconds = sorted({round(run.record.steps * run.record.dt, 6) for run in runs if run.record.scenario == name})
        simulated = ", ".join(f"{x:g}" for x in seconds)
        parts.append(f"<p>Controllers: {_e(', '.join(controllers))}; each run {_e(simulated)} s simulated.</p>")
        parts.append(_key_value_table(scenario_settings(scenario)))
        parts += [_image(p, p.stem.removeprefix(f"{name}_").replace("_", " ")) for p in by_scenario[name]]
    parts.append('<h2 id="all-runs">All runs</h2>')
    parts += [_image(p, p.stem.replace("_", " ")) for p in common] or ["<p>(no figure of all runs)</p>"]
    parts.append(_environment_section(environment()))
    return _write(out_dir / REPORT_NAME, _page(title, "\n".join(parts)))


# ---------------------------------------------------------------------------------------------- campaign

#: Columns of a campaign report's summary table: title and the summary key(s) shown in it.
_CAMPAIGN_COLUMNS = (
    ("controller", ("controller",)), ("runs", ("runs",)), ("finished", ("finished",)),
    ("success", ("success_rate",)),
    ("RMS error median / p95 / worst [mm]", ("rms_error_median_m", "rms_error_p95_m", "rms_error_worst_m")),
    ("RMS error after 2 s median / p95 / worst [mm]",
     ("rms_error_after_2s_median_m", "rms_error_after_2s_p95_m", "rms_error_after_2s_worst_m")),
    ("P(beats open loop)", ("p_beats_open_loop",)), ("fallback steps", ("fallback_steps",)),
    ("solve median / p95 / max [ms]", ("solve_time_median_ms", "solve_time_p95_ms", "solve_time_max_ms")),
)


def _campaign_cell(key: str, value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if key.endswith("_m") and isinstance(value, (int, float)):
        return f"{1e3 * value:.3g}"
    if key in ("success_rate", "p_beats_open_loop"):
        return f"{value:.1%}"
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


def campaign_summary_table(summary: Sequence[Mapping[str, Any]], fmt: str = "html") -> str:
    """The summary rows of a campaign (one per controller, ``summary.json``) as a table in format ``fmt``."""
    rows = [[" / ".join(_campaign_cell(k, row.get(k)) for k in keys) for _, keys in _CAMPAIGN_COLUMNS]
            for row in summary]
    align = ["left"] + ["right"] * (len(_CAMPAIGN_COLUMNS) - 1)
    return render_table([title for title, _ in _CAMPAIGN_COLUMNS], rows, fmt, align)


def write_campaign_report(folder: str | Path, summary: Sequence[Mapping[str, Any]] | None = None,
                          title: str | None = None) -> Path:
    """Write ``report.html`` into a campaign's output folder and return its path.

    Read from the folder: ``campaign.json`` (the campaign's description), ``summary.json`` (unless
    ``summary`` is given: one row per controller, as :func:`experiments.campaign.summarise` makes),
    ``results.csv`` (the runs' statuses) and every ``*.png`` figure, embedded. The report holds the
    summary table, the full summary, the campaign's settings, the figures, the versions and the machine.

    Raises
    ------
    ValueError
        ``folder`` is not a folder or holds no ``campaign.json`` (not a campaign's output).
    """
    folder = Path(folder)
    spec_path = folder / "campaign.json"
    if not folder.is_dir() or not spec_path.is_file():
        raise ValueError(f"folder={str(folder)!r}: expected a campaign's output folder (with campaign.json)")
    spec = json.loads(spec_path.read_text())
    if summary is None:
        summary_path = folder / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.is_file() else []
    statuses: dict[str, int] = {}
    results = folder / "results.csv"
    if results.is_file():
        with results.open(newline="") as fh:
            for row in csv.DictReader(fh):
                statuses[row.get("status", "?")] = statuses.get(row.get("status", "?"), 0) + 1
    name = spec.get("name", folder.name)
    title = title or f"Campaign {name}"
    settings = {k: v for k, v in spec.items() if k not in ("name", "description")}
    full = render_table(list(summary[0]) if summary else ["controller"],
                        [[_campaign_cell(k, v) for k, v in row.items()] for row in summary], "html")
    figures = sorted(folder.glob("*.png"))
    parts = [f"<h1>{_e(title)}</h1>",
             f'<p class="meta">Written {_e(_now())} from the files in {_e(folder.name)}/.</p>',
             f"<p>{_e(spec.get('description') or '(no description)')}</p>",
             '<nav><ul><li><a href="#summary">Summary</a></li><li><a href="#settings">Settings</a></li>'
             '<li><a href="#figures">Figures</a></li><li><a href="#versions">Versions</a></li>'
             '<li><a href="#machine">Machine</a></li></ul></nav>',
             f'<h2 id="summary">Summary</h2><div class="wide">{campaign_summary_table(summary)}</div>',
             "<p>Runs by status: " + (_e(", ".join(f"{k} {v}" for k, v in sorted(statuses.items()))) or "-")
             + ".</p>",
             f'<details><summary>Every summary column</summary><div class="wide">{full}</div></details>',
             f'<h2 id="settings">Settings</h2>{_key_value_table(settings)}',
             '<h2 id="figures">Figures</h2>',
             *([_image(p, p.stem.replace("_", " ")) for p in figures] or ["<p>(no figure)</p>"]),
             _environment_section(environment())]
    return _write(folder / REPORT_NAME, _page(title, "\n".join(parts)))
