"""
The experiments' helpers
========================

The comparison is built from pieces you can use in your own scripts: :func:`experiments.start_state`
(the start, offset from the reference), :func:`experiments.run_closed_loop` (any controller against a
plant), :func:`experiments.compute_metrics` and the figures of :mod:`experiments.plots`.
Run: ``python examples/more/experiment_helpers.py``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import matplotlib.image as mpimg
import matplotlib.pyplot as plt

from experiments.metrics import compute_metrics
from experiments.plots import plot_paths, plot_torques
from experiments.runner import run_closed_loop, start_state
from models import diff_drive, figure_eight
from mpc import LinearMPC, MPCConfig, OpenLoop

model, reference, config = diff_drive(), figure_eight(), MPCConfig()
x0 = start_state(model, reference, offset=(0.05, -0.05, 0.2))
records = [run_closed_loop(ctrl, model, reference, 300, config.dt, x0=x0, torque_limit=5e-3)
           for ctrl in (OpenLoop(model, reference, config), LinearMPC(model, reference, config))]
for rec in records:
    print(rec.controller, f"{compute_metrics(rec).rms_position_error_after_2s_m:.2e} m")

# %%
# The figures of ``compare`` are functions that write files; here into a temporary folder, shown below.
with tempfile.TemporaryDirectory() as folder:
    paths = [plot_paths(records, Path(folder) / "my_paths.png"),
             plot_torques(records, Path(folder) / "my_torques.png")]
    for path in paths:
        fig, ax = plt.subplots(figsize=(7, 5.5), constrained_layout=True)
        ax.imshow(mpimg.imread(path))
        ax.set_axis_off()
plt.show()
