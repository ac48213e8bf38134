"""Every CasADi Function of the RTI step, built once from a problem and the backend's options.

:func:`build_functions` returns an :class:`RTIFunctions` record: the
preparation Functions (linearisation at the shifted plan and the Riccati gains
of the QP without inequalities, the previous sample's horizon reference moved by
one stage; fresh, and shifted: the previous step's dynamics Jacobians moved by
one stage too), the horizon reference at a time, the feedback Functions
(the forward sweep, one active-set Riccati pass, the condensed input-bounded
QP and its rollout, the sparse QP condensed onto the inputs and slacks or
through a CasADi ``conic`` plugin with its KKT check, :mod:`.sparse_qp`), the
fused steps (preparation, angle alignment and sweep or first clamped pass in
one call), the replan from a measurement, and the sparsities and index maps
the per-step driver needs. The symbolic algebra is
:class:`.riccati.RiccatiAlgebra`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import casadi as ca
import numpy as np

from models.integrate import scaled_discrete_map_jacobian

from ...casadi_tools import compile_function
from ...options import OptionTable, merge_options
from ...path_problem import PathFollowingProblem
from ...problem import TrackingProblem
from ...transcription import MultipleShooting
from .riccati import RateClamp, RiccatiAlgebra
from .sparse_qp import conic_feedback, sparse_qp_functions

RTI_QP_SOLVERS = ("qrqp", "osqp", "hpipm", "daqp")
BOUNDED_QP_METHODS = ("auto", "condensed", "sparse")
#: Longest horizon for which "auto" condenses (the condensed QP's cost grows as N^2, the sparse one's as N).
CONDENSE_MAX_HORIZON = 30
#: Options of the RTI's SX Functions that run on most steps: common-subexpression elimination (fewer
#: instructions of CasADi's virtual machine per call, at the price of a longer build).
CSE = {"cse": True}
#: Outputs of a fused step (preparation and sweep, or its first clamped pass, in one call): the linearisation
#: point, the constraint Jacobian and horizon reference (kept for a shifted next step), the angle shift, the
#: aligned measurement, the new plan, its violation of the QP's optimality conditions (unclamped: the largest
#: excess over an inequality the recursion ignored, <= 0: the sweep solves the QP; clamped: the active-set
#: changes, 0: the set settled), the QP's cost, the largest distance of the measurement and of the shifted
#: plan's gaps from that plan, the next active set and the plan's drift from its linearisation point.
FUSED_OUTPUTS = ("w_lin", "A", "reference", "shift", "x_al", "w", "kkt_violation", "cost", "plan_jump",
                 "next_active_set", "drift")
#: A clamped fused step's further outputs, after "path_excess" (the linearised path rows' largest excess):
#: the QP's data for further active-set passes or the bounded QP (the last, the clamped gains, hold the same
#: stage dynamics).
CLAMPED_QP_DATA = ("H", "q", "g", "cost_lin", "reference_angles", "gains")
#: Outputs of the preparation Functions (the first eight: the QP's data, :meth:`RTIBackend._qp_data`).
PREP_OUTPUTS = ("w_lin", "H", "q", "A", "g", "cost_lin", "reference_angles", "gains", "reference")
#: Largest QP (decision variables) that "auto" gives the dense daqp.
DENSE_QP_MAX_VARIABLES = 200
#: hpipm on a QP with slack variables (soft rows, penalty MPCConfig.soft_penalty): its default complementarity
#: tolerance (1e-8) was out of reach at that scale, and past its convergence (about 20 iterations) its iterates
#: degraded until the KKT check failed at the iteration cap (50 discs beside the path: 2.5 s, dual residual
#: 6e2); stopped at 1e-6 it solved the same QP in 20 iterations.
HPIPM_SOFT_ROW_OPTIONS = {"hpipm": {"res_m_max": 1e-6}}
#: Fixed options of each QP plugin (merged with the declared ones).
QP_PLUGIN_OPTIONS: dict[str, dict[str, Any]] = {
    "qrqp": {"print_iter": False, "print_header": False},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True},
             "warm_start_primal": True},
    "hpipm": {"hpipm": {"mode": "balance"}},
    "daqp": {},
}


@dataclass(frozen=True)
class RTIFunctions:
    """The Functions of an RTI backend and the maps its steps use (see the module docstring).

    Every preparation (and fused step) shifts the previous sample's horizon reference it is given
    (``reference_prev``): the kept one on an exact next sample, else ``horizon_reference(t - dt)``.
    The Functions are plain (or, with the option ``codegen``, compiled) CasADi Functions; the
    optional ones are None when the options leave them out (``prep_shifted`` and the shifted fused
    steps without reuse_jacobians, the clamped ones without the active-set Riccati method,
    ``condense`` / ``rollout`` unless the bounded QP is condensed, ``condense_rate`` / ``rollout_rate`` unless
    it is condensed with its torque-rate rows: a rate limit whose rows are the only path constraints;
    ``condense_path`` / ``rollout_path`` unless the sparse QP with its path rows is condensed onto the inputs
    and slacks, :func:`.sparse_qp.sparse_qp_functions`: other path rows, N <= CONDENSE_MAX_HORIZON and at
    most DENSE_QP_MAX_VARIABLES inputs and slacks).

    Attributes
    ----------
    transcription : MultipleShooting
    qp_solver : str
        The conic plugin of the sparse QP (the option ``qp_solver`` with "auto" resolved).
    solver : casadi.Function
        That plugin's ``conic`` (embedded in ``feedback``).
    solver_options : dict
        The options handed to the conic plugin, with the condensed QP's (DAQP's, under "condensed").
    H_sp, A_sp : casadi.Sparsity
        Of the QP's Hessian and constraint Jacobian.
    reuse_map : list of (int, int)
        Nonzeros (e, e_prev) of the Jacobian that a shifted step takes from the previous step's.
    drift_index : ndarray
        The states and scaled inputs of stages 1..N-1 in the decision vector (the points of reused Jacobians).
    gap_index : ndarray
        The gap rows x_{k+1} - F(x_k, u_k) in the constraint vector.
    gains_size : int
        Length of the unclamped gains vector (the clamped one starts with it).
    rate : RateClamp or None
        The torque-rate limit held by the active-set passes (None: none).
    """

    transcription: MultipleShooting
    qp_solver: str
    solver: ca.Function
    solver_options: dict[str, Any]
    H_sp: ca.Sparsity
    A_sp: ca.Sparsity
    reuse_map: list[tuple[int, int]]
    drift_index: np.ndarray
    gap_index: np.ndarray
    gains_size: int
    rate: RateClamp | None
    prep: ca.Function
    prep_shifted: ca.Function | None
    feedback: ca.Function
    sweep: ca.Function
    whole: ca.Function
    whole_clamped: ca.Function | None
    whole_shifted: ca.Function | None
    whole_clamped_shifted: ca.Function | None
    resolve: ca.Function | None
    condense: ca.Function | None
    rollout: ca.Function | None
    condense_rate: ca.Function | None
    rollout_rate: ca.Function | None
    condense_path: ca.Function | None
    rollout_path: ca.Function | None
    replan: ca.Function
    horizon_reference: ca.Function


def build_functions(problem: TrackingProblem, values: Mapping[str, Any], options: OptionTable) -> RTIFunctions:
    """Build the RTI's Functions for ``problem`` with the validated option ``values``.

    Parameters
    ----------
    problem : TrackingProblem
    values : mapping
        The RTI backend's validated options.
    options : OptionTable
        The table they were validated with (it maps them onto the QP plugins' options).

    Returns
    -------
    RTIFunctions
    """
    return _Builder(problem, values, options).build()


class _Builder:
    """The shared symbols and maps of one build."""

    def __init__(self, problem: TrackingProblem, values: Mapping[str, Any], options: OptionTable) -> None:
        self.problem, self.values, self.options = problem, values, options
        ms = self.transcription = MultipleShooting(problem)
        self.rate = self.rate_clamp()
        self.algebra = RiccatiAlgebra(ms, problem.s_bound, self.rate, structured=True)
        # The Functions that run on few steps (the fresh ones when the shifted ones exist, the condensed QP)
        # are built without common-subexpression elimination: it lengthens the build and pays only on the
        # Functions that run on most steps.
        # the option cse (default on): off, every Function is built without it (a faster build of big problems)
        self.cse = CSE if values.get("cse", True) else {}
        self.cold_options = {} if values["reuse_jacobians"] else self.cse
        self.gap_index = np.asarray(ms.gap_rows).ravel()
        # the states and inputs whose change moves a reused Jacobian off its point (stages 1..N-1)
        parts = [np.r_[ms.xi[k], ms.si[k]] for k in range(1, ms.layout.N)]
        self.drift_index = np.concatenate(parts) if parts else np.zeros(0, dtype=int)

    def residual_and_jacobian(self, r_l: ca.SX, wl: ca.SX, ref: ca.SX) -> tuple[ca.SX, ca.SX]:
        """The residual r_l and its Jacobian in wl; with table rows (a path-following problem) both from one
        lookup of each stage's row, the Jacobian by the chain rule through the rows with their Jacobian given
        (the lookup is not differentiated: CasADi would call its derivative once per colour of the columns)."""
        ms = self.transcription
        if ms.rows is None:
            return r_l, ca.jacobian(r_l, wl)
        n_r, n_rows, jac_shape = ms.r_rows.numel(), ms.rows.numel(), ms.row_jacobian.shape
        # each substitution in one go, so that a stage's lookup stays one node for its row and its slope
        stacked = ca.substitute(ca.vertcat(ms.r_rows, ms.row_values, ca.vec(ms.row_jacobian)),
                                ca.vertcat(ms.w, ms.p), ca.vertcat(wl, ref))
        r_rows, values = stacked[:n_r], stacked[n_r:n_r + n_rows]
        row_jacobian = ca.reshape(stacked[n_r + n_rows:], *jac_shape)
        J = ca.jacobian(r_rows, wl) + ca.mtimes(ca.jacobian(r_rows, ms.rows), row_jacobian)
        both = ca.substitute(ca.vertcat(r_rows, ca.vec(J)), ms.rows, values)
        return both[:n_r], ca.reshape(both[n_r:], *J.shape)

    def constraint_jacobian(self, g_l: ca.SX, wl: ca.SX) -> ca.SX:
        """The Jacobian of the constraints g_l in wl, with the sparsity of ``ca.jacobian``: the gap rows from the
        discrete map's Jacobian by the chain rule through its step rule (:func:`models.discrete_map_jacobian`:
        a third fewer operations than AD of the expanded RK4 for the car), the other rows by AD. A problem whose
        map is not the robot's plain :func:`models.discrete_map` (a drive's extra states, path following, open
        parameters) gets ``ca.jacobian`` of all rows."""
        pr, ms = self.problem, self.transcription
        c, model = pr.config, pr.model
        if isinstance(pr, PathFollowingProblem) or pr.actuator.augmented or model.forward.n_in() != 2:
            return ca.jacobian(g_l, wl)
        stage_jacobian = scaled_discrete_map_jacobian(model, c.dt, c.integrator, c.integrator_steps, pr.u_scale)
        sp = ca.jacobian_sparsity(g_l, wl)
        entries: dict[tuple[int, int], ca.SX] = {}
        others = sorted(set(range(g_l.numel())) - {int(r) for r in self.gap_index})
        if others:
            J_rows = ca.jacobian(g_l[others], wl)
            for e, (r, col) in enumerate(zip(*J_rows.sparsity().get_triplet())):
                entries[(others[r], col)] = J_rows.nz[e]
        for k in range(ms.layout.N):
            A, B = stage_jacobian(wl[ms.xi[k]], wl[ms.si[k]])
            for i, row in enumerate(ms.gap_rows[k]):
                entries[(int(row), int(ms.xi[k + 1][i]))] = ca.SX(1.0)
                for j, col in enumerate(ms.xi[k]):
                    if A.sparsity().has_nz(i, j):
                        entries[(int(row), int(col))] = -A[i, j]
                for j, col in enumerate(ms.si[k]):
                    if B.sparsity().has_nz(i, j):
                        entries[(int(row), int(col))] = -B[i, j]
        triplets = list(zip(*sp.get_triplet()))
        extra = set(entries) - set(triplets)
        if extra:  # a derivative the chain rule keeps that AD found structurally zero
            raise AssertionError(f"constraint Jacobian: entries {sorted(extra)[:3]} outside ca.jacobian's sparsity")
        return ca.SX(sp, ca.vertcat(*[entries.get(key, ca.SX(0.0)) for key in triplets]))

    def build(self) -> RTIFunctions:
        """Every Function (compiled to C with the option ``codegen``)."""
        problem, ms = self.problem, self.transcription
        lay, nx = ms.layout, problem.nx
        angles = [int(i) for i in problem.angle_indices]
        w_prev, t, cold = ca.SX.sym("w_prev", lay.nw), ca.SX.sym("t"), ca.SX.sym("cold")
        wl = ca.SX.sym("w_lin", lay.nw)
        ref = ca.SX.sym("ref", ms.p.shape[0])
        r_l = ca.substitute(ms.r, ca.vertcat(ms.w, ms.p), ca.vertcat(wl, ref))
        g_l = ca.substitute(ms.g, ca.vertcat(ms.w, ms.p), ca.vertcat(wl, ref))
        fs_l = ca.substitute(ms.slack_cost, ms.w, wl) if lay.nslack else ca.SX(0)
        r_l, Jr = self.residual_and_jacobian(r_l, wl, ref)
        Jg = self.constraint_jacobian(g_l, wl)
        # the upper triangle mirrored (the same numbers: a product and its transpose's add the same terms in the
        # same order; the lower triangle's products are not evaluated)
        H = ca.triu2symm(ca.triu(2 * ca.mtimes(Jr.T, Jr)))
        q = 2 * ca.mtimes(Jr.T, r_l)
        if lay.nslack:
            Hs, qs = ca.hessian(fs_l, wl)
            H, q = H + Hs, q + qs
        q = ca.densify(q)  # a state in no residual (the drive's extras, mpc.actuation) leaves structural zeros
        lin = ca.Function("lin", [wl, ref], [H, q, Jg, g_l, ca.sumsqr(r_l) + fs_l])
        self.H_sp, self.A_sp = lin.sparsity_out(0), lin.sparsity_out(2)
        reuse_map = self.jacobian_shift_map()
        n_ref = nx * (lay.N + 1) + problem.nu * lay.N
        A_prev, ref_prev = ca.SX.sym("A_prev", self.A_sp.nnz()), ca.SX.sym("ref_prev", n_ref)

        def preparation(X_ref: ca.SX, U_ff: ca.SX, cold_flag: ca.SX | float, reuse: bool) -> list:
            wbar = ms.guess(w_prev, X_ref, U_ff, cold_flag)
            Hb, qb, Ab, gb, fb = lin(wbar, ca.vertcat(ca.vec(X_ref), ca.vec(U_ff), t))
            if reuse:  # the dynamics Jacobians of stages 0..N-2: the previous step's, shifted by one stage
                nz = [Ab.nz[e] for e in range(self.A_sp.nnz())]
                for e, e_prev in reuse_map:
                    if not nz[e].is_constant():
                        nz[e] = A_prev[e_prev]
                Ab = ca.SX(self.A_sp, ca.vertcat(*nz))
            # The QP without its inequalities (input bounds, wheel-speed rows, soft state rows
            # with their slacks at zero) is solved by a Riccati recursion in the preparation
            # phase, as dw = M e0 + m in the error e0 = x_measured - x_lin,0. When that
            # solution satisfies every inequality it is the QP's optimum (convex QP; zero
            # slacks cost nothing); else the feedback phase solves the general QP.
            gains = self.algebra.gains(Hb, qb, Ab, gb)
            return [wbar, Hb, qb, Ab, gb, fb, X_ref[angles, 0], gains, ca.vertcat(ca.vec(X_ref), ca.vec(U_ff))]

        prep_names = list(PREP_OUTPUTS)
        # Every preparation takes the previous sample's horizon reference and shifts it (only its last sample
        # evaluated): the kept one on an exact next sample, else reference(t - dt) (the driver's choice).
        X_prev = ca.reshape(ref_prev[:nx * (lay.N + 1)], nx, lay.N + 1)
        U_prev = ca.reshape(ref_prev[nx * (lay.N + 1):], problem.nu, lay.N)
        X_next, U_next = problem.next_horizon_reference(t, X_prev, U_prev)
        X_ref, U_ff = problem.horizon_reference(t)
        horizon_reference = ca.Function("rti_horizon_reference", [t], [ca.vertcat(ca.vec(X_ref), ca.vec(U_ff))],
                                        ["t"], ["reference"])
        prep = ca.Function("rti_prep", [w_prev, t, cold, ref_prev], preparation(X_next, U_next, cold, False),
                           ["w_prev", "t", "cold", "reference_prev"], prep_names, self.cold_options)
        # The shifted step (exact next sample, the plan moved little since the Jacobians in use were
        # evaluated): the previous step's dynamics Jacobians shifted by one stage too, only the last
        # stage's evaluated (see the option reuse_jacobians).
        # Built only with reuse_jacobians (without it no step is shifted).
        prep_shifted = None
        if self.values["reuse_jacobians"]:
            prep_shifted = ca.Function("rti_prep_shifted", [w_prev, t, cold, A_prev, ref_prev],
                                       preparation(X_next, U_next, 0.0, True),
                                       ["w_prev", "t", "cold", "A_prev", "reference_prev"], prep_names, self.cse)
        self.gains_size = int(prep.sparsity_out(7).nnz())

        qp_name = self.values["qp_solver"]
        if qp_name == "auto":
            # With soft state bounds or general constraints (slack variables in the QP) hpipm's dual check
            # and qrqp's KKT check failed in the benchmarks where daqp's did not; without them (the
            # wheel-speed rows alone included) hpipm is the fastest plugin that did not fail.
            # daqp is dense: past DENSE_QP_MAX_VARIABLES (many soft rows, e.g. obstacles) hpipm (50 discs:
            # daqp took seconds per step, hpipm 20-40 ms).
            other_soft = bool(problem.soft_indices) or bool(problem.config.constraints)
            small = lay.nw <= DENSE_QP_MAX_VARIABLES
            qp_name = "daqp" if lay.nslack and other_soft and small else "hpipm"
            if self.rate is not None:
                # a rate limit's last commands enter no cost (zero Hessian rows): hpipm's and daqp's solutions
                # failed the KKT check on that QP from the offset start, osqp's held it to 1e-10 (and failed
                # others with torque bounds too: a QP without other path rows is condensed, below)
                qp_name = "osqp"
        plugin_options = QP_PLUGIN_OPTIONS[qp_name]
        if qp_name == "hpipm" and lay.nslack:
            plugin_options = merge_options(plugin_options, HPIPM_SOFT_ROW_OPTIONS)
        conic_options = merge_options({"error_on_fail": False}, plugin_options,
                                      self.options.solver_options(self.values, qp_name))
        solver = ca.conic("rti_qp", qp_name, {"h": self.H_sp, "a": self.A_sp}, conic_options)
        # the condensed input-bound QP (DAQP's settings under "condensed")
        solver_options = {**conic_options, **self.options.solver_options(self.values, "condensed")}
        feedback = conic_feedback(problem, ms, self.H_sp, self.A_sp, solver)

        sweep = self.sweep()
        # The condensed QP holds the input bounds only: it serves problems without path constraints.
        path_rows = not all(ms.equality)
        condense = rollout = None
        method = self.values["bounded_qp"]
        if method == "auto":
            method = "condensed" if lay.N <= CONDENSE_MAX_HORIZON else "sparse"
        if method == "condensed" and not path_rows:
            condense, rollout = self.condensing()
        # With a torque-rate limit and no other path rows: condensed with the rate rows as general rows (the
        # twin of the exported step's dense QP, .sparse_qp), exact where osqp's ADMM failed the KKT
        # check on some of these QPs.
        condense_rate = rollout_rate = None
        rate_rows_only = (self.rate is not None and not lay.nslack and
                          {i for i, eq in enumerate(ms.equality) if not eq} == {int(i) for i in self.rate.rows})
        if method == "condensed" and rate_rows_only:
            condense_rate, rollout_rate = self.condensing(rate_rows=True)
        # Other path rows: the sparse QP condensed onto the inputs and slacks with all its path rows as general
        # rows (the exported C step's QP, the same Functions), by DAQP where osqp's ADMM failed the KKT check.
        condense_path = rollout_path = None
        condensable = lay.N * (lay.nu + lay.nslack) <= DENSE_QP_MAX_VARIABLES
        finite = [i for i, eq in enumerate(ms.equality) if not eq and np.isfinite([ms.lbg[i], ms.ubg[i]]).any()]
        if method == "condensed" and finite and not rate_rows_only and condensable:
            condense_path, rollout_path, _ = sparse_qp_functions(ms, problem.s_bound, self.H_sp, self.A_sp,
                                                                 self.gains_size, cse=False)
        # Active input bounds: the active-set Riccati method first (its solution is the QP's when the
        # path constraints hold there with zero slack, as for the sweep; else the sparse QP).
        active_set = self.values["active_set_iter"] > 0 and (bool(np.any(np.isfinite(problem.s_bound)))
                                                              or self.rate is not None)
        resolve = self.resolve() if active_set else None
        variants: list[tuple[str, ca.Function, list]] = [("", prep, [ref_prev])]
        if prep_shifted is not None:
            variants.append(("_shifted", prep_shifted, [A_prev, ref_prev]))
        fused = self.fused(variants, [w_prev, t, cold], sweep, resolve is not None)
        replan = self.replan()
        if self.values["codegen"]:
            replan = compile_function(replan)
            horizon_reference = compile_function(horizon_reference)
            prep = compile_function(prep)
            prep_shifted = compile_function(prep_shifted) if prep_shifted is not None else None
            sweep = compile_function(sweep)
            fused = {key: compile_function(f) for key, f in fused.items()}
            resolve = compile_function(resolve) if resolve is not None else None
            condense = compile_function(condense) if condense is not None else None
            rollout = compile_function(rollout) if rollout is not None else None
            condense_rate = compile_function(condense_rate) if condense_rate is not None else None
            rollout_rate = compile_function(rollout_rate) if rollout_rate is not None else None
            # (condense_path / rollout_path stay in CasADi's virtual machine: they run on the few steps that go
            # to the QP, the car's at N = 20 in 0.34 ms, and compiling condense_path took 77 s, twice the
            # largest common Function's 37 s)
        return RTIFunctions(
            transcription=ms, qp_solver=qp_name, solver=solver, solver_options=solver_options,
            H_sp=self.H_sp, A_sp=self.A_sp, reuse_map=reuse_map, drift_index=self.drift_index,
            gap_index=self.gap_index, gains_size=self.gains_size, rate=self.rate, prep=prep, prep_shifted=prep_shifted,
            feedback=feedback, sweep=sweep, whole=fused["whole"], whole_clamped=fused.get("whole_clamped"),
            whole_shifted=fused.get("whole_shifted"), whole_clamped_shifted=fused.get("whole_clamped_shifted"),
            resolve=resolve, condense=condense, rollout=rollout, condense_rate=condense_rate,
            rollout_rate=rollout_rate, condense_path=condense_path, rollout_path=rollout_path, replan=replan,
            horizon_reference=horizon_reference)

    def fused(self, variants: list, head: list, sweep: ca.Function, clamped: bool) -> dict[str, ca.Function]:
        """The fused steps (a step that was not prepared beforehand): preparation, angle alignment and sweep in
        one call (one pass of CasADi's virtual machine, no Python in between); with inputs on their bounds in
        the shifted plan (``clamped``: the active-set Riccati method is on), the clamped recursion instead.
        Each comes fresh and, with reuse_jacobians, shifted (``variants``: (suffix, preparation Function, its
        inputs after ``head`` = (w_prev, t, cold): the previous sample's reference, and the kept Jacobians)).

        Outputs: FUSED_OUTPUTS; a clamped step's also "path_excess" and CLAMPED_QP_DATA. An unclamped step
        whose sweep is not the QP's solution gets the QP's data from the preparation Function (the same
        inputs, :meth:`RTIBackend._qp_data`): outputting it here would add instructions to every common step.
        """
        pr, lay, algebra = self.problem, self.transcription.layout, self.algebra
        angles = [int(i) for i in pr.angle_indices]
        x_meas, s_off = ca.SX.sym("x_meas", pr.nx), ca.SX.sym("s_off", pr.nu)
        head_names = ["w_prev", "t", "cold", "x_meas", "s_off"]
        fused: dict[str, ca.Function] = {}  # "whole", "whole_clamped" and their "_shifted"
        for suffix, prep_fn, carry in variants:
            carry_names = prep_fn.name_in()[len(head):]
            o = dict(zip(PREP_OUTPUTS, prep_fn(*head, *carry)))
            x_al = x_meas + pr.branch_shift(o["reference_angles"], x_meas[angles])
            w, s_max, cost, act = sweep(o["gains"], x_al, o["w_lin"], o["H"], o["q"], o["cost_lin"], o["A"],
                                        o["g"], s_off)
            gaps = o["g"][self.gap_index]  # the shifted plan's own gaps x_{k+1} - F(x_k, u_k)
            jump = _nan_max(ca.fabs(ca.vertcat(x_al - o["w_lin"][:pr.nx], gaps)))  # ... and the measurement's
            shift = x_al[angles] - x_meas[angles]
            common = [o["w_lin"], o["A"], o["reference"], shift, x_al]
            options = self.cse if suffix else self.cold_options
            fused["whole" + suffix] = ca.Function(
                f"rti_step{suffix}", [*head, x_meas, s_off, *carry],
                [*common, w, s_max, cost, jump, act, self.drift(w, o["w_lin"])],
                [*head_names, *carry_names], list(FUSED_OUTPUTS), options)
            if clamped:
                act_in = ca.SX.sym("act", lay.N * lay.nu)
                Gc, w, changes, cost, act, rows = algebra.active_set_step(
                    o["H"], o["q"], algebra.dynamics(o["A"], o["g"]), act_in, x_al, o["w_lin"], o["cost_lin"],
                    s_off, o["A"], o["g"])
                fused["whole_clamped" + suffix] = ca.Function(
                    f"rti_step_clamped{suffix}", [*head, x_meas, s_off, act_in, *carry],
                    [*common, w, changes, cost, jump, act, self.drift(w, o["w_lin"]), rows,
                     *[o[name] for name in CLAMPED_QP_DATA[:-1]], Gc],
                    [*head_names, "active_set", *carry_names], [*FUSED_OUTPUTS, "path_excess", *CLAMPED_QP_DATA],
                    options)
        return fused

    def rate_clamp(self) -> RateClamp | None:
        """The torque-rate limit (``MPCConfig.torque_rate_limit``) as a clamp of the active-set Riccati method:
        the last command's states, the bound on s_k - p_k and the rate rows of the constraint vector (the last
        ``n_rate_rows`` of each stage's path constraints, :class:`mpc.transcription.MultipleShooting`); None
        without a limit."""
        pr, ms = self.problem, self.transcription
        last = pr.actuator.last_index
        if last is None:
            return None
        nu, n_rate = pr.nu, pr.n_rate_rows
        rows = []
        for k in range(ms.layout.N):
            start = int(ms.gap_rows[k][-1]) + 1
            count = pr.n_constraints if k > 0 else len(pr.input_rows)
            rows.append(np.arange(start + count - n_rate, start + count))
        # each rate row (upper rows, then lower rows) in s_k,i and p_k,i alone
        sp = ca.jacobian_sparsity(ms.g, ms.w).T  # (column r: the variables of row r)
        for k, stage_rows in enumerate(rows):
            for j, row in enumerate(stage_rows):
                i = j % nu
                found = {int(c) for c in sp.row()[sp.colind()[row]:sp.colind()[row + 1]]}
                if found != {int(ms.si[k][i]), int(ms.xi[k][last.start + i])}:
                    raise AssertionError(f"constraint row {row} is not the rate row of input {i} at stage {k}")
        bound = np.asarray(pr.actuator.rate_limit, dtype=float) * pr.config.dt / pr.u_scale
        return RateClamp(last=np.arange(last.start, last.stop), bound=bound, rows=np.concatenate(rows))

    def jacobian_shift_map(self) -> list[tuple[int, int]]:
        """Pairs (e, e_prev) of nonzeros of the constraint Jacobian: entry e, a derivative of stage k's gap
        row in x_k or s_k (k = 0..N-2), is entry e_prev of the previous step's Jacobian (stage k + 1's).

        The shifted plan's stage k is the previous plan's stage k + 1, so a step that reuses the
        Jacobians takes these entries from the previous step's and evaluates only stage N-1's
        (and the path-constraint rows). Entries of the gap rows in x_{k+1} are the constant identity.
        """
        ms, lay = self.transcription, self.transcription.layout
        rows, cols = self.A_sp.get_triplet()
        index = {(r, c): e for e, (r, c) in enumerate(zip(rows, cols))}
        pairs = []
        for k in range(lay.N - 1):
            for row, row_next in zip(ms.gap_rows[k], ms.gap_rows[k + 1]):
                for col in (*ms.xi[k], *ms.si[k]):
                    e = index.get((int(row), int(col)))
                    if e is not None:
                        pairs.append((e, index[(int(row_next), int(col) + lay.stage)]))
        return pairs

    def drift(self, w: ca.SX, w_lin: ca.SX) -> ca.SX:
        """The plan's drift from its linearisation point: max |w - w_lin| over the states and scaled inputs of
        stages 1..N-1 (the points of the next step's reused Jacobians; see :meth:`RTIBackend.keep`)."""
        idx = [int(i) for i in self.drift_index]
        return _nan_max(ca.fabs(w[idx] - w_lin[idx])) if idx else ca.SX(0.0)

    def _qp_symbols(self) -> tuple[ca.SX, ...]:
        """Fresh symbols (gains, x_meas, w_lin, H, q, cost_lin, A, g, s_off) of a prepared QP's Function."""
        ms = self.transcription
        lay = ms.layout
        G, x_meas = ca.SX.sym("gains", self.gains_size), ca.SX.sym("x_meas", lay.nx)
        wl, q, f_lin = ca.SX.sym("w_lin", lay.nw), ca.SX.sym("q", lay.nw), ca.SX.sym("cost_lin")
        H = ca.SX.sym("H", self.H_sp)
        A_g, g_lin = ca.SX.sym("A", self.A_sp), ca.SX.sym("g", ms.lbg.size)
        s_off = ca.SX.sym("s_off", lay.nu)  # input bounds moved by a disturbance (scaled)
        return G, x_meas, wl, H, q, f_lin, A_g, g_lin, s_off

    def condensing(self, rate_rows: bool = False) -> tuple[ca.Function, ca.Function]:
        """The input-bounded QP condensed onto the input deviations du (N nu variables), and its rollout.

        ``condense(gains, H, q, x_meas, w_lin) -> (Hc, gc, lo, hi)``: min 1/2 du' Hc du + gc' du with
        lo <= du <= hi (:meth:`RiccatiAlgebra.condensed_qp`); with ``rate_rows`` also ``(C, rlo, rhi)``,
        the torque-rate rows rlo <= C du <= rhi (:meth:`RiccatiAlgebra.condensed_rate_rows`);
        ``rollout(gains, x_meas, w_lin, du, H, q, cost_lin) -> (w, cost)``.
        """
        G, x_meas, wl, H, q, _, _, _, _ = self._qp_symbols()
        lay = self.transcription.layout
        outputs, names = [*self.algebra.condensed_qp(G, H, q, x_meas, wl)], ["Hc", "gc", "lo", "hi"]
        if rate_rows:
            outputs += [*self.algebra.condensed_rate_rows(G, x_meas, wl)]
            names += ["C", "rlo", "rhi"]
        condense = ca.Function("rti_condense_rate" if rate_rows else "rti_condense", [G, H, q, x_meas, wl],
                               outputs, ["gains", "H", "q", "x_meas", "w_lin"], names, {})
        du, f_lin = ca.SX.sym("du", lay.N * lay.nu), ca.SX.sym("cost_lin")
        dw_v = self.algebra.condensed_rollout(G, x_meas, wl, du)
        cost = f_lin + 0.5 * ca.mtimes([dw_v.T, H, dw_v]) + ca.dot(q, dw_v)
        rollout = ca.Function("rti_rollout", [G, x_meas, wl, du, H, q, f_lin], [wl + dw_v, cost],
                              ["gains", "x_meas", "w_lin", "du", "H", "q", "cost_lin"], ["w", "cost"])
        return condense, rollout

    def replan(self) -> ca.Function:
        """``(w_prev, x_start) -> w``: the plan with its inputs rolled out through F from ``x_start`` at stage 1.

        After the shift by one sample the guess then starts at the measurement and has no gaps: the
        linearisation point for a robot moved far from its plan, from which the full Gauss-Newton
        steps of the old plan may alternate between the input bounds instead of returning to it.
        """
        ms, pr = self.transcription, self.problem
        N = ms.layout.N
        w_prev, x_start = ca.SX.sym("w_prev", ms.layout.nw), ca.SX.sym("x_start", pr.nx)
        w = ca.SX(w_prev)
        xk = x_start
        for k in range(1, N + 1):
            for j, i in enumerate(ms.xi[k]):
                w[int(i)] = xk[j]
            if k < N:
                xk = pr.F(xk, ca.DM(pr.u_scale) * w_prev[ms.si[k]])
        return ca.Function("rti_replan", [w_prev, x_start], [w], ["w_prev", "x_start"], ["w"])

    def resolve(self) -> ca.Function:
        """``(active_set, gains, H, q, x_meas, w_lin, cost_lin, s_off, A, g) -> (w, changes, cost,
        next_active_set, path_excess)``: one pass of the active-set Riccati method on a prepared QP (its
        dynamics from ``gains``)."""
        lay = self.transcription.layout
        act = ca.SX.sym("act", lay.N * lay.nu)
        G, x_meas, wl, H, q, f_lin, A_g, g_lin, s_off = self._qp_symbols()
        dynamics = [(A, B, c) for _, _, A, B, c in self.algebra.stage_blocks(G)]
        _, w, changes, cost, act_next, rows = self.algebra.active_set_step(H, q, dynamics, act, x_meas, wl,
                                                                           f_lin, s_off, A_g, g_lin)
        return ca.Function("rti_active_set", [act, G, H, q, x_meas, wl, f_lin, s_off, A_g, g_lin],
                           [w, changes, cost, act_next, rows],
                           ["active_set", "gains", "H", "q", "x_meas", "w_lin", "cost_lin", "s_off", "A", "g"],
                           ["w", "changes", "cost", "next_active_set", "path_excess"], self.cse)

    def sweep(self) -> ca.Function:
        """Feedback phase of the Riccati path: forward sweep from the measured state.

        ``(gains, x_meas, w_lin, H, q, cost_lin, A, g, s_off) -> (w, excess, cost, next_active_set)``; the
        excess is the largest violation of an inequality the recursion ignored: max_i |s_i - s_off_i| /
        s_bound_i - 1 over the inputs and the linearised path constraints g(w_lin) + A dw outside [lbg, ubg]
        (<= 0: the sweep is the QP's solution); ``next_active_set`` marks the inputs beyond their upper (+1)
        or lower (-1) bound, the first active set of the active-set Riccati method. Slack variables are zero
        on this path.
        """
        pr, N = self.problem, self.transcription.layout.N
        si = self.transcription.si
        G, x_meas, wl, H, q, f_lin, A_g, g_lin, s_off = self._qp_symbols()
        dw_v, _ = self.algebra.forward(G, x_meas, wl)
        w = wl + dw_v
        s_moved = w[si.ravel()] - ca.repmat(s_off, N, 1)
        bound = ca.DM(np.tile(pr.s_bound, N))
        act = (s_moved > bound) - (s_moved < -bound)  # never for an unbounded input (inf)
        # (under a rate limit the driver adds the rate bounds' codes on the steps that need them)
        s_abs = ca.fabs(s_moved)
        if not np.all(pr.s_bound == 1.0):  # per-input bounds in scaled units (1 / inf = 0: unbounded)
            s_abs = s_abs * ca.DM(np.tile(1.0 / pr.s_bound, N))
        excess = _nan_max(s_abs) - 1.0
        rows = self.algebra.row_excess(A_g, g_lin, dw_v)
        if rows is not None:  # path constraints (wheel speeds, soft state bounds) of the linearised QP
            excess = ca.if_else(rows < excess, excess, rows)  # (fmax would drop a NaN row excess)
        cost = f_lin + 0.5 * ca.mtimes([dw_v.T, H, dw_v]) + ca.dot(q, dw_v)
        return ca.Function("rti_sweep", [G, x_meas, wl, H, q, f_lin, A_g, g_lin, s_off], [w, excess, cost, act],
                           ["gains", "x_meas", "w_lin", "H", "q", "cost_lin", "A", "g", "s_off"],
                           ["w", "excess", "cost", "next_active_set"], self.cse)


def _nan_max(v: ca.SX) -> ca.SX:
    """The largest entry of ``v``, NaN when one is (``ca.mmax`` folds with C99 fmax, which drops a NaN unless
    every entry is one): a plan, measurement or step with a NaN in it is far, drifted and in excess, as numpy's
    max in the driver and the exported loop's ``max_nan`` take it. +inf stays +inf (the sum is NaN only with a
    NaN in it)."""
    return ca.if_else(ca.sum1(ca.fabs(v)) <= np.inf, ca.mmax(v), np.nan)
