"""The textbook's experiment (Example 2.11): open-loop inverse-dynamics torques.

- ``book``: Listing 2.3 as printed: explicit Euler at Ts = 0.033 s on
  eq. 2.70, heading wrapped to [-pi, pi) after each step, the axle-midpoint
  reference taken as the mass-centre state, the initial yaw rate taken from
  the second sample (wRef(2)).
- ``exact``: the consistent feedforward (mass-centre reference = axle
  midpoint + d (cos phi, sin phi)) as a continuous function of time, on the
  CVODES plant; also reported: the same with each torque held over a sample
  (midpoint rule).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from models import (
    DiffDriveParams,
    Plant,
    diff_drive,
    feedforward_function,
    figure_eight,
    sample_reference,
    simulate_continuous,
)

OPENLOOP_MODES = ("book", "exact")
CSV_HEADER = ("t", "x_ref", "y_ref", "phi_ref", "tau_r", "tau_l", "x", "y", "phi", "v", "w")


@dataclass(frozen=True)
class OpenLoopRun:
    """Record of an open-loop run: one row per sample t_k.

    ``state[k]`` is the state at t_k, ``torque[k]`` the torque applied from t_k,
    ``reference[k]`` the reference pose compared against (same coordinates).
    """

    mode: str
    t: np.ndarray
    reference: np.ndarray
    torque: np.ndarray
    state: np.ndarray
    zoh_max_error: float | None = None

    @property
    def position_error(self) -> np.ndarray:
        """Distance between the model point and its reference at each sample, in m."""
        return np.hypot(*(self.state[:, :2] - self.reference[:, :2]).T)

    @property
    def final_error(self) -> float:
        return float(self.position_error[-1])

    @property
    def max_error(self) -> float:
        return float(self.position_error.max())


def book_times(ts: float = 0.033, duration: float = 30.0) -> np.ndarray:
    """``t = 0:Ts:30`` of Listing 2.3 (910 samples for the defaults)."""
    return np.arange(int(np.floor(duration / ts + 1e-9)) + 1) * ts


def run_openloop(mode: str = "book", params: DiffDriveParams | None = None, ts: float = 0.033,
                 duration: float = 30.0) -> OpenLoopRun:
    """Run Example 2.11 in ``mode`` ("book" or "exact"); see the module docstring."""
    if mode not in OPENLOOP_MODES:
        raise ValueError(f"mode={mode!r}: expected one of {OPENLOOP_MODES}")
    model = diff_drive(params, coordinates="mass")
    reference = figure_eight()
    t = book_times(ts, duration)
    samples = sample_reference(model, reference, t, mode=mode)
    if mode == "book":
        # Listing 2.3, line 16: q = [qRef(:,1); vRef(1); wRef(2)].
        q = np.r_[samples.state[0, :3], samples.axle[0, 3], samples.axle[1, 4]]
        states = np.empty((t.size, 5))
        for k in range(t.size):
            states[k] = q
            q = q + ts * np.asarray(model.forward(q, samples.torque[k])).ravel()  # line 38
            q[2] = (q[2] + np.pi) % (2 * np.pi) - np.pi  # line 39, wrapToPi
        reference_pose = samples.state[:, :3].copy()
        reference_pose[:, 2] = (reference_pose[:, 2] + np.pi) % (2 * np.pi) - np.pi
        return OpenLoopRun(mode, t, reference_pose, samples.torque, states)

    tau = ca.SX.sym("t")
    torque_of_time = ca.Function("u_ff", [tau], [feedforward_function(model, reference, "exact")(tau)[2]])
    states = simulate_continuous(model, samples.state[0], torque_of_time, t)
    held = sample_reference(model, reference, t, mode="exact", zoh_dt=ts).torque
    states_zoh = Plant(model, ts).simulate(samples.state[0], held[:-1])
    zoh_error = float(np.hypot(*(states_zoh[:, :2] - samples.state[:, :2]).T).max())
    return OpenLoopRun(mode, t, samples.state[:, :3], samples.torque, states, zoh_max_error=zoh_error)


def write_openloop(run: OpenLoopRun, out_dir: Path) -> list[Path]:
    """Write ``openloop_<mode>.csv`` and the two figures (seed Figs. 2.20 and 2.21)."""
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / f"openloop_{run.mode}.csv"
    with csv_path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(CSV_HEADER)
        for k in range(run.t.size):
            writer.writerow([f"{run.t[k]:.6f}", *(f"{v:.12g}" for v in run.reference[k]),
                             *(f"{v:.12g}" for v in run.torque[k]), *(f"{v:.12g}" for v in run.state[k])])

    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot(run.reference[:, 0], run.reference[:, 1], "k--", lw=1.2, label="reference")
    ax.plot(run.state[:, 0], run.state[:, 1], "C0-", lw=1.5, label="robot (open loop)")
    ax.plot(*run.state[0, :2], "C0o", label="start")
    ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal",
           title=f"Open-loop path ({run.mode}): final error {1e3 * run.final_error:.3g} mm, "
                 f"max {1e3 * run.max_error:.3g} mm")
    ax.title.set_fontsize(9)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3, fontsize=8, frameon=False)  # off the path
    ax.grid(alpha=0.3)
    path_png = out_dir / f"openloop_{run.mode}_path.png"
    fig.tight_layout()
    fig.savefig(path_png, dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8.5, 3.5))
    ax.plot(run.t, 1e3 * run.torque[:, 0], label=r"right wheel $\tau_r$")
    ax.plot(run.t, 1e3 * run.torque[:, 1], label=r"left wheel $\tau_l$")
    ax.set(xlabel="t [s]", ylabel="torque [mN m]", title=f"Wheel torques ({run.mode})")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize=8)  # off the curves
    ax.grid(alpha=0.3)
    torque_png = out_dir / f"openloop_{run.mode}_torques.png"
    fig.tight_layout()
    fig.savefig(torque_png, dpi=120)
    plt.close(fig)
    return [csv_path, path_png, torque_png]
