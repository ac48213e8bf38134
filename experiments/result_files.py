"""The files of a comparison's runs: trajectories and summaries as CSV and JSON, each written atomically.

:func:`atomic_path` is the one way every file of :func:`experiments.compare.write_outputs` is written:
to a temporary name in the folder (``.<name>.partial-<pid>.<ext>``), then renamed onto its final name.
:mod:`experiments.compare` re-exports these names.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from .metrics import heading_error, position_error
from .runner import ClosedLoopRecord

#: The first keys of a summary row (:meth:`experiments.compare.Run.summary`), then its extras.
SUMMARY_KEYS = (
    "controller", "scenario", "rms_position_error_m", "max_position_error_m", "final_position_error_m",
    "rms_position_error_after_2s_m", "rms_heading_error_rad", "control_effort", "max_abs_torque_nm",
    "bound_violations", "solve_time_median_ms", "solve_time_p95_ms", "solve_time_max_ms", "failures", "steps",
)
#: Columns of a trajectory CSV of the differential drive (:func:`trajectory_header` for any robot).
TRAJECTORY_HEADER = (
    "t", "x_ref", "y_ref", "phi_ref", "x", "y", "phi", "v", "omega", "position_error", "heading_error",
    "x_meas", "y_meas", "phi_meas", "v_meas", "omega_meas", "tau_r_cmd", "tau_l_cmd", "tau_r", "tau_l",
    "dist_tau_r", "dist_tau_l", "clipped", "status", "solve_time_ms", "iterations",
)


def trajectory_header(record: ClosedLoopRecord) -> tuple[str, ...]:
    """Columns of the trajectory CSV of ``record``, from its robot's labels.

    Reference pose (x, y, heading of the output point), the output state, the
    errors, the state given to the controller (``_meas``, controller
    coordinates: the estimate when an estimator ran), commanded and applied
    inputs, disturbances, the step's status, solve time and iterations; with
    an estimator also the estimate of the output state (``_est``, comparable
    with the output state), the disturbance estimate, whether the measurement
    was skipped, and the estimator's time.
    """
    states, inputs = record.state_labels, record.input_labels
    pose = [states[i] for i in (*record.position_indices, record.heading_index)]
    estimated: tuple[str, ...] = ()
    if record.estimate_output is not None:
        estimated = (*[f"{s}_est" for s in states], *[f"dist_{u}_est" for u in inputs], "estimate_skipped",
                     "estimator_time_ms")
    return ("t", *[f"{s}_ref" for s in pose], *states, "position_error", "heading_error",
            *[f"{s}_meas" for s in states], *[f"{u}_cmd" for u in inputs], *inputs,
            *[f"dist_{u}" for u in inputs], "clipped", "status", "solve_time_ms", "iterations", *estimated)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed onto ``path`` when the block ends without error.

    The temporary name keeps the extension (matplotlib and Pillow choose the format by it) and is
    removed if the block raises (also on KeyboardInterrupt) or writes nothing. The rename is
    ``os.replace``: atomic, so ``path`` is either its old file or the new, complete one.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        if tmp.exists():
            os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _json_value(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_summary_json(rows: Sequence[dict[str, object]], path: Path) -> Path:
    """``rows`` as a JSON list, written atomically; NaN and inf (e.g. "no torque limit") become null."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps([{k: _json_value(v) for k, v in row.items()} for row in rows], indent=2) + "\n")
    return path


def write_summary_csv(rows: Sequence[dict[str, object]], path: Path) -> Path:
    """``rows`` as CSV, columns in the order of the first row (written atomically)."""
    path = Path(path)
    with atomic_path(path) as tmp, tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else list(SUMMARY_KEYS))
        writer.writeheader()
        writer.writerows(rows)
    return path


def write_trajectory(record: ClosedLoopRecord, path: Path) -> Path:
    """The run sample by sample (:func:`trajectory_csv`), written atomically; positions are the output point's."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(trajectory_csv(record))
    return path


def trajectory_csv(record: ClosedLoopRecord) -> bytes:
    """The file :func:`write_trajectory` writes: a row of :func:`trajectory_header`, then one per sample
    (CSV, ``\\r\\n`` line ends, UTF-8)."""
    pos, head = position_error(record), heading_error(record)
    header = trajectory_header(record)
    pose = [*record.position_indices, record.heading_index]
    with io.StringIO(newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        for k in range(record.t.size):
            row: list[str | int] = [f"{record.t[k]:.6f}", *_g(record.reference_output[k, pose]),
                                    *_g(record.output[k]), f"{pos[k]:.9g}", f"{head[k]:.9g}"]
            if k < record.steps:
                row += [*_g(record.measured[k]), *_g(record.u_command[k]), *_g(record.u_applied[k]),
                        *_g(record.disturbance[k]), int(record.clipped[k]), record.status[k].value,
                        f"{1e3 * record.solve_time[k]:.6g}", int(record.iterations[k])]
                if record.estimate_output is not None:
                    assert record.disturbance_estimate is not None and record.estimate_skipped is not None \
                        and record.estimator_time is not None  # set together
                    row += [*_g(record.estimate_output[k]), *_g(record.disturbance_estimate[k]),
                            int(record.estimate_skipped[k]), f"{1e3 * record.estimator_time[k]:.6g}"]
            else:
                row += [""] * (len(header) - len(row))
            writer.writerow(row)
        return fh.getvalue().encode("utf-8")


def _g(values: np.ndarray) -> list[str]:
    return [f"{v:.12g}" for v in values]
