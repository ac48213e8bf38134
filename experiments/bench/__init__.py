"""Benchmarks: per-step controller time and tracking (``python -m experiments bench``), estimators
(``python -m experiments.bench.estimation``), campaign throughput (``python -m experiments.bench.campaign``) and
the exported RTI's C step (``python -m experiments.bench.export``).

:mod:`.controllers` holds the command ``bench``: every controller variant and horizon on the
figure-eight from the offset start, per-step timing statistics (median, p95, max).
"""

from .controllers import add_arguments, closed_loop_cost, format_rows, run, run_benchmark

__all__ = ["add_arguments", "closed_loop_cost", "format_rows", "run", "run_benchmark"]
