"""Closed-loop experiments: the runner, metrics, scenarios, comparisons, campaigns, benchmarks and the CLI.

What a user reaches for first, importable from here::

    from experiments import run_closed_loop, compute_metrics, start_state, run_scenario, SCENARIOS

- :func:`run_closed_loop` / :class:`ClosedLoopRecord` (:mod:`.runner`): any controller, plant,
  sensor and estimator in one loop; :func:`start_state` the robot's start from an offset;
- :func:`compute_metrics` / :class:`Metrics` (:mod:`.metrics`);
- :data:`SCENARIOS`, :class:`Scenario`, :func:`run_scenario` (:mod:`.scenarios`) and
  :func:`load_scenarios` (:mod:`.scenario_files`, TOML files);
- :func:`run_comparison` (:mod:`.compare`): the ``compare`` command as a function;
- :func:`load_campaign`, :func:`run_campaign` (:mod:`.campaign`): Monte-Carlo campaigns on Dask;
- :func:`run_openloop` (:mod:`.textbook`): the textbook's own experiment;
- the exceptions (:mod:`.errors`).

The names are loaded on first use, so that ``python -m experiments --help`` stays fast.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .errors import CampaignError, ConfigError, Interrupted, RunError, UsageError

#: Public name -> the module that defines it.
_HOMES = {
    "run_closed_loop": ".runner", "ClosedLoopRecord": ".runner", "start_state": ".runner",
    "compute_metrics": ".metrics", "Metrics": ".metrics",
    "SCENARIOS": ".scenarios", "Scenario": ".scenarios", "run_scenario": ".scenarios",
    "load_scenarios": ".scenario_files",
    "run_comparison": ".compare",
    "load_campaign": ".campaign", "run_campaign": ".campaign",
    "run_openloop": ".textbook",
}

__all__ = [
    "CampaignError",
    "ClosedLoopRecord",
    "ConfigError",
    "Interrupted",
    "Metrics",
    "RunError",
    "SCENARIOS",
    "Scenario",
    "UsageError",
    "compute_metrics",
    "load_campaign",
    "load_scenarios",
    "run_campaign",
    "run_closed_loop",
    "run_comparison",
    "run_openloop",
    "run_scenario",
    "start_state",
]

if TYPE_CHECKING:
    from .campaign import load_campaign, run_campaign
    from .compare import run_comparison
    from .metrics import Metrics, compute_metrics
    from .runner import ClosedLoopRecord, run_closed_loop, start_state
    from .scenario_files import load_scenarios
    from .scenarios import SCENARIOS, Scenario, run_scenario
    from .textbook import run_openloop


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        value = getattr(importlib.import_module(_HOMES[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_HOMES])
