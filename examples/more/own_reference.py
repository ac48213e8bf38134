"""
Your own reference
==================

Any smooth path of the output point, written as a CasADi expression of t (its derivatives by
automatic differentiation), in a built-in scenario: open loop, NMPC and LMPC from the offset start.
Run: ``python examples/more/own_reference.py``.
"""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import matplotlib.pyplot as plt

from experiments.metrics import compute_metrics
from experiments.scenarios import SCENARIOS, run_scenario
from models import reference_from_expression

ellipse = reference_from_expression(  # any smooth axle-midpoint path in t; derivatives by AD
    lambda t: ca.vertcat(1.0 + 0.6 * ca.cos(0.25 * t), 0.8 + 0.3 * ca.sin(0.25 * t)), name="ellipse")
scenario = replace(SCENARIOS["offset"], name="ellipse_offset", reference=ellipse, duration=10.0)
fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
for controller in ("open_loop", "nmpc", "lmpc"):
    record = run_scenario(scenario, controller)
    print(controller, f"RMS error after 2 s {1e3 * compute_metrics(record).rms_position_error_after_2s_m:.4g} mm")
    ax.plot(*record.output[:, :2].T, label=controller)
ax.plot(*record.reference_output[:, :2].T, "k--", lw=1, label="reference")
ax.set_aspect("equal")
ax.set_xlabel("x [m]")
ax.set_ylabel("y [m]")
ax.legend()
plt.show()
