"""The exported RTI step in loop form: per-stage kernels and the index maps of ``loop_step.c.in``.

The fused Functions ``whole`` / ``whole_shifted`` of :func:`mpc.backends.rti.build_functions` are straight-line
code over the whole horizon (hundreds of KB of machine code: cold in the caches on most steps of a Python
closed loop). :func:`loop_form` builds instead small CasADi kernels of one stage, from the same objects the RTI's
Functions are built from, and the constant C arrays that place their outputs in the fused Functions' layouts
(the constraint Jacobian's nonzeros in ``A_sp`` order, the gains vector's stage blocks):

- ``loop_reference`` (t, reference_prev) -> reference: :meth:`TrackingProblem.next_horizon_reference`;
- ``loop_guess`` and ``loop_guess_cold`` (w_prev, X_ref, U_ff) -> w: the transcription's own guess
  (``mpc.transcription.MultipleShooting.guess``, the fused steps' too) at cold 0 and 1, folded (a warm
  guess does not evaluate the cold one's branch, nor the cold one the warm one's map of the last stage);
- ``loop_branch`` (reference_angles, angles) -> the angles' 2 pi shifts (:meth:`TrackingProblem.branch_shift`);
- ``loop_map`` (x, s) -> F(x, u_scale s) and ``loop_map_jacobian`` (x, s) -> F, A, B u_scale
  (:func:`models.integrate.scaled_discrete_map_jacobian`, the chain rule of the RTI's constraint Jacobian: its
  gap rows' entries, to the bit, checked by the export's tests);
- ``loop_stage_cost`` (x, s, x_ref, u_ff) -> q_x, q_u, |r|^2 and ``loop_terminal_cost`` (x, x_ref, t) -> H_N,
  q_N, |r_N|^2: the Gauss-Newton blocks of the stage and terminal residuals (the stage Hessian is constant
  and folded into the backward kernel);
- ``loop_backward`` (P, p, q_x, q_u, block) -> P, p, K, k: :meth:`RiccatiAlgebra.backward_stage` on the
  stage's gains block (A, B, c in the structured templates of the algebra);
- ``loop_forward`` (block, dx) -> du, dx_next: :meth:`RiccatiAlgebra.forward_stage`.

- ``loop_clamp_bounds`` (w_lin, s_off) -> lo, hi (:meth:`RiccatiAlgebra.clamp_bounds`),
  ``loop_backward_clamped`` and ``loop_forward_clamped``: the clamped stage of an active-set pass (the stage's
  codes and bounds, :meth:`RiccatiAlgebra.stage_clamp`; the forward one also gives the next codes and the mask).

The loop form covers the fused steps, unclamped and clamped, fresh and shifted, and the active-set pass of a
:class:`mpc.problem.TrackingProblem` whose discrete map is the robot's plain one, without a drive (delay, lag,
rate limit), without path constraints (soft state bounds, the car's steering rows, are covered: their rows are
the state itself), with a constant stage Hessian and stage templates equal at every stage; :func:`uncovered`
names what keeps a controller on the fused Functions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from models.integrate import scaled_discrete_map_jacobian

from ..backends.rti import PREP_OUTPUTS, RiccatiAlgebra
from .c_text import c_array, c_double
from .drive_c import drive_of

#: The kernels' slot names (``SLOT_LOOP_...`` in the slots header).
LOOP_KERNELS = ("loop_reference", "loop_guess", "loop_guess_cold", "loop_branch", "loop_map", "loop_map_jacobian",
                "loop_stage_cost",
                "loop_terminal_cost", "loop_backward", "loop_forward", "loop_clamp_bounds", "loop_backward_clamped",
                "loop_forward_clamped")
#: The RTI's Functions the loop form replaces in an export (its slots; the preparations' QP data too).
LOOP_REPLACES = ("whole", "whole_shifted", "whole_clamped", "whole_clamped_shifted", "resolve", "prep",
                 "prep_shifted")
#: Common-subexpression elimination in the kernels.
_CSE = {"cse": True}


@dataclass(frozen=True)
class LoopForm:
    """The loop form of one export: its kernels (by slot name) and the lines of C constants for its config
    header (``HAS_LOOP`` and the index maps)."""

    kernels: dict[str, ca.Function]
    config: list[str]


def _expressions(f: ca.Function) -> tuple[list[ca.SX], list[ca.SX]]:
    """An SX Function's inputs and its outputs as expressions of them."""
    args = f.sx_in()
    return args, f.call(args)


def uncovered(controller: Any) -> str | None:
    """Why the loop form does not cover ``controller``'s step (the fused Functions are exported instead), or
    None."""
    problem = controller.problem
    if type(problem).__name__ != "TrackingProblem":
        return f"a {type(problem).__name__}"
    if drive_of(controller) is not None or problem.actuator.last_index is not None:  # (a rate limit: the last command)
        return "a drive (input delay, actuator lag or torque-rate limit)"
    if problem.model.forward.n_in() != 2:
        return "a model with open parameters"
    if problem.path_constraints is not None or problem.n_constraints:
        return "path constraints (wheel speeds, obstacles, general rows)"
    return None


def _soft_rows(problem: Any, ms: Any) -> list[tuple[int, float, float]]:
    """Stage k's soft state-bound rows after its gap rows, as (state, lbg, ubg): the transcription's order
    (each soft state's lower row, then its upper row); checked against the transcription's bounds."""
    rows = []
    for i in problem.soft_indices:
        if np.isfinite(problem.soft_lower[i]):
            rows.append((int(i), float(problem.soft_lower[i]), np.inf))
        if np.isfinite(problem.soft_upper[i]):
            rows.append((int(i), -np.inf, float(problem.soft_upper[i])))
    lay = ms.layout
    inequality = [r for r, eq in enumerate(ms.equality) if not eq]
    expected = [int(ms.gap_rows[k][-1]) + 1 + j for k in range(lay.N) for j in range(len(rows))]
    if inequality != expected:
        raise AssertionError("loop form: the inequality rows are not the soft state rows after each stage's gaps")
    for k in range(lay.N):
        for j, (_, lo, hi) in enumerate(rows):
            r = int(ms.gap_rows[k][-1]) + 1 + j
            if ms.lbg[r] != lo or ms.ubg[r] != hi:
                raise AssertionError(f"loop form: row {r}'s bounds are not the soft state bound's")
    return rows


def loop_form(controller: Any, fns: Any) -> LoopForm:
    """The kernels and index maps of ``controller``'s step in loop form (:func:`uncovered` is None)."""
    problem = controller.problem
    ms = fns.transcription
    lay = ms.layout
    N, nx, nu = lay.N, lay.nx, lay.nu
    config = problem.config
    algebra = RiccatiAlgebra(ms, problem.s_bound, fns.rate, structured=True)
    assert algebra.templates is not None  # (structured)
    per = nu * nx + nu + nx * nx + nx * nu + nx
    for A_t, B_t in algebra.templates:  # one kernel for every stage: the same structure and constants
        for T, T0 in ((A_t, algebra.templates[0][0]), (B_t, algebra.templates[0][1])):
            if T.sparsity() != T0.sparsity() or any(
                    T.nz[e].is_constant() != T0.nz[e].is_constant()
                    or (T.nz[e].is_constant() and float(T.nz[e]) != float(T0.nz[e])) for e in range(T.nnz())):
                raise AssertionError("loop form: the stage dynamics' templates differ between stages")

    # the stage Hessian from the preparation's own H: constant and the same at every stage
    prep_in, prep_out = _expressions(fns.prep)
    H = prep_out[PREP_OUTPUTS.index("H")]
    blocks = []
    for k in range(N):
        z = np.r_[ms.xi[k], ms.si[k]]
        block = H[z, z]
        if ca.depends_on(block, ca.vertcat(*prep_in)):
            raise AssertionError("loop form: the stage Hessian is not constant")
        blocks.append(block)
    H_stage = np.array(ca.DM(ca.evalf(blocks[0])).full())
    if any(not np.array_equal(np.array(ca.DM(ca.evalf(b)).full()), H_stage) for b in blocks):
        raise AssertionError("loop form: the stage Hessian differs between stages")
    H0 = ca.SX(ca.evalf(blocks[0]))  # (its sparsity and values, as the fused step folds them)

    # kernels
    t = ca.SX.sym("t")
    n_xref = nx * (N + 1)
    ref_prev = ca.SX.sym("reference_prev", n_xref + nu * N)
    X_next, U_next = problem.next_horizon_reference(t, ca.reshape(ref_prev[:n_xref], nx, N + 1),
                                                    ca.reshape(ref_prev[n_xref:], nu, N))
    angles = [int(i) for i in problem.angle_indices]
    ref_angles, angle = ca.SX.sym("reference_angles", len(angles)), ca.SX.sym("angles", len(angles))
    x, s = ca.SX.sym("x", nx), ca.SX.sym("s", nu)
    x_ref, u_ff = ca.SX.sym("x_ref", nx), ca.SX.sym("u_ff", nu)
    F = problem.F(x, ca.DM(problem.u_scale) * s)
    A_j, B_u = scaled_discrete_map_jacobian(problem.model, config.dt, config.integrator, config.integrator_steps,
                                            problem.u_scale)(x, s)
    r = problem.stage_residual(x, s, x_ref, u_ff)
    J = ca.jacobian(r, ca.vertcat(x, s))
    q = ca.densify(2 * ca.mtimes(J.T, r))
    r_N = problem.terminal_residual(x, x_ref, t + N * config.dt)
    J_N = ca.jacobian(r_N, x)
    H_N = ca.triu2symm(ca.triu(2 * ca.mtimes(J_N.T, J_N)))
    P, p, qx, qu = ca.SX.sym("P", nx * nx), ca.SX.sym("p", nx), ca.SX.sym("qx", nx), ca.SX.sym("qu", nu)
    block_in, dx = ca.SX.sym("block", per), ca.SX.sym("dx", nx)
    # the stage block in the structured templates (stage 0's: all are equal)
    K_b, k_b, A_b, B_b, c_b = algebra.stage_blocks(ca.vertcat(block_in, ca.SX.zeros((N - 1) * per)))[0]
    cost = (H0[:nx, :nx], H0[nx:, nx:], H0[nx:, :nx], qx, qu)
    K, kff, P_prev, p_prev, _ = algebra.backward_stage(ca.reshape(P, nx, nx), p, cost, (A_b, B_b, c_b))
    du, dx_next, _ = algebra.forward_stage((K_b, k_b, A_b, B_b, c_b), dx)
    # the clamped stage of an active-set pass: the stage's codes and deviation bounds (RiccatiAlgebra.stage_clamp)
    act, lo, hi = ca.SX.sym("act", nu), ca.SX.sym("lo", nu), ca.SX.sym("hi", nu)
    extra_in = ca.SX.sym("extra", nu * nu + nu * nx + nu)
    K_c, k_c, P_c, p_c, extra = algebra.backward_stage(ca.reshape(P, nx, nx), p, cost, (A_b, B_b, c_b), (act, lo, hi))
    du_c, dx_c, act_next = algebra.forward_stage((K_b, k_b, A_b, B_b, c_b), dx, (act, lo, hi), extra_in)
    assert extra is not None and act_next is not None  # (a clamped stage gives both)
    mask, _ = algebra.clamped((act, lo, hi), 0)
    w_lin, s_off = ca.SX.sym("w_lin", lay.nw), ca.SX.sym("s_off", nu)
    bounds = algebra.clamp_bounds(w_lin, s_off)
    dense = ca.densify
    kernels = {
        "loop_reference": ca.Function("loop_reference", [t, ref_prev],
                                      [dense(ca.vertcat(ca.vec(X_next), ca.vec(U_next)))], _CSE),
        **_guess_kernels(ms),
        "loop_branch": ca.Function("loop_branch", [ref_angles, angle],
                                   [dense(problem.branch_shift(ref_angles, angle)[angles])], _CSE),
        "loop_map": ca.Function("loop_map", [x, s], [dense(F)], _CSE),
        "loop_map_jacobian": ca.Function("loop_map_jacobian", [x, s],
                                         [dense(F), dense(ca.vertcat(ca.vec(A_j), ca.vec(B_u)))], _CSE),
        "loop_stage_cost": ca.Function("loop_stage_cost", [x, s, x_ref, u_ff],
                                       [q[:nx], q[nx:], ca.sumsqr(r)], _CSE),
        "loop_terminal_cost": ca.Function("loop_terminal_cost", [x, x_ref, t],
                                          [dense(ca.vec(H_N)), dense(2 * ca.mtimes(J_N.T, r_N)), ca.sumsqr(r_N)],
                                          _CSE),
        "loop_backward": ca.Function("loop_backward", [P, p, qx, qu, block_in],
                                     [dense(ca.vec(P_prev)), dense(p_prev), dense(ca.vec(K)), dense(kff)], _CSE),
        "loop_forward": ca.Function("loop_forward", [block_in, dx], [dense(du), dense(dx_next)], _CSE),
        "loop_clamp_bounds": ca.Function("loop_clamp_bounds", [w_lin, s_off], [dense(b) for b in bounds], _CSE),
        "loop_backward_clamped": ca.Function(
            "loop_backward_clamped", [P, p, qx, qu, block_in, act, lo, hi],
            [dense(ca.vec(P_c)), dense(p_c), dense(ca.vec(K_c)), dense(k_c), dense(extra)], _CSE),
        "loop_forward_clamped": ca.Function(
            "loop_forward_clamped", [block_in, dx, act, lo, hi, extra_in],
            [dense(du_c), dense(dx_c), dense(act_next), dense(mask)], _CSE),
    }
    return LoopForm(kernels, _index_maps(problem, fns, prep_out, H_stage, per))


def _guess_kernels(ms: Any) -> dict[str, ca.Function]:
    """``loop_guess`` / ``loop_guess_cold``: the transcription's guess Function at cold 0 and 1, evaluated on
    symbols (the constant condition folds each branch away); dense, every entry written."""
    w_prev, X_ref, U_ff, _ = ms.guess.sx_in()
    kernels = {}
    for key, cold in (("loop_guess", 0.0), ("loop_guess_cold", 1.0)):
        w = ca.densify(ms.guess.call([w_prev, X_ref, U_ff, ca.SX(cold)])[0])
        kernels[key] = ca.Function(key, [w_prev, X_ref, U_ff], [w], ["w_prev", "X_ref", "U_ff"], ["w"], _CSE)
    return kernels


def _index_maps(problem: Any, fns: Any, prep_out: list, H_stage: np.ndarray, per: int) -> list[str]:
    """The C constants of the loop form: where each nonzero of the constraint Jacobian comes from, where each
    stage's dynamics are in it, the stage Hessian, the soft rows and the excess's scale."""
    ms = fns.transcription
    lay = ms.layout
    N, nx, nu = lay.N, lay.nx, lay.nu
    A_expr = prep_out[PREP_OUTPUTS.index("A")]
    rows, cols = fns.A_sp.get_triplet()
    gap = {int(row): (k, i) for k in range(N) for i, row in enumerate(ms.gap_rows[k])}
    x_col = {int(c): (k, j) for k in range(N + 1) for j, c in enumerate(ms.xi[k])}
    s_col = {int(c): (k, j) for k in range(N) for j, c in enumerate(ms.si[k])}
    nnz = fns.A_sp.nnz()
    stage, offset, const = np.full(nnz, -1), np.zeros(nnz, dtype=int), np.zeros(nnz)
    H_lines = _hessian_maps(fns, prep_out)
    for e, (row, col) in enumerate(zip(rows, cols)):
        entry = A_expr.nz[e]
        if entry.is_constant():
            const[e] = float(entry)
            continue
        if row not in gap:
            raise AssertionError(f"loop form: constraint Jacobian entry ({row}, {col}) is not in a gap row")
        k, i = gap[row]
        if x_col.get(col, (None,))[0] == k:
            offset[e] = i + x_col[col][1] * nx
        elif s_col.get(col, (None,))[0] == k:
            offset[e] = nx * nx + i + s_col[col][1] * nx
        else:
            raise AssertionError(f"loop form: constraint Jacobian entry ({row}, {col}) outside stage {k}")
        stage[e] = k
    previous = np.full(nnz, -1)
    for e, e_prev in fns.reuse_map:
        if stage[e] >= 0:
            previous[e] = e_prev
    if np.any((stage >= 0) & (stage < N - 1) & (previous < 0)):
        raise AssertionError("loop form: a Jacobian entry of stages 0..N-2 is not kept by the shifted step")
    index = {(int(r_), int(c_)): e for e, (r_, c_) in enumerate(zip(rows, cols))}
    dynamics = np.full((N, nx * (nx + nu)), -1)
    for k in range(N):
        for i, row in enumerate(ms.gap_rows[k]):
            for j, col in enumerate(ms.xi[k]):
                dynamics[k, i + j * nx] = index.get((int(row), int(col)), -1)
            for j, col in enumerate(ms.si[k]):
                dynamics[k, nx * nx + i + j * nx] = index.get((int(row), int(col)), -1)
    soft = _soft_rows(problem, ms)
    h_rows, h_cols = (list(a) for a in np.nonzero(H_stage))  # the stage Hessian's nonzeros (the plan's cost)
    h_values = [float(H_stage[i, j]) for i, j in zip(h_rows, h_cols)]
    n_soft = max(len(soft), 1)
    bounds = np.asarray(problem.s_bound, dtype=float)
    return [*H_lines, "#define HAS_LOOP 1", f"#define LOOP_PER {per}", f"#define LOOP_EXTRA {nu * nu + nu * nx + nu}",
            f"#define LOOP_N_SOFT {len(soft)}",
            f"static const int LOOP_GAP_START[HORIZON] = {c_array([ms.gap_rows[k][0] for k in range(N)], 'int')};",
            f"#define LOOP_SCALED_EXCESS {int(not np.all(bounds == 1.0))}",
            f"static const int LOOP_A_STAGE[NNZ_A] = {c_array(stage, 'int')};",
            f"static const int LOOP_A_OFFSET[NNZ_A] = {c_array(offset, 'int')};",
            f"static const int LOOP_A_PREVIOUS[NNZ_A] = {c_array(previous, 'int')};",
            f"static const double LOOP_A_CONSTANT[NNZ_A] = {c_array(const)};",
            f"static const int LOOP_DYNAMICS[HORIZON * NX * (NX + NU)] = {c_array(dynamics, 'int')};",
            f"#define LOOP_H_NNZ {max(len(h_rows), 1)}",
            f"static const int LOOP_H_ROW[LOOP_H_NNZ] = {c_array(h_rows or [0], 'int')};",
            f"static const int LOOP_H_COL[LOOP_H_NNZ] = {c_array(h_cols or [0], 'int')};",
            f"static const double LOOP_H_VALUE[LOOP_H_NNZ] = {c_array(h_values or [0.0])};",
            f"static const int LOOP_SOFT_STATE[{n_soft}] = {c_array([r[0] for r in soft], 'int')};",
            f"static const double LOOP_SOFT_LO[{n_soft}] = {{{', '.join(c_double(r[1]) for r in soft) or '0'}}};",
            f"static const double LOOP_SOFT_HI[{n_soft}] = {{{', '.join(c_double(r[2]) for r in soft) or '0'}}};",
            f"static const double LOOP_INV_S_BOUND[NU] = {c_array(1.0 / bounds)};"]


def _hessian_maps(fns: Any, prep_out: list) -> list[str]:
    """Where the QP's Hessian nonzeros (H_sp order) and gradient (NW) come from: the terminal block's entries
    (its dense index), the others constant (their values); the gradient's slack entries are constant."""
    ms = fns.transcription
    lay = ms.layout
    N, nx = lay.N, lay.nx
    H, q = prep_out[PREP_OUTPUTS.index("H")], prep_out[PREP_OUTPUTS.index("q")]
    rows, cols = fns.H_sp.get_triplet()
    terminal = {int(c): j for j, c in enumerate(ms.xi[N])}
    source, const = np.full(fns.H_sp.nnz(), -1), np.zeros(fns.H_sp.nnz())
    for e, (row, col) in enumerate(zip(rows, cols)):
        if H.nz[e].is_constant():
            const[e] = float(H.nz[e])
        elif row in terminal and col in terminal:
            source[e] = terminal[row] + terminal[col] * nx
        else:
            raise AssertionError(f"loop form: Hessian entry ({row}, {col}) is neither constant nor terminal")
    terminal_index = np.full(nx * nx, -1)
    for e, (row, col) in enumerate(zip(rows, cols)):
        if row in terminal and col in terminal:
            terminal_index[terminal[row] + terminal[col] * nx] = e
    variables = {int(i) for k in range(N + 1) for i in ms.xi[k]} | {int(i) for k in range(N) for i in ms.si[k]}
    q_const = np.zeros(lay.nw)
    for i in range(lay.nw):
        if i not in variables:
            if not q[i].is_constant():
                raise AssertionError(f"loop form: gradient entry {i} (a slack) is not constant")
            q_const[i] = float(q[i])
    return [f"static const int LOOP_H_TERMINAL[NNZ_H] = {c_array(source, 'int')};",
            f"static const double LOOP_H_CONSTANT[NNZ_H] = {c_array(const)};",
            f"static const int LOOP_HN_INDEX[NX * NX] = {c_array(terminal_index, 'int')};",
            f"static const double LOOP_Q_CONSTANT[NW] = {c_array(q_const)};"]
