"""The RTI's sparse QP (path constraints, soft state bounds) condensed onto the inputs and slacks.

The sparse QP (in every decision variable, the gaps as equalities) is condensed onto z = (du, de),
the input and slack deviations, through the stage dynamics of the linearisation
(:meth:`.riccati.RiccatiAlgebra.condensed_rollout`, the slacks put in): min 1/2 z' Hz z + gz' z with
lo <= z <= hi and C z <= d (the path rows, each side that is finite). The QP is strictly convex (the
condensed input Hessian and the slack penalty), so its optimum is the sparse QP's, whichever solver
gives it. Both RTIs solve it: the Python one by DAQP (:mod:`.driver`, where it is small:
``bounded_qp="auto"`` or "condensed"), the exported C step (:mod:`mpc.export.rti_c`) by its own
active-set methods; CasADi generates no code of the conic plugins (daqp, hpipm) and osqp's ADMM failed
the KKT check on some of these QPs (the car with a torque-rate limit). :func:`conic_feedback` solves the
sparse QP itself by a CasADi conic plugin (``bounded_qp="sparse"``, and where the condensed QP is not small).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ...problem import TrackingProblem
from ...transcription import MultipleShooting
from .riccati import RiccatiAlgebra

__all__ = ["conic_feedback", "sparse_qp_functions"]


def sparse_qp_functions(transcription: MultipleShooting, s_bound: np.ndarray, H_sp: ca.Sparsity,
                        A_sp: ca.Sparsity, gains_size: int, cse: bool = True) -> tuple[ca.Function, ca.Function, int]:
    """``(condense, rollout, n_rows)`` of the condensed sparse QP.

    ``condense(gains, H, q, x_meas, w_lin, A, g, s_off) -> (Hz, gz, C, d, lo, hi)`` (dense, row-major
    C of n_rows x nz; with no finite row side one zero row with d = 0 stands in for it, n_rows = 0);
    ``rollout(gains, x_meas, w_lin, z, H, q, cost_lin) -> (w, cost)``. ``cse``: the Functions built with
    common-subexpression elimination (off: a faster build).
    """
    ms = transcription
    lay = ms.layout
    N, nu, ns = lay.N, lay.nu, lay.nslack
    algebra = RiccatiAlgebra(ms, s_bound)
    G, x_meas = ca.SX.sym("gains", gains_size), ca.SX.sym("x_meas", lay.nx)
    wl, q, f_lin = ca.SX.sym("w_lin", lay.nw), ca.SX.sym("q", lay.nw), ca.SX.sym("cost_lin")
    H, A_g, g_lin = ca.SX.sym("H", H_sp), ca.SX.sym("A", A_sp), ca.SX.sym("g", ms.lbg.size)
    s_off = ca.SX.sym("s_off", nu)
    nz = N * (nu + ns)
    z = ca.SX.sym("z", nz)
    du, de = z[:N * nu], z[N * nu:]
    dw = algebra.condensed_rollout(G, x_meas, wl, du)
    slack = [int(i) for k in range(N) for i in lay.slack_index(k)]
    for j, i in enumerate(slack):
        dw[i] = de[j]
    dw0 = ca.substitute(dw, z, ca.DM.zeros(nz))
    J = ca.jacobian(dw, z)
    Hz = ca.mtimes([J.T, H, J])
    Hz = 0.5 * (Hz + Hz.T)
    gz = ca.mtimes(J.T, ca.mtimes(H, dw0) + q)
    rows = [i for i, eq in enumerate(ms.equality) if not eq]
    C_parts, d_parts = [], []
    if rows:
        A_rows = A_g[rows, :]
        AJ = ca.mtimes(A_rows, J)
        base = g_lin[rows] + ca.mtimes(A_rows, dw0)
        for j, r in enumerate(rows):
            if np.isfinite(ms.ubg[r]):
                C_parts.append(AJ[j, :])
                d_parts.append(ms.ubg[r] - base[j])
            if np.isfinite(ms.lbg[r]):
                C_parts.append(-AJ[j, :])
                d_parts.append(base[j] - ms.lbg[r])
    n_rows = len(C_parts)
    C = ca.densify(ca.vertcat(*C_parts)) if C_parts else ca.SX.zeros(1, nz)
    d = ca.vertcat(*d_parts) if d_parts else ca.SX.zeros(1)
    s_idx = ms.si.ravel()
    s_lin = wl[s_idx] - ca.repmat(s_off, N, 1)
    bound = np.tile(s_bound, N)
    lo = ca.vertcat(ca.DM(-bound) - s_lin, ms.lbw[slack] - wl[slack]) if ns else ca.DM(-bound) - s_lin
    hi = ca.vertcat(ca.DM(bound) - s_lin, ms.ubw[slack] - wl[slack]) if ns else ca.DM(bound) - s_lin
    # (C is stored row-major for the C step: the transpose's column-major nonzeros)
    condense = ca.Function("sparse_condense", [G, H, q, x_meas, wl, A_g, g_lin, s_off],
                           [ca.densify(Hz), ca.densify(gz), ca.vec(C.T), ca.densify(d), lo, hi],
                           ["gains", "H", "q", "x_meas", "w_lin", "A", "g", "s_off"],
                           ["Hz", "gz", "C", "d", "lo", "hi"], {"cse": cse})
    cost = f_lin + 0.5 * ca.mtimes([dw.T, H, dw]) + ca.dot(q, dw)
    rollout = ca.Function("sparse_rollout", [G, x_meas, wl, z, H, q, f_lin], [wl + dw, cost],
                          ["gains", "x_meas", "w_lin", "z", "H", "q", "cost_lin"], ["w", "cost"],
                          {"cse": cse})
    return condense, rollout, n_rows


def conic_feedback(problem: TrackingProblem, transcription: MultipleShooting, H_sp: ca.Sparsity, A_sp: ca.Sparsity,
                   solver: ca.Function) -> ca.Function:
    """``(w_lin, H, q, A, g, x_meas, s_off) -> (w, cost, primal_residual, dual_residual)``: the sparse QP
    of ``transcription`` (``solver``: a CasADi conic plugin on the sparsities H_sp and A_sp) with its bounds
    from the measurement, and its KKT residuals, in one MX Function."""
    ms = transcription
    lay, nx = ms.layout, problem.nx
    m_w = ca.MX.sym("w_lin", lay.nw)
    m_H, m_A = ca.MX.sym("H", H_sp), ca.MX.sym("A", A_sp)
    m_q, m_g = ca.MX.sym("q", lay.nw), ca.MX.sym("g", ms.lbg.size)
    m_x, m_off = ca.MX.sym("x_meas", nx), ca.MX.sym("s_off", problem.nu)
    # the input bounds move by the scaled disturbance (mpc.controller: offset-free tracking)
    place = np.zeros((lay.nw, problem.nu))
    for k in range(lay.N):
        place[ms.si[k], np.arange(problem.nu)] = 1.0
    moved = ca.mtimes(ca.DM(place), m_off)
    lbw, ubw = ca.MX(ca.DM(ms.lbw)) + moved, ca.MX(ca.DM(ms.ubw)) + moved
    lo = ca.vertcat(m_x - m_w[:nx], (lbw - m_w)[nx:])
    hi = ca.vertcat(m_x - m_w[:nx], (ubw - m_w)[nx:])
    lba, uba = ca.DM(ms.lbg) - m_g, ca.DM(ms.ubg) - m_g
    # No dual warm start: qrqp embedded in a Function failed with shifted multipliers in
    # tests (it succeeds with the same multipliers called directly); cold duals are robust.
    sol = solver(h=m_H, g=m_q, a=m_A, lba=lba, uba=uba, lbx=lo, ubx=hi)
    # The QP's own stats are not reachable from inside a Function: check its KKT conditions here.
    dw, Adw = sol["x"], ca.mtimes(m_A, sol["x"])
    primal = ca.mmax(ca.vertcat(ca.fmax(0, lba - Adw), ca.fmax(0, Adw - uba),
                                ca.fmax(0, lo - dw), ca.fmax(0, dw - hi)))
    dual = ca.norm_inf(ca.mtimes(m_H, dw) + m_q + ca.mtimes(m_A.T, sol["lam_a"]) + sol["lam_x"])
    return ca.Function("rti_feedback", [m_w, m_H, m_q, m_A, m_g, m_x, m_off],
                       [m_w + dw, sol["cost"], primal, dual],
                       ["w_lin", "H", "q", "A", "g", "x_meas", "s_off"],
                       ["w", "cost", "primal_residual", "dual_residual"])
