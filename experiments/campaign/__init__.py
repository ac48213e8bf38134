"""Monte-Carlo campaigns: robustness statistics over robot parameters, starts, noise and disturbances, on Dask.

``python -m experiments campaign CONFIG.toml`` (or ``--example mismatch``) draws
``samples`` variations of a base scenario (:mod:`experiments.campaign.spec`),
runs every controller on each of them as one Dask task per (sample,
controller) on a local cluster (one worker process per core) or on an existing
one (``--scheduler tcp://host:8786``) (:mod:`experiments.campaign.run`), and
writes the table, the summary per controller and the figures
(:mod:`experiments.campaign.results`) into ``--out``. An interrupted campaign
keeps its finished rows; ``--resume`` runs only the missing ones.

The pieces, for scripts::

    from experiments.campaign import load_campaign, run_campaign
    spec = load_campaign("experiments/campaign/examples/mismatch.toml").with_samples(20)
    result = run_campaign(spec, "results/campaign_mismatch", workers=2)
    result.summary            # one row per controller
"""

from __future__ import annotations

from pathlib import Path

from ..errors import CampaignError, ConfigError
from .results import format_summary, read_results, summarise
from .run import CampaignResult, dask_client, run_campaign, run_sample, run_task
from .sampling import DISTRIBUTIONS, sampled_keys
from .spec import CampaignSpec, PlantChoice, campaign_from_table, check_campaign, default_plant, load_campaign

__all__ = [
    "DISTRIBUTIONS", "EXAMPLES", "CampaignError", "CampaignResult", "CampaignSpec", "PlantChoice",
    "campaign_from_table", "check_campaign", "dask_client", "default_plant", "example_path", "format_summary",
    "load_campaign", "read_results", "run_campaign", "run_sample", "run_task", "sampled_keys", "summarise",
]

_FOLDER = Path(__file__).parent / "examples"
#: Built-in example campaigns (``--example NAME``): name -> TOML file.
EXAMPLES = {path.stem: path for path in sorted(_FOLDER.glob("*.toml"))}


def example_path(name: str) -> Path:
    """The TOML file of the built-in example campaign ``name``."""
    if name not in EXAMPLES:
        raise ConfigError(f"unknown example campaign {name!r}; valid: {', '.join(EXAMPLES)}")
    return EXAMPLES[name]


