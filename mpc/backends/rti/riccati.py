"""The symbolic algebra of the RTI's QP: Riccati recursion, forward sweep, active-set pass, condensing.

The RTI QP (a Gauss-Newton linearisation of :class:`mpc.transcription.MultipleShooting`)
has the stage structure of an optimal control problem: its gap rows
x_{k+1} - F(x_k, u_k) linearise to dx_{k+1} = A_k dx_k + B_k du_k + c_k, its
Hessian is block diagonal per stage. :class:`RiccatiAlgebra` builds, from the
CasADi SX expressions of that QP, the backward Riccati pass (free or with some
inputs clamped on their bounds), the forward sweep from a measured state, one
pass of the active-set Riccati method and the QP condensed onto the inputs.
It returns expressions, not Functions: :mod:`.build` wraps them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ...transcription import MultipleShooting

#: A clamped input leaves its bound when its multiplier is below -ACTIVE_SET_DUAL_TOL (scaled cost gradient).
ACTIVE_SET_DUAL_TOL = 1e-10
#: A clamped input moves to its other bound on the same side (torque bound / rate bound) when it exceeds that
#: one by more than this (scaled units; below it round-off of two coinciding bounds).
ACTIVE_SET_PRIMAL_TOL = 1e-12


@dataclass(frozen=True)
class RateClamp:
    """A torque-rate limit |s_k - p_k| <= bound as a clamp of the active-set Riccati method.

    p_k is the last command, a state (``MPCConfig.torque_rate_limit``, :mod:`mpc.actuation`), in the units
    of the scaled inputs s. An input clamped on its rate bound is an affine function of the stage's state,
    du_k = dp_k + v (active-set code +2 / -2), one clamped on its torque bound a constant (+1 / -1).

    Attributes
    ----------
    last : ndarray of int (nu,)
        The last command's positions in the state.
    bound : ndarray (nu,)
        The bound on s_k - p_k: r dt / u_scale.
    rows : ndarray of int
        The rate rows of the transcription's constraint vector: the clamped passes hold them, so the
        path-constraint check of a clamped pass leaves them out.
    """

    last: np.ndarray
    bound: np.ndarray
    rows: np.ndarray


def symmetric_from_upper(M: ca.SX) -> ca.SX:
    """The symmetric matrix with the upper triangle of ``M`` (removes round-off asymmetry, no arithmetic)."""
    n = M.shape[0]
    return ca.vertcat(*[ca.horzcat(*[M[min(i, j), max(i, j)] for j in range(n)]) for i in range(n)])


def _pick(condition: Any, x: Any, y: Any) -> Any:
    """Elementwise ``x`` where ``condition`` (0 / 1) holds, else ``y``."""
    return y + condition * (x - y)


def inv_small(A: ca.SX) -> ca.SX:
    """Explicit inverse of a symbolic 1 x 1 or 2 x 2 matrix (cheaper than a symbolic QR)."""
    if A.shape == (1, 1):
        return 1 / A
    if A.shape == (2, 2):
        det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
        return ca.vertcat(ca.horzcat(A[1, 1], -A[0, 1]), ca.horzcat(-A[1, 0], A[0, 0])) / det
    return ca.inv(A)


def _shaped(column: ca.SX, rows: int, cols: int, template: ca.SX | None) -> ca.SX:
    """The ``rows x cols`` matrix stored column-major in ``column``; with a ``template``, only its structural
    nonzeros, its constant entries taken from it (the values ``column`` holds there)."""
    if template is None:
        return ca.reshape(column, rows, cols)
    sp = template.sparsity()
    if sp.nnz() == 0:
        return ca.SX(rows, cols)
    r, c = sp.get_triplet()
    nz = [template.nz[e] if template.nz[e].is_constant() else column[i + j * rows]
          for e, (i, j) in enumerate(zip(r, c))]
    return ca.SX(sp, ca.vertcat(*nz))


class RiccatiAlgebra:
    """The stage-wise algebra of the RTI QP of one transcription.

    Parameters
    ----------
    transcription : MultipleShooting
        The transcription whose QP this is (index maps, gap rows, path-constraint rows and bounds).
    s_bound : ndarray (nu,)
        The bound on the scaled inputs (inf: unbounded, never clamped).
    rate : RateClamp, optional
        A torque-rate limit held by the active-set passes (codes +-2) instead of the general QP.
    structured : bool
        Unpack the stage dynamics of a gains vector (:meth:`stage_blocks`) with the sparsity of the
        transcription's gap-row Jacobian and its constant entries (x_{k+1} = x_k + dt v_k has the constants 1
        and dt): the passes that read the dynamics from the gains (active-set passes, sweep, condensing) skip
        the structural zeros and the products with constants. The same numbers (the skipped products are with
        exact zeros and the constants are the values the gains hold); False: dense.

    Notes
    -----
    The gains vector of :meth:`gains` holds per stage (K, k, A, B, c), flattened; a clamped pass's
    (:meth:`backward` with ``clamp``) appends per stage (Q_uu, Q_ux, q_u) after the N stage blocks.
    ``clamp = (act, lo, hi)``: the active set (+1 / -1: the input on its upper / lower bound, 0: free)
    and the deviation bounds of :meth:`deviation_bounds`; with a rate limit ``(act, lo, hi, rlo, rhi)``,
    codes +2 / -2 for the upper / lower rate bound and the bounds of :meth:`rate_deviation_bounds`.
    """

    def __init__(self, transcription: MultipleShooting, s_bound: np.ndarray, rate: RateClamp | None = None,
                 structured: bool = False) -> None:
        self.transcription = transcription
        self.s_bound = np.asarray(s_bound, dtype=float)
        self.rate = rate
        # per stage the templates (A_k, B_k): their sparsity, constant entries as constants (see stage_blocks)
        self.templates: list[tuple[ca.SX, ca.SX]] | None = None
        if structured:
            ms = transcription
            jacobian = ca.jacobian(ms.g, ms.w)
            self.templates = [(A, B) for A, B, _ in self.dynamics(jacobian, ms.g)]

    def dynamics(self, A: ca.SX, g: ca.SX) -> list[tuple[ca.SX, ca.SX, ca.SX]]:
        """Stage dynamics (A_k, B_k, c_k) of the linearised gap rows (see :meth:`gains`)."""
        ms = self.transcription
        rows = list(ms.gap_rows)
        return [(-A[rows[k], ms.xi[k]], -A[rows[k], ms.si[k]], -g[rows[k]]) for k in range(ms.layout.N)]

    def gains(self, H: ca.SX, q: ca.SX, A: ca.SX, g: ca.SX) -> ca.SX:
        """Riccati recursion for the equality-constrained RTI QP: per stage (K, k, A, B, c), flattened.

        The feedback is du_k = K_k dx_k + k_k along dx_{k+1} = A_k dx_k + B_k du_k + c_k.

        The stage blocks are sliced out of the same H, q, J_g and g(w_lin) that the
        general QP receives. Gap rows k: x_{k+1} - F(x_k, u_k), so
        dx_{k+1} = A_k dx_k + B_k du_k + c_k with A_k = -dg/dx_k, B_k = -dg/du_k, c_k = -g_k.
        """
        return self.backward(H, q, self.dynamics(A, g))

    def backward(self, H: ca.SX, q: ca.SX, dynamics: list, clamp: tuple | None = None) -> ca.SX:
        """The backward Riccati pass over the stage dynamics [(A_k, B_k, c_k)], as a flattened gains vector.

        ``clamp = (act, lo, hi)`` holds the inputs with act_i = +1 (-1) on their upper (lower)
        deviation bound hi_i (lo_i): with m the clamped mask, D = I - diag(m) and v the clamp
        values, the stage's input is du = -(D Z D) (Q_uu, Q_ux dx + q_u + Q_uu m v) + m v with
        Z = (D Q_uu D + diag(m))^-1 (block diagonal, the identity on the clamped inputs); the
        cost-to-go keeps the unclamped form P = Q_xx + Q_ux' K, p = q_x + Q_ux' k (the
        clamped rows of K are zero and the free rows of Q_uu du + Q_ux dx + q_u vanish). With a rate
        limit an input on its rate bound is du = T dx + v (T picks the last command): K = T - (D Z D)
        (Q_ux + Q_uu T) and the cost-to-go is Q at du = K dx + k in full. The clamped gains vector
        appends (Q_uu, Q_ux, q_u) per stage after the N stage blocks: the
        forward sweep needs them for the clamped inputs' multipliers.
        """
        ms = self.transcription
        N = ms.layout.N
        xi, si = ms.xi, ms.si
        P, p = H[xi[N], xi[N]], q[xi[N]]
        gains: list[tuple[ca.SX, ca.SX]] = []
        extras: list[ca.SX] = []
        for k in reversed(range(N)):
            cost = (H[xi[k], xi[k]], H[si[k], si[k]], H[si[k], xi[k]], q[xi[k]], q[si[k]])
            K, kff, P, p, extra = self.backward_stage(P, p, cost, dynamics[k],
                                                      None if clamp is None else self.stage_clamp(clamp, k))
            gains.append((K, kff))
            if extra is not None:
                extras.append(extra)
        gains.reverse()
        extras.reverse()
        blocks = [ca.vertcat(ca.vec(ca.densify(gains[k][0])), ca.densify(gains[k][1]),
                             *[ca.vec(ca.densify(M)) for M in dynamics[k]]) for k in range(N)]
        return ca.densify(ca.vertcat(*blocks, *[ca.densify(e) for e in extras]))

    def stage_clamp(self, clamp: tuple, k: int) -> tuple:
        """Stage ``k``'s part of ``clamp = (act, lo, hi[, rlo, rhi])`` (nu entries each): the clamp of
        :meth:`backward_stage` and :meth:`forward_stage`."""
        nu = self.transcription.layout.nu
        return tuple(b[k * nu:(k + 1) * nu] for b in clamp)

    def backward_stage(self, P: ca.SX, p: ca.SX, cost: tuple, dynamics: tuple,
                       clamp: tuple | None = None) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX | None]:
        """One stage of :meth:`backward`: from the cost-to-go (P, p) of stage k + 1, the stage's cost blocks
        ``cost = (H_xx, H_uu, H_ux, q_x, q_u)`` and ``dynamics = (A_k, B_k, c_k)``, the feedback (K, kff) and the
        cost-to-go (P, p) of stage k; with the stage's ``clamp`` (:meth:`stage_clamp`) also (Q_uu, Q_ux, q_u)
        flattened (the clamped gains vector's extra block), else None. The equations: :meth:`backward`."""
        nx = self.transcription.layout.nx
        Hxx, Huu, Hux, q_x, q_u = cost
        Ak, Bk, ck = dynamics
        PA, PB = ca.mtimes(P, Ak), ca.mtimes(P, Bk)  # shared products
        Pc_p = ca.mtimes(P, ck) + p
        Qxx = Hxx + ca.mtimes(Ak.T, PA)
        Quu = symmetric_from_upper(Huu + ca.mtimes(Bk.T, PB))
        Qux = Hux + ca.mtimes(PB.T, Ak)  # B'PA as (PB)'A: A is sparse (fewer products than B'(PA))
        qx = q_x + ca.mtimes(Ak.T, Pc_p)
        qu = q_u + ca.mtimes(Bk.T, Pc_p)
        extra = None
        if clamp is None:
            sol = ca.mtimes(inv_small(Quu), ca.horzcat(Qux, qu))
            K, kff = -sol[:, :nx], -sol[:, nx]
        else:
            m, v = self.clamped(clamp, 0)
            free = 1 - m
            Z = inv_small(Quu * ca.mtimes(free, free.T) + ca.diag(m))
            ZD = Z - ca.diag(m)  # D Z D
            mv = m * v
            T = self.rate_feedback(clamp, 0)
            if T is None:
                sol = ca.mtimes(ZD, ca.horzcat(Qux, qu + ca.mtimes(Quu, mv)))
                K, kff = -sol[:, :nx], mv - sol[:, nx]
            else:  # inputs on a rate bound follow the last command: du_c = T dx + v
                sol = ca.mtimes(ZD, ca.horzcat(Qux + ca.mtimes(Quu, T), qu + ca.mtimes(Quu, mv)))
                K, kff = T - sol[:, :nx], mv - sol[:, nx]
            extra = ca.vertcat(ca.vec(symmetric_from_upper(Quu)), ca.vec(Qux), qu)
        if clamp is not None and self.rate is not None:
            # the clamped rows of K are not zero: the cost-to-go in full, Q at du = K dx + kff
            P = symmetric_from_upper(Qxx + ca.mtimes(Qux.T, K) + ca.mtimes(K.T, Qux + ca.mtimes(Quu, K)))
            p = qx + ca.mtimes(Qux.T, kff) + ca.mtimes(K.T, qu + ca.mtimes(Quu, kff))
        else:
            P = symmetric_from_upper(Qxx + ca.mtimes(Qux.T, K))
            p = qx + ca.mtimes(Qux.T, kff)
        return K, kff, P, p, extra

    def deviation_bounds(self, wl: ca.SX, s_off: ca.SX) -> tuple[ca.SX, ca.SX]:
        """Bounds lo, hi (N nu) of the input deviations du = s - s_lin, moved by the scaled disturbance;
        the unbounded inputs get 0 (they are never clamped, see :meth:`clamped`)."""
        ms = self.transcription
        N = ms.layout.N
        bound = ca.DM(np.tile(np.where(np.isfinite(self.s_bound), self.s_bound, 0.0), N))
        s_lin = wl[ms.si.ravel()] - ca.repmat(s_off, N, 1)
        return -bound - s_lin, bound - s_lin

    def clamped(self, clamp: tuple, k: int) -> tuple[ca.SX, ca.SX]:
        """Mask m (1: on a bound) and clamp values v of stage ``k``'s inputs from ``clamp = (act, lo, hi)``
        (with a rate limit ``(act, lo, hi, rlo, rhi)``: an input on its rate bound is du = dp + v)."""
        act, lo, hi = clamp[:3]
        nu = self.transcription.layout.nu
        sl = slice(k * nu, (k + 1) * nu)
        torque_bounded = ca.DM(np.isfinite(self.s_bound).astype(float))
        if self.rate is None:
            a = act[sl] * torque_bounded
            up, down = a > 0, a < 0
            return up + down, up * hi[sl] + down * lo[sl]
        rlo, rhi = clamp[3:]
        a = act[sl]
        up, down = (a == 1) * torque_bounded, (a == -1) * torque_bounded
        rate_up, rate_down = a == 2, a == -2
        return (up + down + rate_up + rate_down,
                up * hi[sl] + down * lo[sl] + rate_up * rhi[sl] + rate_down * rlo[sl])

    def rate_feedback(self, clamp: tuple, k: int) -> ca.SX | None:
        """T (nu x nx) of stage ``k``'s inputs on a rate bound, du = T dx + v (T picks their last command);
        None without a rate limit."""
        if self.rate is None:
            return None
        lay = self.transcription.layout
        a = clamp[0][k * lay.nu:(k + 1) * lay.nu]
        T = ca.SX.zeros(lay.nu, lay.nx)
        for i, j in enumerate(self.rate.last):
            T[i, int(j)] = (a[i] == 2) + (a[i] == -2)
        return T

    def rate_deviation_bounds(self, wl: ca.SX) -> tuple[ca.SX, ca.SX]:
        """Bounds rlo, rhi (N nu) of du_k - dp_k (the input's deviation less its last command's): the rate
        limit |s_k - p_k| <= bound about the linearisation point (no disturbance offset: both are torques
        the plant feels)."""
        ms, rate = self.transcription, self.rate
        assert rate is not None  # (with a rate limit only)
        N = ms.layout.N
        change = ca.vertcat(*[wl[ms.si[k]] - wl[ms.xi[k][rate.last]] for k in range(N)])
        bound = ca.DM(np.tile(rate.bound, N))
        return -bound - change, bound - change

    def clamp_bounds(self, wl: ca.SX, s_off: ca.SX) -> tuple[ca.SX, ...]:
        """The bounds of a clamp: (lo, hi) of :meth:`deviation_bounds`, with a rate limit also (rlo, rhi)."""
        lo, hi = self.deviation_bounds(wl, s_off)
        return (lo, hi) if self.rate is None else (lo, hi, *self.rate_deviation_bounds(wl))

    def next_codes(self, a: ca.SX, du: ca.SX, dx: ca.SX, grad: ca.SX, bounds: tuple, k: int) -> ca.SX:
        """Stage ``k``'s next active-set codes with a rate limit: a clamped input (codes ``a``) keeps its bound
        while its multiplier has the right sign (``grad``) and moves to its other bound on the same side when
        it exceeds that one; a free input goes on the bound it exceeds most."""
        assert self.rate is not None
        nu = self.transcription.layout.nu
        sl = slice(k * nu, (k + 1) * nu)
        lo, hi, rlo, rhi = (b[sl] for b in bounds)
        change = du - dx[[int(j) for j in self.rate.last]]
        torque_bounded = ca.DM(np.isfinite(self.s_bound).astype(float))
        over_t, under_t = torque_bounded * (du - hi), torque_bounded * (lo - du)  # (unbounded: 0, never > 0)
        over_r, under_r = change - rhi, rlo - change
        free_up = _pick(over_r > 0, _pick(over_r > over_t, 2, 1), over_t > 0)
        free_down = _pick(under_r > 0, _pick(under_r > under_t, 2, 1), under_t > 0)
        codes = free_up - free_down
        tol, dual = ACTIVE_SET_PRIMAL_TOL, ACTIVE_SET_DUAL_TOL
        stays_up, stays_down = (a > 0) * (grad <= dual), (a < 0) * (grad >= -dual)
        up = _pick(a == 1, _pick(over_r > tol, 2, 1), _pick(over_t > tol, 1, 2))
        down = _pick(a == -1, _pick(under_r > tol, 2, 1), _pick(under_t > tol, 1, 2))
        return stays_up * up - stays_down * down + (a == 0) * codes

    def stage_blocks(self, G: ca.SX) -> list[tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]]:
        """Per stage (K, k, A, B, c) unpacked from the flattened gains vector of :meth:`gains` (A and B with the
        dynamics' structure when ``structured``)."""
        lay = self.transcription.layout
        nx, nu = lay.nx, lay.nu
        per = nu * nx + nu + nx * nx + nx * nu + nx
        blocks = []
        for k in range(lay.N):
            o = k * per
            K = ca.reshape(G[o:o + nu * nx], nu, nx)
            o += nu * nx
            kff = G[o:o + nu]
            o += nu
            A = _shaped(G[o:o + nx * nx], nx, nx, None if self.templates is None else self.templates[k][0])
            o += nx * nx
            B = _shaped(G[o:o + nx * nu], nx, nu, None if self.templates is None else self.templates[k][1])
            o += nx * nu
            blocks.append((K, kff, A, B, G[o:o + nx]))
        return blocks

    def forward(self, G: ca.SX, x_meas: ca.SX, wl: ca.SX,
                clamp: tuple | None = None) -> tuple[ca.SX, ca.SX | None]:
        """The forward sweep from ``x_meas`` with the gains ``G``: dw (slacks at zero) and, for clamped gains
        (``clamp = (act, lo, hi)`` of :meth:`backward`), the next active set.

        The next active set is the primal-dual active-set rule: a free input beyond a bound goes on
        it; a clamped input leaves its bound when its multiplier has the wrong sign (the gradient
        Q_uu du + Q_ux dx + q_u of the stage's cost-to-go pushes it inside by more than
        :data:`ACTIVE_SET_DUAL_TOL`). When the set does not change, the sweep satisfies the bounds
        and its multipliers are non-negative: it is the bounded QP's optimum.
        """
        ms = self.transcription
        lay = ms.layout
        N, nx, nu = lay.N, lay.nx, lay.nu
        per = nu * nx + nu + nx * nx + nx * nu + nx  # a stage block of the gains vector
        extra = nu * nu + nu * nx + nu  # (Q_uu, Q_ux, q_u) of a stage, after the N blocks
        dx = x_meas - wl[:nx]
        dw: list[Any] = [-wl[i] for i in range(lay.nw)]  # slacks at zero; states and inputs below
        acts = []
        for k, block in enumerate(self.stage_blocks(G)):
            stage = None
            if clamp is not None:
                o = N * per + k * extra
                stage = (self.stage_clamp(clamp, k), G[o:o + extra])
            du, dx_next, act = self.forward_stage(block, dx, *(stage or ()))
            if act is not None:
                acts.append(act)
            for j, i in enumerate(ms.xi[k]):
                dw[i] = dx[j]
            for j, i in enumerate(ms.si[k]):
                dw[i] = du[j]
            dx = dx_next
        for j, i in enumerate(ms.xi[N]):
            dw[i] = dx[j]
        return ca.vertcat(*dw), (ca.vertcat(*acts) if clamp is not None else None)

    def forward_stage(self, block: tuple, dx: ca.SX, clamp: tuple | None = None,
                      extra: ca.SX | None = None) -> tuple[ca.SX, ca.SX, ca.SX | None]:
        """One stage of :meth:`forward`: from the stage's gains block (K, kff, A, B, c) of :meth:`stage_blocks`
        and its state deviation ``dx``, the input deviation du, the next stage's dx and, with the stage's
        ``clamp`` (:meth:`stage_clamp`) and ``extra`` (its (Q_uu, Q_ux, q_u) of the clamped gains vector), its
        next active-set codes (else None). The rule: :meth:`forward`."""
        lay = self.transcription.layout
        nx, nu = lay.nx, lay.nu
        K, kff, A, B, c = block
        du = ca.mtimes(K, dx) + kff
        act = None
        if clamp is not None:
            assert extra is not None  # (a clamped stage has its multipliers' data)
            bounded = ca.DM(np.isfinite(self.s_bound).astype(float))  # unbounded inputs are never clamped
            a, lo, hi = clamp[:3]
            Quu = ca.reshape(extra[:nu * nu], nu, nu)
            Qux = ca.reshape(extra[nu * nu:nu * nu + nu * nx], nu, nx)
            grad = ca.mtimes(Quu, du) + ca.mtimes(Qux, dx) + extra[nu * nu + nu * nx:]
            if self.rate is not None:
                act = self.next_codes(a, du, dx, grad, clamp[1:], 0)
            else:
                m, _ = self.clamped(clamp, 0)
                up, down = a > 0, a < 0
                stays = up * (grad <= ACTIVE_SET_DUAL_TOL) - down * (grad >= -ACTIVE_SET_DUAL_TOL)
                leaves = (du > hi) - (du < lo)
                act = bounded * (stays + (1 - m) * leaves)
        return du, ca.mtimes(A, dx) + ca.mtimes(B, du) + c, act

    def active_set_step(self, H: ca.SX, q: ca.SX, dynamics: list, act: ca.SX, x_meas: ca.SX, wl: ca.SX,
                        f_lin: ca.SX, s_off: ca.SX, A_g: ca.SX,
                        g_lin: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
        """One pass of the active-set Riccati method: (clamped gains, w, changes, cost, next active set, the
        largest violation of the linearised path constraints with zero slacks, <= 0: they hold)."""
        clamp = (act, *self.clamp_bounds(wl, s_off))
        G = self.backward(H, q, dynamics, clamp)
        dw, act_next = self.forward(G, x_meas, wl, clamp)
        assert act_next is not None  # (clamped gains give the next set)
        m = ca.vertcat(*[self.clamped(clamp, k)[0] for k in range(self.transcription.layout.N)])
        changes = ca.sum1(ca.fabs(act_next - m * act))
        cost = f_lin + 0.5 * ca.mtimes([dw.T, H, dw]) + ca.dot(q, dw)
        rows = self.row_excess(A_g, g_lin, dw, clamped=True)
        return G, wl + dw, changes, cost, act_next, (ca.SX(-1.0) if rows is None else rows)

    def row_excess(self, A_g: ca.SX, g_lin: ca.SX, dw: ca.SX, clamped: bool = False) -> ca.SX | None:
        """Largest violation of the linearised path constraints g(w_lin) + A dw (wheel speeds, soft state
        bounds, general rows: slacks at zero) outside [lbg, ubg]; None without path constraints. A
        ``clamped`` pass leaves the rate rows out (it holds them, :class:`RateClamp`)."""
        ms = self.transcription
        held = set() if not clamped or self.rate is None else {int(i) for i in self.rate.rows}
        rows = [i for i, eq in enumerate(ms.equality) if not eq and i not in held]
        if not rows:
            return None
        g_rows = g_lin[rows] + ca.mtimes(A_g[rows, :], dw)
        lo, hi = ms.lbg[rows], ms.ubg[rows]
        parts = [g_rows[j] - hi[j] if np.isfinite(hi[j]) else None for j in range(len(rows))]
        parts += [lo[j] - g_rows[j] if np.isfinite(lo[j]) else None for j in range(len(rows))]
        excess = ca.mmax(ca.vertcat(*[p for p in parts if p is not None]))
        # mmax (fmax) skips NaN: a constraint that is not finite (NaN, inf) makes the excess NaN, so that no
        # path takes the step as solved
        return ca.if_else(ca.fabs(ca.sum1(g_rows)) < np.inf, excess, np.nan)

    def condensed_qp(self, G: ca.SX, H: ca.SX, q: ca.SX, x_meas: ca.SX,
                     wl: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        """The input-bounded QP condensed onto the input deviations du (N nu variables): (Hc, gc, lo, hi).

        min 1/2 du' Hc du + gc' du with lo <= du <= hi, from dx_{k+1} = A_k dx_k + B_k du_k + c_k,
        dx_0 = x_meas - x_lin,0, the stage dynamics taken from the gains vector ``G``
        (O(N^2 nx nu (nx + nu)), see the comments).
        """
        ms = self.transcription
        lay = ms.layout
        N, nx, nu = lay.N, lay.nx, lay.nu
        n = N * nu
        blocks = self.stage_blocks(G)
        xi, si = ms.xi, ms.si
        Qk = [H[xi[k], xi[k]] for k in range(N + 1)]
        Rk = [H[si[k], si[k]] for k in range(N)]
        Sk = [H[si[k], xi[k]] for k in range(N)]
        qx = [q[xi[k]] for k in range(N + 1)]
        qu = [q[si[k]] for k in range(N)]
        # free response (du = 0) and its costate: the gradient at du = 0
        dx0 = [x_meas - wl[:nx]]
        for k in range(N):
            _, _, A, _, c = blocks[k]
            dx0.append(ca.mtimes(A, dx0[k]) + c)
        lam = ca.mtimes(Qk[N], dx0[N]) + qx[N]
        grad: list[Any] = [None] * N
        for k in reversed(range(N)):
            _, _, A, B, _ = blocks[k]
            grad[k] = qu[k] + ca.mtimes(Sk[k], dx0[k]) + ca.mtimes(B.T, lam)
            lam = ca.mtimes(Qk[k], dx0[k]) + qx[k] + ca.mtimes(A.T, lam)
        # M_k = Q_k + A_k' M_{k+1} A_k (the state weight seen from stage k); with G_{i,j} the response of
        # dx_i to du_j (G_{j+1,j} = B_j, G_{i+1,j} = A_i G_{i,j}):
        # Hc_jj = R_j + B_j' M_{j+1} B_j,  Hc_ij = (M_{i+1} B_i)' G_{i+1,j} + S_i G_{i,j}  (i > j).
        M = Qk[N]
        Y: list[Any] = [None] * N
        for k in reversed(range(N)):
            A, B = blocks[k][2], blocks[k][3]
            Y[k] = ca.mtimes(M, B)
            M = symmetric_from_upper(Qk[k] + ca.mtimes([A.T, M, A]))
        Hc = ca.SX.zeros(n, n)
        for j in range(N):
            B = blocks[j][3]
            diag = Rk[j] + ca.mtimes(B.T, Y[j])
            Hc[j * nu:(j + 1) * nu, j * nu:(j + 1) * nu] = symmetric_from_upper(diag)
            resp = B  # G_{j+1,j}
            for i in range(j + 1, N):
                block = ca.mtimes(Sk[i], resp)
                resp = ca.mtimes(blocks[i][2], resp)  # G_{i+1,j}
                block = block + ca.mtimes(Y[i].T, resp)
                Hc[i * nu:(i + 1) * nu, j * nu:(j + 1) * nu] = block
                Hc[j * nu:(j + 1) * nu, i * nu:(i + 1) * nu] = block.T
        s_lin = wl[si.ravel()]
        bound = ca.DM(np.tile(self.s_bound, N))
        return ca.densify(Hc), ca.vertcat(*grad), -bound - s_lin, bound - s_lin

    def condensed_rate_rows(self, G: ca.SX, x_meas: ca.SX, wl: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        """The torque-rate rows of the QP condensed onto the input deviations du (:meth:`condensed_qp`): (C,
        rlo, rhi) with rlo <= C du <= rhi, one row per input and stage (N nu x N nu, dense).

        Row (k, i) is du_k,i - dp_k,i with dp_k the last command's deviation, a state: dx_k = f_k +
        sum_{j<k} G_{k,j} du_j (f_k the free response from dx_0 = x_meas - x_lin,0, G_{k,j} the response
        to du_j of :meth:`condensed_qp`), so the last commands (states with no cost: zero rows of the
        sparse Hessian) leave the QP; stage 0's is the measured one. The bounds are
        :meth:`rate_deviation_bounds`' moved by the free response's last commands.
        """
        rate = self.rate
        if rate is None:
            raise ValueError("condensed_rate_rows: the algebra has no torque-rate limit (rate=None)")
        lay = self.transcription.layout
        N, nx, nu = lay.N, lay.nx, lay.nu
        last = [int(j) for j in rate.last]
        blocks = self.stage_blocks(G)
        dx, free = x_meas - wl[:nx], []
        for k in range(N):
            free.append(dx[last])
            dx = ca.mtimes(blocks[k][2], dx) + blocks[k][4]
        C = ca.SX.zeros(N * nu, N * nu)
        for j in range(N):
            C[j * nu:(j + 1) * nu, j * nu:(j + 1) * nu] = ca.DM.eye(nu)
            resp = blocks[j][3]  # G_{j+1,j}
            for i in range(j + 1, N):
                C[i * nu:(i + 1) * nu, j * nu:(j + 1) * nu] = -resp[last, :]
                resp = ca.mtimes(blocks[i][2], resp)  # G_{i+1,j}
        rlo, rhi = self.rate_deviation_bounds(wl)
        shift = ca.vertcat(*free)
        return ca.densify(C), rlo + shift, rhi + shift

    def condensed_rollout(self, G: ca.SX, x_meas: ca.SX, wl: ca.SX, du: ca.SX) -> ca.SX:
        """The step dw (slacks at zero) of the input deviations ``du`` of :meth:`condensed_qp`, rolled out
        through the stage dynamics of ``G`` from dx_0 = x_meas - x_lin,0."""
        ms = self.transcription
        lay = ms.layout
        N, nx, nu = lay.N, lay.nx, lay.nu
        xi, si = ms.xi, ms.si
        dw: list[Any] = [-wl[i] for i in range(lay.nw)]  # slacks at zero
        dx = x_meas - wl[:nx]
        for k, (_, _, A, B, c) in enumerate(self.stage_blocks(G)):
            duk = du[k * nu:(k + 1) * nu]
            for jj, i in enumerate(xi[k]):
                dw[i] = dx[jj]
            for jj, i in enumerate(si[k]):
                dw[i] = duk[jj]
            dx = ca.mtimes(A, dx) + ca.mtimes(B, duk) + c
        for jj, i in enumerate(xi[N]):
            dw[i] = dx[jj]
        return ca.vertcat(*dw)
