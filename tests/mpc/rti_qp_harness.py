"""The RTI's first QP from a scenario's offset start, and the sparse QP's KKT conditions at a point (the tests of
the Python RTI's condensed QPs: tests/mpc/test_rti_rate_qp.py, tests/mpc/test_rti_path_qp.py).

The KKT check is independent of the solver that gave the point: multipliers of its own, by least squares on
the gap rows and on the bounds and rows active there.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from experiments import start_state
from mpc.backends.rti import PREP_OUTPUTS
from mpc.casadi_tools import Buffered


def first_step_qp(problem, fns, scenario) -> tuple[np.ndarray, np.ndarray, dict]:
    """``(robot, x, qp)``: the robot's state at the offset start of ``scenario``, the prediction state of
    ``problem`` there (on a cold start the last command is the feedforward, scaled) and the first step's QP
    data of the RTI Functions ``fns`` (:func:`mpc.backends.rti.build_functions`; the cold preparation at
    t = 0: ``PREP_OUTPUTS`` -> nonzeros, as the driver calls them)."""
    robot = start_state(scenario.controller_model(), scenario.path(), scenario.initial_offset, 0.0)
    U_ff = np.asarray(problem.horizon_reference(0.0)[1])
    x = np.r_[robot, U_ff[:, 0] / problem.u_scale]
    lay = fns.transcription.layout
    ref_prev = Buffered(fns.horizon_reference)(-scenario.dt)[0].copy()
    qp = dict(zip(PREP_OUTPUTS, (v.copy() for v in Buffered(fns.prep)(np.zeros(lay.nw), 0.0, 1.0, ref_prev))))
    return robot, x, qp


def sparse_qp_kkt(fns, qp: dict, x: np.ndarray, dw: np.ndarray, tol: float = 1e-9) -> tuple[float, float]:
    """The stationarity residual of the sparse QP (min 1/2 dw' H dw + q' dw, the gaps and the measured state
    as equalities, the variables' bounds, the path rows) at ``dw``, with least-squares multipliers of its
    equalities and of the inequalities active at ``dw`` (within ``tol``), and the largest wrong-signed
    multiplier; inf when ``dw`` violates a constraint by more than ``tol``."""
    ms = fns.transcription
    nx = ms.layout.nx
    H = np.asarray(ca.DM(fns.H_sp, qp["H"]))
    A = np.asarray(ca.DM(fns.A_sp, qp["A"]))
    g, q, wl = qp["g"], qp["q"], qp["w_lin"]
    lo, hi = np.r_[x - wl[:nx], (ms.lbw - wl)[nx:]], np.r_[x - wl[:nx], (ms.ubw - wl)[nx:]]
    lba, uba, Adw = ms.lbg - g, ms.ubg - g, A @ dw
    if (dw < lo - tol).any() or (dw > hi + tol).any() or (Adw < lba - tol).any() or (Adw > uba + tol).any():
        return np.inf, np.inf
    columns, signs = [], []  # sign +1: an upper side (multiplier >= 0), -1: a lower side, 0: an equality
    for gradient, value, lower, upper in ((np.eye(dw.size), dw, lo, hi), (A, Adw, lba, uba)):
        for i in range(value.size):
            at_lo, at_hi = value[i] <= lower[i] + tol, value[i] >= upper[i] - tol
            if at_lo or at_hi:
                columns.append(gradient[i])
                signs.append(0 if at_lo and at_hi else (1 if at_hi else -1))
    J, s = np.array(columns).T, np.array(signs)
    stationarity = H @ dw + q
    lam = np.linalg.lstsq(J, -stationarity, rcond=None)[0]
    wrong = np.r_[0.0, -lam[s > 0], lam[s < 0]].max()
    return float(np.abs(stationarity + J @ lam).max()), float(wrong)
