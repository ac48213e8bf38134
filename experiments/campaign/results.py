"""The results of a campaign: the table (Parquet and CSV, written as rows arrive), the summary and the figures.

Files in the output folder:

- ``results.csv``: one row per (sample, controller), appended line by line as
  results arrive (the journal ``--resume`` reads), rewritten sorted at the end;
- ``results.parquet``: the same table (pyarrow), rewritten atomically (temp
  file, ``os.replace``) every few seconds and at the end;
- ``campaign.json``: the campaign, checked by ``--resume``;
- ``summary.json`` / ``summary.csv``: one row per controller (:func:`summarise`);
- ``ecdf_rms_error.png``, ``error_vs_parameters.png``, ``solve_times.png``.

Columns (:func:`columns`): ``sample``, ``controller``, ``status`` (``ok``,
``error``: the run raised, ``lost``: its worker died too often, ``invalid``: the
scenario rejected the sampled values), ``error``, ``success``, the sampled
values (``plant.m``, ``initial_offset.0``, ...), every field of
:class:`experiments.metrics.Metrics`, ``solve_time_mean_ms``, ``run_time_s``,
``build_time_s`` (controller construction in this task, 0 when cached),
``worker`` and ``plant``. Failed rows have empty metrics.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from dataclasses import fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import CampaignError
from ..metrics import Metrics
from ..plots import colour
from .spec import CampaignSpec

#: Columns that come from the wall clock or the machine (everything else repeats exactly).
TIMING_COLUMNS = ("solve_time_median_ms", "solve_time_p95_ms", "solve_time_max_ms", "solve_time_mean_ms",
                  "run_time_s", "build_time_s", "worker")
STATUSES = ("ok", "error", "lost", "invalid")
#: Seconds between rewrites of results.parquet while a campaign runs.
PARQUET_INTERVAL_S = 2.0
_UNITS = {"m": "kg", "J": "kg m²", "L": "m", "r": "m", "d": "m", "b": "m", "wheelbase": "m",
          "initial_offset.0": "m", "initial_offset.1": "m", "initial_offset.2": "rad", "torque_limit": "N m",
          "noise_position": "m", "noise_heading": "rad", "disturbance_window.0": "s", "disturbance_window.1": "s"}


def columns(spec: CampaignSpec) -> dict[str, str]:
    """Column name -> type (``int``, ``float``, ``str``, ``bool``) of the table of ``spec``."""
    cols = {"sample": "int", "controller": "str", "status": "str", "error": "str", "success": "bool"}
    for p in spec.parameters:
        cols.update({c: "int" if p.integer else "float" for c in p.columns})
    cols.update({f.name: "int" if f.type in ("int", int) else "float" for f in fields(Metrics)})
    cols.update(solve_time_mean_ms="float", run_time_s="float", build_time_s="float", worker="str", plant="str")
    return cols


def failed_row(spec: CampaignSpec, sample: int, controller: str, status: str, error: str) -> dict[str, Any]:
    """The row of a run that did not finish: the sampled values, no metrics."""
    row: dict[str, Any] = dict.fromkeys(columns(spec))
    row.update(sample=sample, controller=controller, status=status, error=error, success=False, build_time_s=0.0,
               worker="", plant=spec.plant.label)
    row.update(spec.row_values(spec.draw(sample)))
    return row


def _parse(value: str, kind: str) -> Any:
    if value == "" and kind != "str":
        return None
    if kind == "int":
        return int(value)
    if kind == "float":
        return float(value)
    if kind == "bool":
        return value == "True"
    return value


class ResultsTable:
    """The table of a campaign in ``out_dir``, appended row by row (see the module docstring).

    Parameters
    ----------
    resume : bool
        Keep the rows already there (the folder must hold the same campaign, any number of samples);
        without it the folder must hold no results.
    """

    def __init__(self, out_dir: Path, spec: CampaignSpec, resume: bool = False) -> None:
        self.out_dir, self.spec = Path(out_dir), spec
        self.columns = columns(spec)
        self.csv_path, self.parquet_path = self.out_dir / "results.csv", self.out_dir / "results.parquet"
        self._spec_path = self.out_dir / "campaign.json"
        self._rows: dict[tuple[int, str], dict[str, Any]] = {}
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._lock = _lock_folder(self.out_dir)
        try:
            self._open(resume)
        except BaseException:
            self._lock.close()
            raise

    def _open(self, resume: bool) -> None:
        spec = self.spec
        exists = self._has_rows()
        if exists and not resume:
            raise CampaignError(f"{self.out_dir} already holds campaign results; pass --resume to continue them "
                                "or choose another --out")
        if exists:
            self._load()
        elif self.csv_path.exists():
            self.csv_path.unlink()
        self._spec_path.write_text(json.dumps({"fingerprint": spec.fingerprint(), **spec.plain()}, indent=2) + "\n")
        new = not self.csv_path.exists()
        self._fh = self.csv_path.open("a", newline="")
        self._writer = csv.writer(self._fh)
        if new:
            self._writer.writerow(self.columns)
            self._fh.flush()
        self._parquet_written = time.monotonic()

    def _has_rows(self) -> bool:
        """results.csv holds at least one row (a folder with only a header is empty)."""
        if not self.csv_path.exists():
            return False
        with self.csv_path.open() as fh:
            return sum(1 for _ in zip(range(2), fh)) > 1

    def _load(self) -> None:
        if self._spec_path.exists():
            try:
                old = json.loads(self._spec_path.read_text()).get("fingerprint")
            except (OSError, ValueError) as err:
                raise CampaignError(f"cannot read {self._spec_path}: {err}") from None
            if old != self.spec.fingerprint():
                raise CampaignError(f"{self.out_dir} holds another campaign (its campaign.json differs from this one "
                                    "in more than the number of samples); choose another --out")
        if not self.csv_path.exists():
            return
        text = self.csv_path.read_text()
        if text and not text.endswith("\n"):  # a line cut by the interruption: dropped, then appended after
            text = text[:text.rfind("\n") + 1]
            self.csv_path.write_text(text)
        reader = csv.reader(text.splitlines())
        header = next(reader, None)
        if header is not None and tuple(header) != tuple(self.columns):
            raise CampaignError(f"{self.csv_path} has other columns than this campaign's; choose another --out")
        if header is None:
            self.csv_path.unlink()
            return
        kinds = list(self.columns.values())
        for line in reader:
            if len(line) != len(kinds):
                continue
            row = {name: _parse(v, k) for (name, k), v in zip(self.columns.items(), line)}
            self._rows.setdefault((row["sample"], row["controller"]), row)

    @property
    def done(self) -> set[tuple[int, str]]:
        """(sample, controller) pairs that have a row."""
        return set(self._rows)

    def append(self, row: dict[str, Any]) -> None:
        """Add ``row`` to the table and to results.csv (flushed); results.parquet every few seconds."""
        key = (row["sample"], row["controller"])
        if key in self._rows:
            return
        self._rows[key] = {c: row.get(c) for c in self.columns}
        self._writer.writerow(["" if row.get(c) is None else row[c] for c in self.columns])
        self._fh.flush()
        if time.monotonic() - self._parquet_written > PARQUET_INTERVAL_S:
            self._write_parquet()

    def rows(self) -> list[dict[str, Any]]:
        """The rows sorted by sample, then by the campaign's controller order."""
        order = {c: k for k, c in enumerate(self.spec.controller_names)}
        return sorted(self._rows.values(), key=lambda r: (r["sample"], order.get(r["controller"], len(order))))

    def _write_parquet(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        types = {"int": pa.int64(), "float": pa.float64(), "str": pa.string(), "bool": pa.bool_()}
        schema = pa.schema([(name, types[kind]) for name, kind in self.columns.items()])
        tmp = self.parquet_path.with_suffix(".parquet.tmp")
        pq.write_table(pa.Table.from_pylist(self.rows(), schema=schema), tmp)
        os.replace(tmp, self.parquet_path)
        self._parquet_written = time.monotonic()

    def close(self) -> None:
        """Write results.parquet and rewrite results.csv sorted (both atomically); release the folder."""
        try:
            self._fh.close()
            self._write_parquet()
            tmp = self.csv_path.with_suffix(".csv.tmp")
            try:
                with tmp.open("w", newline="") as fh:
                    writer = csv.writer(fh)
                    writer.writerow(self.columns)
                    for row in self.rows():
                        writer.writerow(["" if row[c] is None else row[c] for c in self.columns])
                os.replace(tmp, self.csv_path)
            finally:
                tmp.unlink(missing_ok=True)
        finally:
            self._lock.close()

    def abandon(self) -> None:
        """Stop writing after a failure, keeping results.csv as the journal ``--resume`` reads (a line cut
        by a full disk is dropped then); raises nothing, releases the folder."""
        try:
            self._fh.close()
        except OSError:
            pass
        finally:
            self._lock.close()


#: The lock file of a campaign folder (held by the campaign writing into it).
LOCK_FILE = ".campaign.lock"


def _lock_folder(out_dir: Path) -> Any:
    """An exclusive lock on ``out_dir`` (an open lock file; closing it releases the lock), or a CampaignError
    when another campaign holds it."""
    import fcntl

    path = out_dir / LOCK_FILE
    fh = path.open("a+")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        raise CampaignError(f"another campaign is writing into {out_dir} (it holds {path}); wait for it to end "
                            "or choose another --out") from None
    except OSError:
        fh.close()
        raise
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    return fh


def read_results(out_dir: str | Path) -> list[dict[str, Any]]:
    """The rows of ``out_dir/results.parquet`` as dicts."""
    import pyarrow.parquet as pq

    return list(pq.read_table(Path(out_dir) / "results.parquet").to_pylist())


# ------------------------------------------------------------------------------------------------ summary
def summarise(spec: CampaignSpec, rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per controller.

    Keys: ``runs``, ``finished`` (status ok), ``errors``, ``lost``, ``invalid``, ``success_rate``
    (finished, no fallback step and RMS error after 2 s <= ``success_rms_error_m``, over all runs),
    ``rms_error_{median,p95,worst}_m`` and ``rms_error_after_2s_{median,p95,worst}_m`` (finished
    runs), ``max_error_worst_m``, ``p_beats_open_loop`` (the fraction of samples where both
    finished and this controller's RMS error is below the open loop's; None without open_loop),
    ``fallback_steps`` and ``runs_with_fallbacks``, and the solve times: the median of the runs'
    median step times, the 95th percentile of their p95 and the largest step.
    """
    by = {(r["sample"], r["controller"]): r for r in rows}
    # the open-loop baseline: the first controller that ignores the measured state
    baseline = next((c.name for c in spec.controllers if not c.needs_state), None)
    out = []
    for name in spec.controller_names:
        mine = [r for r in rows if r["controller"] == name]
        ok = [r for r in mine if r["status"] == "ok"]
        rms = np.array([r["rms_position_error_m"] for r in ok], dtype=float)
        late = np.array([r["rms_position_error_after_2s_m"] for r in ok], dtype=float)
        beats = None
        if baseline is not None and name != baseline:
            pairs = [(r["rms_position_error_m"], by[(r["sample"], baseline)]["rms_position_error_m"])
                     for r in ok if by.get((r["sample"], baseline), {}).get("status") == "ok"]
            beats = float(np.mean([a < b for a, b in pairs])) if pairs else None
        row: dict[str, Any] = {
            "controller": name, "runs": len(mine), "finished": len(ok),
            **{s + ("s" if s == "error" else ""): sum(r["status"] == s for r in mine) for s in STATUSES[1:]},
            "success_rate": float(np.mean([bool(r["success"]) for r in mine])) if mine else None,
            **_stats("rms_error", rms), **_stats("rms_error_after_2s", late),
            "max_error_worst_m": _worst(np.array([r["max_position_error_m"] for r in ok], dtype=float)),
            "p_beats_open_loop": beats,
            "fallback_steps": int(sum(r["failures"] for r in ok)),
            "runs_with_fallbacks": int(sum(r["failures"] > 0 for r in ok)),
            "solve_time_median_ms": _pct([r["solve_time_median_ms"] for r in ok], 50),
            "solve_time_p95_ms": _pct([r["solve_time_p95_ms"] for r in ok], 95),
            "solve_time_max_ms": _worst(np.array([r["solve_time_max_ms"] for r in ok], dtype=float)),
        }
        out.append(row)
    return out


def _stats(prefix: str, values: np.ndarray) -> dict[str, float | None]:
    return {f"{prefix}_median_m": _pct(values, 50), f"{prefix}_p95_m": _pct(values, 95),
            f"{prefix}_worst_m": _worst(values)}


def _pct(values: Any, q: float) -> float | None:
    arr = np.asarray(values, dtype=float)
    arr = arr[np.isfinite(arr)]
    return float(np.percentile(arr, q)) if arr.size else None


def _worst(values: np.ndarray) -> float | None:
    arr = values[np.isfinite(values)]
    return float(arr.max()) if arr.size else None


def write_summary(summary: Sequence[dict[str, Any]], out_dir: Path) -> list[Path]:
    """``summary.json`` and ``summary.csv`` in ``out_dir``."""
    out_dir = Path(out_dir)
    path_json, path_csv = out_dir / "summary.json", out_dir / "summary.csv"
    path_json.write_text(json.dumps(list(summary), indent=2) + "\n")
    with path_csv.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(summary[0]) if summary else ["controller"])
        writer.writeheader()
        writer.writerows({k: "" if v is None else v for k, v in row.items()} for row in summary)
    return [path_json, path_csv]


def format_summary(summary: Sequence[dict[str, Any]]) -> str:
    """A markdown table of the summary, errors in mm."""
    head = ["controller", "runs", "failed", "success", "RMS err median / p95 / worst [mm]",
            "RMS err > 2 s median / p95 / worst [mm]", "P(beats open loop)", "fallback steps",
            "solve median / p95 / max [ms]"]

    def mm(row: dict[str, Any], prefix: str) -> str:
        values = [row[f"{prefix}_{s}_m"] for s in ("median", "p95", "worst")]
        return " / ".join("-" if v is None else f"{1e3 * v:.0f}" if v >= 0.1 else f"{1e3 * v:.3g}" for v in values)

    def num(value: Any, fmt: str) -> str:
        return "-" if value is None else fmt.format(value)

    lines = [head]
    for r in summary:
        lines.append([r["controller"], str(r["runs"]), str(r["runs"] - r["finished"]), num(r["success_rate"], "{:.1%}"),
                      mm(r, "rms_error"), mm(r, "rms_error_after_2s"), num(r["p_beats_open_loop"], "{:.1%}"),
                      str(r["fallback_steps"]),
                      " / ".join(num(r[k], "{:.3g}") for k in ("solve_time_median_ms", "solve_time_p95_ms",
                                                               "solve_time_max_ms"))])
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    text = ["| " + " | ".join(c.ljust(w) for c, w in zip(line, widths)) + " |" for line in lines]
    text.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(text)


# ------------------------------------------------------------------------------------------------ figures
def _label(column: str) -> str:
    field = column.split(".", 1)[1] if column.startswith(("plant.", "model.")) else column
    unit = _UNITS.get(column, _UNITS.get(field))
    names = {"initial_offset.0": "start offset dx", "initial_offset.1": "start offset dy",
             "initial_offset.2": "start offset dphi"}
    return f"{names.get(column, column)} [{unit}]" if unit else names.get(column, column)


def _controller_value(spec: CampaignSpec, column: str) -> float | None:
    """The controllers' value of a sampled plant parameter (None for other columns)."""
    group, _, field = column.partition(".")
    return float(getattr(spec.scenario.model, field)) if group == "plant" else None


def write_figures(spec: CampaignSpec, rows: Sequence[dict[str, Any]], out_dir: Path) -> list[Path]:
    """The campaign's figures (see the module docstring); none without finished runs."""
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok:
        return []
    return [plot_ecdf(spec, ok, Path(out_dir) / "ecdf_rms_error.png"),
            *([plot_parameters(spec, ok, Path(out_dir) / "error_vs_parameters.png")] if spec.parameters else []),
            plot_solve_times(spec, ok, Path(out_dir) / "solve_times.png")]


def _finite(value: Any) -> bool:
    """A number to draw (an empty metric is None or NaN)."""
    return value is not None and math.isfinite(value)


def _pyplot() -> Any:
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path, dpi: int = 110) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    _pyplot().close(fig)
    return path


def plot_ecdf(spec: CampaignSpec, rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Empirical CDF of the RMS position error per controller: whole run and after 2 s."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, what in ((axes[0], "rms_position_error_m", "whole run"),
                          (axes[1], "rms_position_error_after_2s_m", "after 2 s")):
        drawn = False
        for j, name in enumerate(spec.controller_names):
            values = np.sort([r[key] for r in rows if r["controller"] == name and _finite(r[key])])
            if values.size:
                drawn = True
                ax.step(np.maximum(values, 1e-9), np.arange(1, values.size + 1) / values.size, where="post",
                        color=colour(name, j), lw=max(0.9, 2.6 - 0.7 * j), label=f"{name} ({values.size} runs)")
        if key.endswith("after_2s_m"):
            ax.axvline(spec.success_rms_error_m, color="k", ls=":", lw=1,
                       label=f"success threshold {1e3 * spec.success_rms_error_m:g} mm")
        if drawn:
            ax.set_xscale("log")
        else:  # e.g. runs of at most 2 s have no error after 2 s
            ax.text(0.5, 0.5, "no finished run has this error\n(runs shorter than 2 s?)", ha="center",
                    va="center", transform=ax.transAxes)
        ax.set(xlabel="RMS position error [m]", ylabel="fraction of runs with a smaller error", ylim=(0, 1.02),
               title=f"ECDF of the RMS position error ({what})")
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(f"campaign {spec.name}: {spec.samples} samples of scenario {spec.base_scenario!r}, "
                 f"plant {spec.plant.label}", fontsize=10)
    return _save(fig, path)


def plot_parameters(spec: CampaignSpec, rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """RMS position error (whole run, after 2 s) against each sampled value, one panel per value."""
    plt = _pyplot()
    cols = spec.parameter_columns
    metrics = [(key, what) for key, what in (("rms_position_error_m", "RMS error"),
                                             ("rms_position_error_after_2s_m", "RMS error after 2 s"))
               if any(_finite(r[key]) for r in rows)]  # runs of at most 2 s have no error after 2 s
    fig, axes = plt.subplots(max(1, len(metrics)), len(cols), figsize=(max(6.0, 2.8 * len(cols)),
                             3.0 * max(1, len(metrics))), squeeze=False, sharey="row")
    for k, column in enumerate(cols):
        if not metrics:
            axes[0, k].text(0.5, 0.5, "no finished run has an error", ha="center", va="center",
                            transform=axes[0, k].transAxes)
            axes[0, k].set_xlabel(_label(column))
        for row_index, (key, what) in enumerate(metrics):
            ax = axes[row_index, k]
            for j, name in enumerate(spec.controller_names):
                mine = [r for r in rows if r["controller"] == name and _finite(r[key])]
                ax.scatter([r[column] for r in mine], [max(r[key], 1e-9) for r in mine], s=14, alpha=0.6,
                           marker="o^sv"[j % 4], facecolors="none" if j else colour(name, j),
                           edgecolors=colour(name, j), label=name if k == 0 else None)
            known = _controller_value(spec, column)
            if known is not None:
                ax.axvline(known, color="k", ls=":", lw=1, label="the controllers' model" if k == 0 else None)
            ax.set_yscale("log")
            ax.grid(alpha=0.3, which="both")
            if k == 0:
                ax.set_ylabel(f"{what} [m]")
            if row_index == len(metrics) - 1:
                ax.set_xlabel(_label(column))
    if metrics:
        axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(f"campaign {spec.name}: position error against each sampled value ({len(rows)} runs, plant "
                 f"{spec.plant.label})", fontsize=10)
    return _save(fig, path, dpi=90)


def plot_solve_times(spec: CampaignSpec, rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """Distribution over the runs of each run's median, p95 and largest step time, per controller."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.2))
    stats = (("solve_time_median_ms", "median"), ("solve_time_p95_ms", "p95"), ("solve_time_max_ms", "max"))
    names = spec.controller_names
    width = 0.8 / len(stats)
    for s, (key, what) in enumerate(stats):
        data = [np.maximum([r[key] for r in rows if r["controller"] == name and _finite(r[key])] or [np.nan], 1e-4)
                for name in names]
        pos = [j + (s - 1) * width for j in range(len(names))]
        box = ax.boxplot(data, positions=pos, widths=0.85 * width, whis=(5, 95), patch_artist=True,
                         manage_ticks=False, medianprops={"color": "k"}, flierprops={"markersize": 2})
        for patch, name in zip(box["boxes"], names):
            patch.set_facecolor(colour(name, names.index(name)))
            patch.set_alpha((0.35, 0.65, 0.95)[s])
        ax.plot([], [], "s", color="0.5", alpha=(0.35, 0.65, 0.95)[s], label=f"per-run {what} step time")
    ax.set_yscale("log")
    ax.set_xticks(range(len(names)), names)
    ax.set(ylabel="controller step time [ms]",
           title=f"campaign {spec.name}: solve times over {len(rows)} runs (boxes: quartiles, whiskers: 5-95 %)")
    ax.grid(alpha=0.3, axis="y", which="both")
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)
