"""Constrained Lagrangian system -> reduced state-space model (seed sec. 2.4.1).

The system

    M(q) q'' + V(q, q') + F(q') + G(q) = E(q) u - A(q)^T lambda,   A(q) q' = 0   (2.49)

with kinematics q' = S(q) v (2.50), A S = 0, is reduced by multiplying with S^T
(2.53) to

    M~ v' + V~ = E~ u,   M~ = S^T M S,  V~ = S^T M S' v + S^T (V + F + G),  E~ = S^T E   (2.54)

Everything is derived by CasADi's algorithmic differentiation from a Lagrangian
(or a mass matrix), never by hand:

    M = d^2 L / dq'^2,   V = (d^2 L / dq' dq) q' - dL/dq,   S' v = (d(S v)/dq) q'.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import casadi as ca
import numpy as np

SymbolicMap = Callable[[ca.SX], ca.SX]


@dataclass(frozen=True)
class ReducedModel:
    """Reduced state-space model x = [q; v] of a constrained mechanical system.

    Attributes
    ----------
    name : str
        Label of the model.
    nq, nv, nu : int
        Numbers of generalised coordinates, pseudo-velocities and inputs.
    forward : casadi.Function
        ``(x, u) -> xdot``, seed eq. 2.57.
    inverse : casadi.Function or None
        ``(x, vdot) -> u``, seed eq. 2.56 (None when S^T E is not square).
    linearised : casadi.Function
        ``(x, uz) -> xdot`` of the partially linearised model, seed eq. 2.58
        (uz are the pseudo-accelerations).
    reduced_mass, reduced_input : casadi.Function
        ``q -> M~`` and ``q -> E~`` (eq. 2.54).
    reduced_bias : casadi.Function
        ``x -> V~`` (eq. 2.54).
    kinematics, constraints : casadi.Function
        ``q -> S`` (n x (n-m)) and ``q -> A`` (m x n).
    state_labels, input_labels : tuple of str
    ignorable_coordinates : tuple of int
        Coordinates q_i found not to enter M~, V~, E~ (and folded out of them,
        see ``drop_ignorable`` of :func:`reduce_lagrangian`).
    """

    name: str
    nq: int
    nv: int
    nu: int
    forward: ca.Function
    inverse: ca.Function | None
    linearised: ca.Function
    reduced_mass: ca.Function
    reduced_bias: ca.Function
    reduced_input: ca.Function
    kinematics: ca.Function
    constraints: ca.Function
    state_labels: tuple[str, ...] = field(default=())
    input_labels: tuple[str, ...] = field(default=())
    ignorable_coordinates: tuple[int, ...] = field(default=())

    @property
    def nx(self) -> int:
        """Number of states, nq + nv."""
        return self.nq + self.nv


def null_space_from_constraints(
    A: ca.SX, q: ca.SX, velocity_indices: Sequence[int] | None = None
) -> ca.SX:
    """Kinematic matrix S(q) spanning the null space of A(q) (A S = 0).

    The coordinates listed in ``velocity_indices`` become the pseudo-velocities
    (their rows of S form the identity); the others are solved from A q' = 0.

    Parameters
    ----------
    A : casadi.SX
        Constraint matrix, m x n.
    q : casadi.SX
        Generalised coordinates (n).
    velocity_indices : sequence of int, optional
        n - m indices of the independent velocities. By default the first set
        (in lexicographic order) whose complementary block of A is
        well-conditioned at a random configuration is taken.
    """
    m, n = A.shape
    if velocity_indices is None:
        from itertools import combinations

        a_num = ca.Function("A", [q], [A])
        rng = np.random.default_rng(0)
        q_test = rng.uniform(-1.0, 1.0, q.shape[0])
        a_val = np.asarray(a_num(q_test))
        for cand in combinations(range(n), n - m):
            dep = [i for i in range(n) if i not in cand]
            if np.linalg.cond(a_val[:, dep]) < 1e8:
                velocity_indices = cand
                break
        else:
            raise ValueError("A(q) has no well-conditioned m x m block: are its rows independent?")
    velocity_indices = list(velocity_indices)
    if len(velocity_indices) != n - m or len(set(velocity_indices)) != n - m:
        raise ValueError(
            f"velocity_indices={velocity_indices!r}: expected {n - m} distinct indices in 0..{n - 1}"
        )
    dep = [i for i in range(n) if i not in velocity_indices]
    a_ind = A[:, velocity_indices]
    a_dep = A[:, dep]
    s_dep = -ca.solve(a_dep, a_ind)  # A_dep q'_dep + A_ind q'_ind = 0
    S = ca.SX.zeros(n, n - m)
    for j, i in enumerate(velocity_indices):
        S[i, j] = 1
    for j, i in enumerate(dep):
        S[i, :] = s_dep[j, :]
    return S


def reduce_lagrangian(
    q: ca.SX,
    dq: ca.SX,
    input_map: ca.SX,
    *,
    lagrangian: ca.SX | None = None,
    mass_matrix: ca.SX | None = None,
    kinematics: ca.SX | None = None,
    constraints: ca.SX | None = None,
    dissipation: ca.SX | None = None,
    gravity: ca.SX | None = None,
    velocity_indices: Sequence[int] | None = None,
    name: str = "reduced_model",
    state_labels: Sequence[str] = (),
    input_labels: Sequence[str] = (),
    drop_ignorable: bool = True,
) -> ReducedModel:
    """Build the reduced model (seed eqs. 2.54-2.58) of a constrained Lagrangian system.

    Parameters
    ----------
    q, dq : casadi.SX
        Column symbols of the generalised coordinates and velocities (n).
    input_map : casadi.SX
        E(q), n x r: generalised forces per unit input.
    lagrangian : casadi.SX, optional
        L(q, q'), scalar. Gives M = d^2L/dq'^2 and V = (d^2L/dq'dq) q' - dL/dq
        (the latter contains the potential forces). Exactly one of
        ``lagrangian`` and ``mass_matrix`` must be given.
    mass_matrix : casadi.SX, optional
        M(q), n x n, for a purely kinetic Lagrangian L = q'^T M(q) q' / 2.
    kinematics : casadi.SX, optional
        S(q), n x (n - m). At least one of ``kinematics`` and ``constraints``.
    constraints : casadi.SX, optional
        A(q), m x n. Given alone, S is computed as its null space; given alone,
        S yields A by a partition that is valid where the chosen rows of S are
        invertible; given both, A S = 0 is checked.
    dissipation : casadi.SX, optional
        Power dissipation function P(q, q'); F = dP/dq' (seed eq. 2.46).
    gravity : casadi.SX, optional
        G(q), n, generalised gravity forces not already in the Lagrangian.
    velocity_indices : sequence of int, optional
        With ``constraints``: which q' are the pseudo-velocities.
    name, state_labels, input_labels
        Labels carried by the model.
    drop_ignorable : bool
        Detect coordinates on which M~, V~, E~ do not depend (numerically, at
        random points) and set them to zero in those expressions, which folds
        terms like cos^2 + sin^2 into constants (2.5x cheaper for the robot).
        The result is checked against the original at other random points;
        the dropped indices are reported in ``ignorable_coordinates``.

    Returns
    -------
    ReducedModel
    """
    n = q.shape[0]
    if q.shape != (n, 1) or dq.shape != (n, 1):
        raise ValueError(f"q and dq must be column symbols of equal length; got {q.shape} and {dq.shape}")
    if (lagrangian is None) == (mass_matrix is None):
        raise ValueError("give exactly one of lagrangian= and mass_matrix=")
    if kinematics is None and constraints is None:
        raise ValueError("give kinematics= (S), constraints= (A), or both")
    if input_map.shape[0] != n:
        raise ValueError(f"input_map must have {n} rows (one per coordinate); got shape {input_map.shape}")

    if lagrangian is None:
        if mass_matrix.shape != (n, n):
            raise ValueError(f"mass_matrix must be {n} x {n}; got {mass_matrix.shape}")
        lagrangian = 0.5 * ca.mtimes([dq.T, mass_matrix, dq])
    M, grad_dq = ca.hessian(lagrangian, dq)
    coriolis = ca.mtimes(ca.jacobian(grad_dq, q), dq) - ca.gradient(lagrangian, q)
    if ca.depends_on(M, dq):
        raise ValueError("the Lagrangian must be quadratic in q' (M may depend on q only)")
    other = ca.SX.zeros(n, 1)
    if dissipation is not None:
        other += ca.gradient(dissipation, dq)
    if gravity is not None:
        if gravity.shape != (n, 1):
            raise ValueError(f"gravity must be a column of length {n}; got {gravity.shape}")
        other += gravity

    if constraints is not None and constraints.shape[1] != n:
        raise ValueError(f"constraints (A) must have {n} columns; got shape {constraints.shape}")
    if kinematics is not None and kinematics.shape[0] != n:
        raise ValueError(f"kinematics (S) must have {n} rows; got shape {kinematics.shape}")
    if kinematics is None:
        A = constraints
        S = null_space_from_constraints(A, q, velocity_indices)
    elif constraints is None:
        S = kinematics
        A = _left_null_space_rows(S, q)
    else:
        S, A = kinematics, constraints
        _check_annihilates(A, S, q)
    nv = S.shape[1]
    nu = input_map.shape[1]

    v = ca.SX.sym("v", nv)
    u = ca.SX.sym("u", nu)
    vdot = ca.SX.sym("vdot", nv)
    x = ca.vertcat(q, v)
    dq_of_v = ca.mtimes(S, v)  # eq. 2.50

    def at_v(expr: ca.SX) -> ca.SX:
        return ca.substitute(expr, dq, dq_of_v)

    Sdot_v = ca.mtimes(ca.jacobian(dq_of_v, q), dq_of_v)  # S' v with q' = S v
    M_red = ca.simplify(ca.mtimes([S.T, M, S]))  # eq. 2.54
    V_red = ca.mtimes([S.T, M, Sdot_v]) + ca.mtimes(S.T, at_v(coriolis + other))
    E_red = ca.mtimes(S.T, input_map)

    ignorable: tuple[int, ...] = ()
    if drop_ignorable:
        (M_red, V_red, E_red), ignorable = _drop_ignorable_coordinates([M_red, V_red, E_red], q, v)
    vdot_fwd = ca.solve(M_red, ca.mtimes(E_red, u) - V_red)  # eq. 2.55
    xdot = ca.vertcat(dq_of_v, vdot_fwd)  # eq. 2.57
    xlab = tuple(state_labels) or tuple(f"q{i}" for i in range(n)) + tuple(f"v{i}" for i in range(nv))
    ulab = tuple(input_labels) or tuple(f"u{i}" for i in range(nu))

    inverse = None
    if nu == nv:
        u_inv = ca.solve(E_red, ca.mtimes(M_red, vdot) + V_red)  # eq. 2.56
        inverse = ca.Function("inverse", [x, vdot], [u_inv], ["x", "vdot"], ["u"])

    return ReducedModel(
        name=name,
        nq=n,
        nv=nv,
        nu=nu,
        forward=ca.Function("forward", [x, u], [xdot], ["x", "u"], ["xdot"]),
        inverse=inverse,
        linearised=ca.Function(
            "linearised", [x, vdot], [ca.vertcat(dq_of_v, vdot)], ["x", "uz"], ["xdot"]
        ),  # eq. 2.58
        reduced_mass=ca.Function("reduced_mass", [q], [M_red], ["q"], ["M_red"]),
        reduced_bias=ca.Function("reduced_bias", [x], [V_red], ["x"], ["V_red"]),
        reduced_input=ca.Function("reduced_input", [q], [E_red], ["q"], ["E_red"]),
        kinematics=ca.Function("kinematics", [q], [S], ["q"], ["S"]),
        constraints=ca.Function("constraints", [q], [A], ["q"], ["A"]),
        state_labels=xlab,
        input_labels=ulab,
        ignorable_coordinates=ignorable,
    )


def _left_null_space_rows(S: ca.SX, q: ca.SX) -> ca.SX:
    """Constraint matrix A(q) with A S = 0 from S(q) (the dual of the above).

    Picks n - m rows of S that form an invertible block S_ind at a random
    configuration; with S_dep the other rows, A = [ -S_dep S_ind^-1 , I ]
    (columns permuted back into place).
    """
    from itertools import combinations

    n, k = S.shape
    s_num = ca.Function("S", [q], [S])
    q_test = np.random.default_rng(1).uniform(-1.0, 1.0, q.shape[0])
    s_val = np.asarray(s_num(q_test))
    for ind in combinations(range(n), k):
        if np.linalg.cond(s_val[list(ind), :]) < 1e8:
            break
    else:
        raise ValueError("kinematics (S) does not have full column rank")
    ind = list(ind)
    dep = [i for i in range(n) if i not in ind]
    coeff = ca.mtimes(S[dep, :], ca.inv(S[ind, :]))  # q'_dep = coeff q'_ind
    A = ca.SX.zeros(n - k, n)
    for j, i in enumerate(ind):
        A[:, i] = -coeff[:, j]
    for j, i in enumerate(dep):
        A[j, i] = 1
    return ca.simplify(A)


def _check_annihilates(A: ca.SX, S: ca.SX, q: ca.SX) -> None:
    """Raise unless A(q) S(q) = 0 at a few random configurations."""
    f = ca.Function("AS", [q], [ca.mtimes(A, S)])
    rng = np.random.default_rng(2)
    for _ in range(5):
        residual = np.abs(np.asarray(f(rng.uniform(-3.0, 3.0, q.shape[0])))).max()
        if residual > 1e-9:
            raise ValueError(f"constraints (A) and kinematics (S) do not satisfy A S = 0 (residual {residual:.3g})")


def _drop_ignorable_coordinates(exprs: list[ca.SX], q: ca.SX, v: ca.SX) -> tuple[list[ca.SX], tuple[int, ...]]:
    """Remove coordinates on which the reduced dynamics do not depend.

    For a symmetric system (the robot's position and heading on a flat floor)
    M~, V~ and E~ depend on q only through terms such as cos^2 + sin^2 that
    CasADi cannot simplify. A coordinate whose perturbation changes none of
    them (checked numerically at random points, to 1e-12 relative) is set to
    zero in them, which folds those terms into constants and makes the
    model, and every derivative of it, cheaper to evaluate. The simplified
    expressions are then compared with the originals at fresh random points;
    if they differ, the originals are kept.
    """
    f = ca.Function("reduced", [q, v], exprs)
    rng = np.random.default_rng(3)

    def points(n):
        return [(rng.uniform(-3, 3, q.shape[0]), rng.uniform(-3, 3, v.shape[0])) for _ in range(n)]

    def close(a, b):
        return np.abs(a - b).max() <= 1e-12 * (1 + np.abs(a).max())

    sample = points(8)
    base = [[np.asarray(o) for o in f(qq, vv)] for qq, vv in sample]
    ignorable = []
    for i in range(q.shape[0]):
        same = True
        for (qq, vv), ref in zip(sample, base):
            q2 = qq.copy()
            q2[i] += rng.uniform(0.5, 2.5)
            same = same and all(close(a, np.asarray(b)) for a, b in zip(ref, f(q2, vv)))
        if same:
            ignorable.append(i)
    if not ignorable:
        return exprs, ()
    zero = ca.SX.zeros(len(ignorable))
    reduced = [ca.substitute(e, q[ignorable], zero) for e in exprs]
    g = ca.Function("reduced_simplified", [q, v], reduced)
    for qq, vv in points(8):
        if not all(close(np.asarray(a), np.asarray(b)) for a, b in zip(f(qq, vv), g(qq, vv))):
            return exprs, ()
    return reduced, tuple(ignorable)
