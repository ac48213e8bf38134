"""The RTI's sparse QP (path constraints, soft state bounds) condensed for the exported C step.

The Python RTI hands the sparse QP (in every decision variable, the gaps as equalities) to a CasADi
conic plugin, whose code CasADi does not generate (daqp, hpipm) or which fails where daqp does not
(qrqp). The export condenses it instead onto z = (du, de), the input and slack deviations, through the
stage dynamics of the linearisation (:meth:`mpc.backends.rti.RiccatiAlgebra.condensed_rollout`, the
slacks put in): min 1/2 z' Hz z + gz' z with lo <= z <= hi and C z <= d (the path rows, each side
that is finite). The QP is strictly convex (the condensed input Hessian and the slack penalty), so its
optimum, which the C step's active-set method finds, is the sparse QP's, whichever solver gives it.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..backends.rti import RiccatiAlgebra

__all__ = ["sparse_qp_functions"]


def sparse_qp_functions(transcription, s_bound: np.ndarray, H_sp: ca.Sparsity, A_sp: ca.Sparsity,
                        gains_size: int) -> tuple[ca.Function, ca.Function, int]:
    """``(condense, rollout, n_rows)`` of the condensed sparse QP.

    ``condense(gains, H, q, x_meas, w_lin, A, g, s_off) -> (Hz, gz, C, d, lo, hi)`` (dense, row-major
    C of n_rows x nz); ``rollout(gains, x_meas, w_lin, z, H, q, cost_lin) -> (w, cost)``.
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
                           ["Hz", "gz", "C", "d", "lo", "hi"], {"cse": True})
    cost = f_lin + 0.5 * ca.mtimes([dw.T, H, dw]) + ca.dot(q, dw)
    rollout = ca.Function("sparse_rollout", [G, x_meas, wl, z, H, q, f_lin], [wl + dw, cost],
                          ["gains", "x_meas", "w_lin", "z", "H", "q", "cost_lin"], ["w", "cost"], {"cse": True})
    return condense, rollout, n_rows
