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

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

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
        Coordinates q_i found to enter none of M~, V~, E~ (and folded out of
        all three, see ``drop_ignorable`` of :func:`reduce_lagrangian`; a
        coordinate that enters only some of them is folded out of the others
        but not listed here).

    Built with open physical parameters (``parameters=`` of :func:`reduce_lagrangian`),
    every Function takes them as its last input ``p``.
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


#: Largest condition number (see :func:`constraint_block_condition`) accepted for the automatic
#: choice of pseudo-velocities at every sample configuration.
CONDITION_LIMIT = 1e8


def constraint_block_condition(a_val: np.ndarray, dependent: Sequence[int]) -> float:
    """How badly ``A q' = 0`` determines the dependent velocities at one configuration.

    With the rows of A scaled to unit length, ``||A||_2 / sigma_min(A[:, dependent])``
    (inf if the block is singular or A has a zero row). It is at least the
    block's own condition number and, unlike that, also bounds the size of the
    resulting kinematic entries S_dep = -A_dep^-1 A_ind (so a 1 x 1 block
    cos(phi) near phi = pi/2 counts as ill-conditioned).
    """
    norms = np.linalg.norm(a_val, axis=1)
    if not np.all(np.isfinite(a_val)) or np.any(norms == 0):
        return float("inf")
    rows = a_val / norms[:, None]
    smin = np.linalg.svd(rows[:, list(dependent)], compute_uv=False).min()
    return float(np.linalg.norm(rows, 2) / smin) if smin > 0 else float("inf")


def sample_configurations(n: int, seed: int = 0) -> list[np.ndarray]:
    """16 configurations spread over [-pi, pi]^n, the special angles included.

    Four with every coordinate at 0, pi/2, pi, -pi/2; four Latin-square
    mixtures of those angles (q_i = angle[(i + k) mod 4]); eight uniform at
    random (seeded).
    """
    angles = (0.0, 0.5 * np.pi, np.pi, -0.5 * np.pi)
    points = [np.full(n, a) for a in angles]
    points += [np.array([angles[(i + k) % 4] for i in range(n)]) for k in range(4)]
    rng = np.random.default_rng(seed)
    points += [rng.uniform(-np.pi, np.pi, n) for _ in range(8)]
    return points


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
        n - m indices of the independent velocities. By default the choice
        whose dependent block of A is best conditioned in the worst case over
        :func:`sample_configurations` (condition number as in
        :func:`constraint_block_condition`, configurations where A is not
        finite skipped) is taken, provided that worst case is below
        :data:`CONDITION_LIMIT`.

    Raises
    ------
    ValueError
        If ``velocity_indices`` is not n - m distinct indices, or (automatic
        choice) if every choice is ill-conditioned somewhere: then no single
        set of coordinate velocities can serve as pseudo-velocities
        everywhere (a car's, a skate's), and S must be given
        (``kinematics=`` of :func:`reduce_lagrangian`) or the choice made
        explicitly (``velocity_indices=``).
    """
    m, n = A.shape
    if velocity_indices is None:
        velocity_indices = _automatic_velocity_indices(A, q)
    velocity_indices = list(velocity_indices)
    if (len(velocity_indices) != n - m or len(set(velocity_indices)) != n - m
            or not all(isinstance(i, (int, np.integer)) and 0 <= i < n for i in velocity_indices)):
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


def _automatic_velocity_indices(A: ca.SX, q: ca.SX) -> tuple[int, ...]:
    """The velocity indices whose dependent block of A is best conditioned at all sample points."""
    from itertools import combinations

    m, n = A.shape
    if m == 0:
        return tuple(range(n))
    a_num = ca.Function("A", [q], [A])
    values = [(qq, np.asarray(a_num(qq))) for qq in sample_configurations(q.shape[0])]
    values = [(qq, a) for qq, a in values if np.all(np.isfinite(a))]
    if not values:
        raise ValueError("A(q) is not finite at any sample configuration; give velocity_indices= or kinematics=")
    best: tuple[float, tuple[int, ...], np.ndarray] | None = None  # (worst condition, candidate, its worst q)
    for cand in combinations(range(n), n - m):
        dep = [i for i in range(n) if i not in cand]
        worst, where = max(((constraint_block_condition(a, dep), qq) for qq, a in values), key=lambda p: p[0])
        if best is None or worst < best[0]:
            best = (worst, cand, where)
    assert best is not None  # combinations(range(n), n - m) yields at least one candidate
    worst, cand, where = best
    if worst < CONDITION_LIMIT:
        return cand
    names = [str(q[i]) for i in range(n)]
    dep_names = [names[i] for i in range(n) if i not in cand]
    raise ValueError(
        f"the automatic choice of pseudo-velocities is ill-conditioned: for every choice of {n - m} of the "
        f"velocities of ({', '.join(names)}), solving A(q) q' = 0 for the others is (nearly) singular at some "
        f"configuration; the best choice, ({', '.join(names[i] for i in cand)}) solving for ({', '.join(dep_names)}), "
        f"reaches condition number {worst:.3g} at q = {np.array2string(where, precision=3)} "
        f"(limit {CONDITION_LIMIT:.0e}). Give the kinematics explicitly (kinematics=S) or choose "
        "velocity_indices= (valid where its block of A is invertible); if A's rows are dependent, no choice works."
    )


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
    parameters: ca.SX | None = None,
    parameter_values: Sequence[float] | None = None,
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
        With ``constraints`` alone: which q' are the pseudo-velocities (see
        :func:`null_space_from_constraints`; by default chosen automatically,
        and a ValueError if no choice is well-conditioned everywhere).
    name, state_labels, input_labels
        Labels carried by the model.
    drop_ignorable : bool
        For each of M~, E~ and the velocity and position parts of V~, detect
        the coordinates it does not depend on (numerically, at random points)
        and set them to zero in that expression only, which folds terms like
        cos^2 + sin^2 into constants (several times cheaper to evaluate for
        the differential drive, and on an incline too, where gravity makes V~
        depend on the heading). Each simplified expression is
        checked against its original at other random points (the original is
        kept if they differ); the coordinates folded out of all of M~, V~, E~
        are reported in ``ignorable_coordinates``.
    parameters : casadi.SX, optional
        A column of symbols the expressions may contain besides q and q' (physical
        parameters left open, for a plant whose parameters change from run to run):
        every Function of the model then takes them as its last input (``forward``
        ``(x, u, p) -> xdot``, ...), and the numeric steps (A S = 0, the folding of
        ignorable coordinates, the choice of pseudo-velocities) are made at
        ``parameter_values``.
    parameter_values : sequence of float, optional
        Values of ``parameters`` (one each, finite) for those numeric steps; given
        with ``parameters`` only.

    Returns
    -------
    ReducedModel
    """
    n = q.shape[0]
    at_values = _parameter_substitution(parameters, parameter_values)
    if q.shape != (n, 1) or dq.shape != (n, 1):
        raise ValueError(f"q and dq must be column symbols of equal length; got {q.shape} and {dq.shape}")
    if (lagrangian is None) == (mass_matrix is None):
        raise ValueError("give exactly one of lagrangian= and mass_matrix=")
    if kinematics is None and constraints is None:
        raise ValueError("give kinematics= (S), constraints= (A), or both")
    if kinematics is not None and velocity_indices is not None:
        raise ValueError(f"velocity_indices={velocity_indices!r} is only used with constraints= alone; "
                         "with kinematics= the pseudo-velocities are those of S")
    if input_map.shape[0] != n:
        raise ValueError(f"input_map must have {n} rows (one per coordinate); got shape {input_map.shape}")

    if lagrangian is None:
        assert mass_matrix is not None  # exactly one of the two is given (checked above)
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
        assert constraints is not None  # at least one of the two is given (checked above)
        A = constraints
        if velocity_indices is None and parameters is not None:
            velocity_indices = _automatic_velocity_indices(at_values(A), q)
        S = null_space_from_constraints(A, q, velocity_indices)
    elif constraints is None:
        S = kinematics
        A = _left_null_space_rows(S, q, at_values)
    else:
        S, A = kinematics, constraints
        _check_annihilates(at_values(A), at_values(S), q)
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
        M_red, V_red, E_red, ignorable = _fold_ignorable_coordinates(M_red, V_red, E_red, q, v, at_values)
    vdot_fwd = ca.solve(M_red, ca.mtimes(E_red, u) - V_red)  # eq. 2.55
    xdot = ca.vertcat(dq_of_v, vdot_fwd)  # eq. 2.57
    xlab = tuple(state_labels) or tuple(f"q{i}" for i in range(n)) + tuple(f"v{i}" for i in range(nv))
    ulab = tuple(input_labels) or tuple(f"u{i}" for i in range(nu))

    extra, extra_names = ([], []) if parameters is None else ([parameters], ["p"])

    def function(fname: str, inputs: list, outputs: list, in_names: list, out_names: list) -> ca.Function:
        return ca.Function(fname, inputs + extra, outputs, in_names + extra_names, out_names)

    inverse = None
    if nu == nv:
        u_inv = ca.solve(E_red, ca.mtimes(M_red, vdot) + V_red)  # eq. 2.56
        inverse = function("inverse", [x, vdot], [u_inv], ["x", "vdot"], ["u"])

    return ReducedModel(
        name=name,
        nq=n,
        nv=nv,
        nu=nu,
        forward=function("forward", [x, u], [xdot], ["x", "u"], ["xdot"]),
        inverse=inverse,
        linearised=function(
            "linearised", [x, vdot], [ca.vertcat(dq_of_v, vdot)], ["x", "uz"], ["xdot"]
        ),  # eq. 2.58
        reduced_mass=function("reduced_mass", [q], [M_red], ["q"], ["M_red"]),
        reduced_bias=function("reduced_bias", [x], [V_red], ["x"], ["V_red"]),
        reduced_input=function("reduced_input", [q], [E_red], ["q"], ["E_red"]),
        kinematics=function("kinematics", [q], [S], ["q"], ["S"]),
        constraints=function("constraints", [q], [A], ["q"], ["A"]),
        state_labels=xlab,
        input_labels=ulab,
        ignorable_coordinates=ignorable,
    )


def _parameter_substitution(parameters: ca.SX | None,
                            values: Sequence[float] | None) -> Callable[[ca.SX], ca.SX]:
    """``expr -> expr`` with ``parameters`` replaced by ``values`` (the identity without parameters), checked."""
    if parameters is None:
        if values is not None:
            raise ValueError("parameter_values= goes with parameters= (the symbols they are the values of)")
        return lambda expr: expr
    if not isinstance(parameters, ca.SX) or parameters.shape[1] != 1 or not parameters.is_valid_input():
        raise ValueError(f"parameters must be a column of CasADi SX symbols; got {parameters!r}")
    arr = np.array([] if values is None else values, dtype=float).ravel()
    if arr.shape != (parameters.shape[0],) or not np.all(np.isfinite(arr)):
        raise ValueError(f"parameter_values must be {parameters.shape[0]} finite numbers (one per parameter); "
                         f"got {values!r}")
    return lambda expr: ca.substitute(expr, parameters, ca.DM(arr))


def _left_null_space_rows(S: ca.SX, q: ca.SX,
                          at_values: Callable[[ca.SX], ca.SX] = lambda expr: expr) -> ca.SX:
    """Constraint matrix A(q) with A S = 0 from S(q) (the dual of the above).

    Picks n - m rows of S that form an invertible block S_ind at a random
    configuration; with S_dep the other rows, A = [ -S_dep S_ind^-1 , I ]
    (columns permuted back into place).
    """
    from itertools import combinations

    n, k = S.shape
    s_num = ca.Function("S", [q], [at_values(S)])
    q_test = np.random.default_rng(1).uniform(-1.0, 1.0, q.shape[0])
    s_val = np.asarray(s_num(q_test))
    for ind in combinations(range(n), k):
        if np.linalg.cond(s_val[list(ind), :]) < 1e8:
            break
    else:
        raise ValueError("kinematics (S) does not have full column rank")
    independent = list(ind)
    dep = [i for i in range(n) if i not in independent]
    coeff = ca.mtimes(S[dep, :], ca.inv(S[independent, :]))  # q'_dep = coeff q'_ind
    A = ca.SX.zeros(n - k, n)
    for j, i in enumerate(independent):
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


def _fold_ignorable_coordinates(
    M_red: ca.SX, V_red: ca.SX, E_red: ca.SX, q: ca.SX, v: ca.SX,
    at_values: Callable[[ca.SX], ca.SX] = lambda expr: expr,
) -> tuple[ca.SX, ca.SX, ca.SX, tuple[int, ...]]:
    """M~, V~, E~ with the coordinates each does not depend on folded out, and those ignorable in all three.

    V~ is also split into its velocity part V~(q, v) - V~(q, 0) (Coriolis,
    centrifugal, damping) and its position part V~(q, 0) (gravity, potential
    forces): on an incline the heading enters the second only, so it can
    still be folded out of the first. The split is used when it folds out
    more coordinates than V~ taken whole. ``at_values``: the expressions at
    the parameters' values, where they are evaluated (the folding is symbolic).
    """
    V_pos = ca.substitute(V_red, v, ca.SX.zeros(v.shape[0]))
    V_vel = V_red - V_pos
    (M_red, V_whole, E_red, V_vel, V_pos), folded = _drop_ignorable_coordinates(
        [M_red, V_red, E_red, V_vel, V_pos], q, v, at_values)
    V_red = V_vel + V_pos if set(folded[3]) > set(folded[1]) else V_whole
    ignorable = tuple(i for i in range(q.shape[0]) if all(i in f for f in folded[:3]))
    return M_red, V_red, E_red, ignorable


def _drop_ignorable_coordinates(
    exprs: list[ca.SX], q: ca.SX, v: ca.SX, at_values: Callable[[ca.SX], ca.SX] = lambda expr: expr,
) -> tuple[list[ca.SX], list[tuple[int, ...]]]:
    """Fold out of each expression the coordinates it does not depend on.

    For a symmetric system (the robot's position and heading on a flat floor)
    M~, V~ and E~ depend on q only through terms such as cos^2 + sin^2 that
    CasADi cannot simplify. Each expression is treated on its own: a
    coordinate whose perturbation does not change it (checked numerically
    at random points, to 1e-12 relative) is set to zero in that expression
    only, which folds those terms into constants and makes the model, and
    every derivative of it, cheaper to evaluate; a heading that enters
    only through gravity (a robot on an incline) is still folded out of M~
    and E~. Each simplified expression is then compared with its original at
    fresh random points and the original is kept if they differ.

    Returns
    -------
    exprs : list of casadi.SX
        The (simplified) expressions, in order.
    folded : list of tuple of int
        Per expression, the coordinates folded out of it.
    """
    rng = np.random.default_rng(3)
    nq = q.shape[0]

    def points(count):
        return [(rng.uniform(-3, 3, nq), rng.uniform(-3, 3, v.shape[0])) for _ in range(count)]

    def close(a, b):
        a, b = np.asarray(a), np.asarray(b)
        return np.abs(a - b).max() <= 1e-12 * (1 + np.abs(a).max())

    sample = points(8)
    out: list[ca.SX] = []
    folded: list[tuple[int, ...]] = []
    for expr in exprs:
        f = ca.Function("expr", [q, v], [at_values(expr)])
        base = [f(qq, vv) for qq, vv in sample]
        ignorable = []
        for i in range(nq):
            if not ca.depends_on(expr, q[i]):
                ignorable.append(i)
                continue
            same = True
            for (qq, vv), ref in zip(sample, base):
                q2 = qq.copy()
                q2[i] += rng.uniform(0.5, 2.5)
                same = same and close(ref, f(q2, vv))
            if same:
                ignorable.append(i)
        simplified = ca.substitute(expr, q[ignorable], ca.SX.zeros(len(ignorable))) if ignorable else expr
        g = ca.Function("expr_simplified", [q, v], [at_values(simplified)])
        if all(close(f(qq, vv), g(qq, vv)) for qq, vv in points(8)):
            out.append(simplified)
            folded.append(tuple(ignorable))
        else:
            out.append(expr)
            folded.append(())
    return out, folded
