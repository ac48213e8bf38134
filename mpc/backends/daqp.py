"""DAQP's exit flags (``daqp.dev``): one map to the controllers' statuses and to words, for every user of DAQP."""

from __future__ import annotations

from ..contract import Status

#: Exit flags that mean a solution (1 optimal, 2 soft optimal).
DAQP_SOLVED = (1, 2)
#: Exit flags as controller statuses: other flags are failures.
DAQP_STATUS: dict[int, Status] = {1: Status.SOLVED, 2: Status.SOLVED, -1: Status.INFEASIBLE_FALLBACK}
#: Exit flags in words (for messages).
DAQP_WORDS = {1: "optimal", 2: "soft optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
              -4: "iteration limit", -5: "non-convex", -6: "initial working set overdetermined"}
