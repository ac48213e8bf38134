"""Time-optimal timing of a geometric path under a robot's torque limits.

A :class:`models.Path` p(s) gets a time law s(t); the result is a
:class:`models.Reference` (a :class:`PathReference`), so every controller,
feedforward and scenario uses it unchanged.

**The convex problem** (Verscheure et al. 2009). Along the path, with
a = s'' and b = s'^2, the robot's inverse-dynamics torques are
tau(s) = A(s) a + B(s) b + C(s) sqrt(b) + D(s): the output point's
derivatives are p' = P' s', p'' = P'' b + P' a, ..., so the flatness map and
the inverse model give torques linear in (a, b) for the differential drive
(tau_r + tau_l = r m (a - d k^2 b), ...), and the car's viscous steering
damping adds the C sqrt(b) term. The coefficients are not written by hand:
they come from the robot's own flatness map and inverse model along the
path (:func:`torque_coefficients`, evaluated at four (s', s'') pairs and
checked on a fifth). On a grid s_0 < ... < s_N with b_{i+1} - b_i =
2 a_i ds, the duration is sum 2 ds / (sqrt(b_i) + sqrt(b_{i+1})), convex in
b, and the torque bounds at the interval midpoints are linear in (a_i, b_i)
(convex when C = 0; the damping term makes one side of the car's steering
bound non-convex, and IPOPT then returns a local optimum). Wheel-speed,
speed and speed-proportional state limits are bounds on b. An open path
starts and ends at rest (b_0 = b_N = 0); a closed one is periodic
(b_N = b_0), so the reference repeats lap after lap.

**Smoothing.** The optimum is bang-bang: a = s'' jumps. The flatness map
needs a smooth s(t) (C^3 for the differential drive, C^4 for the car), so
the optimal s*(t) (piecewise quadratic in t) is convolved with a kernel
K(u) = (315 / 256)(1 - (2u / tau)^2)^4 (2 / tau) of width tau =
``smoothing_time``; s = s* * K is C^6, its acceleration a local average of
the optimal one, and its speed never above the optimum's largest. The
convolution is exact (closed-form integrals of K), then fitted by a
degree-7 B-spline in t. Averaging can overshoot a limit where the
constraints change along the path, so the reference's inverse-dynamics
torques (and wheel speeds and speed) are checked at every
``check_step`` (1 ms) and, where a limit is exceeded, that limit is scaled
down and the problem solved again. The cost of smoothing is the duration
of the result minus that of the raw optimum (:class:`TimingReport`): for a
rest-to-rest path at least tau (the convolution spreads the start and the
stop over tau / 2 each).

**At rest.** The flatness maps divide by the speed, so at rest the heading
and the torques are undefined, and near rest they lose precision in
floating point (for the car starting on a curve the steering torque's
rounding error grows as the speed falls: 8 % of its default limit at
1e-5 m/s, 1e-4 of it at 1e-4 m/s, the default ``rest_speed``). A
:class:`PathReference` therefore feeds the flatness map the path's
derivatives with the speed s' floored: s' itself from 2 ``rest_speed`` up,
``rest_speed`` at rest, a C^3 blend between. At rest it reports the speed
``rest_speed`` along the path's tangent, turn rate ``rest_speed`` k and the
torques of that creep, while its position stays put; where s' < 2
``rest_speed`` (a few tens of milliseconds at each end of an open path) its
``derivatives`` are not the exact time derivatives of ``position``. A plant
started open-loop from the reference state at t = 0 therefore drifts
ahead at ``rest_speed`` (start it at rest instead); a controller sees a
speed error of ``rest_speed``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from numpy.polynomial import Polynomial
from numpy.typing import ArrayLike

from .path import Path
from .path_dynamics import (
    DEFAULT_GRID_STEP,
    check_drivable,
    floored_speed,
    path_jet,
    speed_proportional_states,
    time_jet,
    torque_coefficients,
)
from .reference import Reference, tangent_kinematics
from .robot import Robot, check_controlled, torque_limits
from .splines import fit_spline, spline_function
from .validation import check_positive

#: Time step in s of the check of the returned reference's torques and speeds.
CHECK_STEP = 1e-3
#: Default width in s of the smoothing kernel.
DEFAULT_SMOOTHING_TIME = 0.1
#: Default speed in m/s fed to the flatness map at rest (see the module docstring).
DEFAULT_REST_SPEED = 1e-4

# Smoothing kernel kappa(z) = (315/256)(1 - z^2)^4 on [-1, 1] and its antiderivatives from -1.
_KAPPA = (315 / 256) * Polynomial([1, 0, -1]) ** 4
_KAPPA1 = _KAPPA.integ(lbnd=-1)
_KAPPA2 = _KAPPA1.integ(lbnd=-1)
_KAPPA3 = _KAPPA2.integ(lbnd=-1)
# The time law's spline: knot intervals per kernel width, and coefficients held at each end of an
# open path's law (its derivatives to the 4th vanish there: the law joins the rest C^4, which the
# car's flatness map needs; holding more makes the fit ring near the ends).
_KNOTS_PER_KERNEL = 16
_HELD = 5
# sqrt(b + eps^2) stands for sqrt(b) in the damping term (finite derivatives at rest), m/s.
_SQRT_EPS = 1e-4
_MAX_PASSES = 8


@dataclass(frozen=True)
class SpeedProfile:
    """The raw time-optimal solution on the grid (before smoothing).

    Attributes
    ----------
    s : ndarray (N + 1,)
        Grid in m.
    b : ndarray (N + 1,)
        s'^2 at the grid points ((m/s)^2).
    a : ndarray (N,)
        s'' on each interval (m/s^2), constant there.
    t : ndarray (N + 1,)
        Time at the grid points (t[0] = 0).
    duration : float
        t[-1]: the least time (a lap's for a closed path).
    closed : bool
    solve_seconds : float
        Wall time of the solver.
    status : str
        The solver's return status.
    """

    s: np.ndarray
    b: np.ndarray
    a: np.ndarray
    t: np.ndarray
    duration: float
    closed: bool
    solve_seconds: float
    status: str


@dataclass(frozen=True)
class TimingReport:
    """What :func:`time_optimal` found and what its smoothing cost.

    Attributes
    ----------
    optimal_duration : float
        Least time in s (a lap's for a closed path) of the raw optimum under
        the requested limits (margin included).
    duration : float
        Duration in s of the returned reference (rest to rest, or its lap).
    smoothing_cost : float
        duration - optimal_duration, in s.
    torque_scale : ndarray (nu,)
        Factors on the torque limits of the last solve (1: the requested limits).
    speed_scale : float
        Factor on the speed and wheel-speed limits of the last solve.
    passes : int
        Solves needed until the smoothed reference kept every limit.
    peak_torque_ratio : ndarray (nu,)
        Largest |torque| / limit (margin included) over the reference
        sampled every ``check_step`` (<= 1).
    peak_wheel_speed_ratio : float or None
        The same for the wheel speeds (None without a wheel-speed limit).
    peak_speed : float
        Largest speed of the output point over those samples, m/s.
    check_step : float
        Sampling step of that check in s.
    solve_seconds : float
        Total solver wall time over the passes.
    profile : SpeedProfile
        The raw optimum of the last solve.
    """

    optimal_duration: float
    duration: float
    smoothing_cost: float
    torque_scale: np.ndarray
    speed_scale: float
    passes: int
    peak_torque_ratio: np.ndarray
    peak_wheel_speed_ratio: float | None
    peak_speed: float
    check_step: float
    solve_seconds: float
    profile: SpeedProfile


@dataclass(frozen=True, kw_only=True)
class PathReference(Reference):
    """A :class:`models.Reference` that drives a :class:`models.Path` with a time law s(t).

    ``position(t) = path.position(s(t))``; :meth:`derivatives` gives the
    path's derivatives by the chain rule with s' floored (``rest_speed`` at
    rest; see the module docstring), so that the flatness map stays finite at rest.

    Its attributes, besides those of :class:`Reference`, follow.

    Attributes
    ----------
    path : Path
    time_law : casadi.Function
        ``t -> s(t)``.
    rest_speed : float
        Speed in m/s the flatness map sees at rest.
    report : TimingReport or None
        How the time law was found (None for a re-timed copy).
    """

    path: Path
    time_law: ca.Function
    rest_speed: float = DEFAULT_REST_SPEED
    report: TimingReport | None = field(default=None, compare=False)

    def derivatives(self, order: int) -> ca.Function:
        """``t -> D = [p, p', ..., p^(order)]`` (2 x (order + 1)) by the chain rule, s' floored (floored_speed)."""
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 0:
            raise ValueError(f"order must be a non-negative integer; got {order!r}")
        t = ca.SX.sym("t")
        jet = time_jet(self.time_law, t, int(order))
        if order >= 1:
            jet[1] = floored_speed(jet[1], self.rest_speed)
        D = path_jet(self.path, int(order))(ca.vertcat(*jet))
        return ca.Function(f"{self.name}_derivatives_{order}", [t], [D], ["t"], ["D"])

    def time_scaled(self, factor: float) -> PathReference:
        """The same path traversed ``factor`` times faster: s_new(t) = s(factor t)."""
        if isinstance(factor, bool) or not isinstance(factor, (int, float, np.floating, np.integer)) \
                or not math.isfinite(factor) or factor <= 0:
            raise ValueError(f"factor must be a positive finite number; got {factor!r}")
        t = ca.SX.sym("t")
        law = ca.Function("time_law", [t], [self.time_law(float(factor) * t)], ["t"], ["s"])
        return path_reference(self.path, law, name=f"{self.name}_x{factor:g}", rest_speed=self.rest_speed,
                              period=None if self.period is None else self.period / float(factor))


def path_reference(path: Path, time_law: ca.Function, name: str | None = None, period: float | None = None,
                   rest_speed: float = DEFAULT_REST_SPEED, report: TimingReport | None = None) -> PathReference:
    """The :class:`PathReference` of ``path`` driven by ``time_law`` (``t -> s(t)``)."""
    if not isinstance(path, Path):
        raise TypeError(f"path must be a models.Path; got {type(path).__name__}")
    rest_speed = check_positive("rest_speed", rest_speed)
    t = ca.SX.sym("t")
    jet = time_jet(time_law, t, 3)
    jet[1] = floored_speed(jet[1], rest_speed)
    D = path_jet(path, 3)(ca.vertcat(*jet))
    flat = ca.vertcat(D[:, 0], tangent_kinematics(D[:, 1], D[:, 2], D[:, 3]))
    return PathReference(
        name=name or path.name,
        position=ca.Function("position", [t], [path.position(jet[0])], ["t"], ["p"]),
        flat=ca.Function("flat", [t], [flat], ["t"], ["flat"]),
        period=period,
        path=path,
        time_law=time_law,
        rest_speed=rest_speed,
        report=report,
    )


# ---------------------------------------------------------------------------------------------------------------
# The robot along the path


# ---------------------------------------------------------------------------------------------------------------
# The convex problem


@dataclass(frozen=True)
class _Limits:
    torque: np.ndarray  # (nu,), inf for none
    wheel_speed: float  # inf for none
    speed: float  # inf for none


def _grid(path: Path, step: float) -> np.ndarray:
    return np.linspace(0.0, path.length, max(int(math.ceil(path.length / step)), 4) + 1)


def _speed_bounds(path: Path, robot: Robot, s: np.ndarray, limits: _Limits) -> np.ndarray:
    """Upper bounds on s' at arc lengths ``s`` from the speed, wheel-speed and speed-proportional state limits."""
    bound = np.full(s.size, limits.speed)
    one, two = speed_proportional_states(path, robot, s)
    proportional = np.isclose(two, 2 * one, rtol=1e-9, atol=1e-12) & ~np.isclose(one, 0.0, atol=1e-12)
    lower = np.full(robot.nx, -np.inf) if robot.state_lower is None else robot.state_lower
    upper = np.full(robot.nx, np.inf) if robot.state_upper is None else robot.state_upper
    with np.errstate(divide="ignore", invalid="ignore"):
        per_unit = np.where(one > 0, upper / one, np.where(one < 0, lower / one, np.inf))
    per_unit = np.where(proportional, per_unit, np.inf)
    if np.any(per_unit <= 0):
        raise ValueError(f"robot {robot.name!r}: a state limit excludes every forward speed on path {path.name!r}")
    bound = np.minimum(bound, np.min(per_unit, axis=1))
    if math.isfinite(limits.wheel_speed):
        wheel = robot.wheel_speeds
        if wheel is None:
            raise ValueError(f"wheel_speed_limit is given but robot {robot.name!r} declares no wheel_speeds")
        w = np.abs(np.asarray(wheel.map(s.size)(one.T))).max(axis=0)
        with np.errstate(divide="ignore"):
            bound = np.minimum(bound, limits.wheel_speed / w)
    return bound


class _Problem:
    """The discretised problem (Verscheure et al. 2009), built once; solved for scaled limits by IPOPT."""

    def __init__(self, path: Path, robot: Robot, limits: _Limits, step: float) -> None:
        s = _grid(path, step)
        N = s.size - 1
        ds = float(s[1] - s[0])
        mid = 0.5 * (s[:-1] + s[1:])
        coefficients = torque_coefficients(path, robot, mid)
        self.bounded = np.flatnonzero(np.isfinite(limits.torque))
        speed = _speed_bounds(path, robot, s, limits)
        mid_speed = _speed_bounds(path, robot, mid, limits)
        speed[:-1] = np.minimum(speed[:-1], mid_speed)
        speed[1:] = np.minimum(speed[1:], mid_speed)
        if self.bounded.size == 0 and not np.all(np.isfinite(speed)):
            raise ValueError("nothing bounds the speed: give a finite torque_limit, speed_limit or wheel_speed_limit")
        self.path, self.s, self.ds, self.N, self.closed = path, s, ds, N, path.closed
        self.speed = speed
        n_var = N if self.closed else N - 1
        x = ca.SX.sym("b", n_var)
        b = ca.vertcat(x, x[0]) if self.closed else ca.vertcat(0, x, 0)
        a = (b[1:] - b[:-1]) / (2 * ds)
        bm = 0.5 * (b[1:] + b[:-1])
        root = ca.sqrt(bm + _SQRT_EPS**2)
        rows = []
        for j in self.bounded:  # each torque over its (unscaled) limit: bounds +-scale_j
            tau = (ca.DM(coefficients.A[:, j]) * a + ca.DM(coefficients.B[:, j]) * bm
                   + ca.DM(coefficients.C[:, j]) * root + ca.DM(coefficients.D[:, j]))
            rows.append(tau / float(limits.torque[j]))
        g = ca.vertcat(*rows) if rows else ca.SX(0, 1)
        objective = ca.sum1(2 * ds / (ca.sqrt(b[:-1]) + ca.sqrt(b[1:])))
        self.solver = ca.nlpsol("time_optimal", "ipopt", {"x": x, "f": objective, "g": g},
                                {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                                 "ipopt.tol": 1e-10, "ipopt.max_iter": 3000})
        self.n_var = n_var

    def solve(self, torque_scale: np.ndarray, speed_scale: float) -> SpeedProfile:
        ub = (speed_scale * self.speed) ** 2
        var_ub = ub[:-1] if self.closed else ub[1:-1]
        var_ub = np.where(np.isfinite(var_ub), var_ub, 1e20)
        bound = np.repeat(torque_scale[self.bounded], self.N)
        guess = np.minimum(np.full(self.n_var, 1e-4), 0.5 * var_ub)
        started = time.perf_counter()
        solution = self.solver(x0=guess, lbx=np.zeros(self.n_var), ubx=var_ub, lbg=-bound, ubg=bound)
        seconds = time.perf_counter() - started
        stats = self.solver.stats()
        if not stats["success"]:
            raise RuntimeError(f"time_optimal: IPOPT failed on path {self.path.name!r} ({stats['return_status']})")
        bx = np.maximum(np.asarray(solution["x"]).ravel(), 0.0)
        b = np.concatenate([bx, bx[:1]]) if self.closed else np.concatenate([[0.0], bx, [0.0]])
        dt = 2 * self.ds / (np.sqrt(b[:-1]) + np.sqrt(b[1:]))
        t = np.concatenate([[0.0], np.cumsum(dt)])
        return SpeedProfile(s=self.s, b=b, a=np.diff(b) / (2 * self.ds), t=t, duration=float(t[-1]),
                            closed=self.closed, solve_seconds=seconds, status=str(stats["return_status"]))


def _limits(robot: Robot, torque_limit: object, wheel_speed_limit: float | None, speed_limit: float | None,
            margin: float) -> _Limits:
    if isinstance(margin, bool) or not isinstance(margin, (int, float, np.floating)) or not 0 <= margin < 1:
        raise ValueError(f"margin must be a number in [0, 1); got {margin!r}")
    if torque_limit is None:
        torque_limit = robot.default_torque_limit if robot.default_torque_limit is not None else math.inf
    torque = torque_limits("torque_limit", torque_limit, robot.nu) * (1 - margin)
    wheel = math.inf if wheel_speed_limit is None else check_positive("wheel_speed_limit", wheel_speed_limit)
    speed = math.inf if speed_limit is None else check_positive("speed_limit", speed_limit)
    return _Limits(torque=np.array(torque), wheel_speed=wheel * (1 - margin), speed=speed * (1 - margin))


def optimal_speed_profile(path: Path, robot: Robot, torque_limit: float | ArrayLike | None = None,
                          wheel_speed_limit: float | None = None, speed_limit: float | None = None,
                          margin: float = 0.0, grid_step: float = DEFAULT_GRID_STEP) -> SpeedProfile:
    """The raw time-optimal s'(s) on a grid (unsmoothed: a = s'' jumps); see :func:`time_optimal`."""
    robot = check_controlled(robot)
    if not isinstance(path, Path):
        raise TypeError(f"path must be a models.Path; got {type(path).__name__}")
    step = check_positive("grid_step", grid_step)
    check_drivable(path, robot, step)
    problem = _Problem(path, robot, _limits(robot, torque_limit, wheel_speed_limit, speed_limit, margin), step)
    return problem.solve(np.ones(robot.nu), 1.0)


# ---------------------------------------------------------------------------------------------------------------
# Smoothing: the optimal s*(t) convolved with the kernel, exactly


def _kernel_integral(x: np.ndarray, width: float, level: int) -> np.ndarray:
    """The level-th antiderivative (from -inf) of the kernel of ``width`` at ``x``: 1 (CDF), 2 or 3."""
    half = width / 2
    z = x / half
    poly = (_KAPPA1, _KAPPA2, _KAPPA3)[level - 1]
    inside = poly(np.clip(z, -1.0, 1.0))
    beyond = np.maximum(z - 1.0, 0.0)
    if level == 1:
        out = np.where(z > 1, 1.0, inside)
    elif level == 2:
        out = np.where(z > 1, _KAPPA2(1.0) + beyond, inside)
    else:
        out = np.where(z > 1, _KAPPA3(1.0) + _KAPPA2(1.0) * beyond + beyond**2 / 2, inside)
    return np.where(z < -1, 0.0, out) * half ** (level - 1)


def smoothed_law(profile: SpeedProfile, width: float, times: np.ndarray, level: int = 0) -> np.ndarray:
    """s* convolved with the kernel of ``width`` at ``times`` (level 0), or its speed (1) or acceleration (2).

    The optimal law is s*(t) = s_i + v_i (t - t_i) + a_i (t - t_i)^2 / 2 on [t_i, t_{i+1}]
    (open: at rest before 0 and after the end; closed: repeated lap after lap), so
    s* = s*(t0) + v*(t0) (t - t0) + sum_i a_i (H(t - t_i) - H(t - t_{i+1})), H(x) = max(x, 0)^2 / 2,
    and the convolution replaces H by its convolution with the kernel (closed form). Intervals
    that ended more than width / 2 before t contribute a_i dt_i (t - t_mid_i) (prefix sums).
    """
    t_nodes, a, v0 = profile.t, profile.a, math.sqrt(profile.b[0])
    s0 = 0.0
    t0 = 0.0
    if profile.closed:  # one lap before and one after (the kernel is narrower than a lap)
        T, L = profile.duration, float(profile.s[-1])
        t_nodes = np.concatenate([t_nodes[:-1] - T, t_nodes[:-1], t_nodes + T])
        a = np.concatenate([a, a, a])
        s0, t0 = -L, -T
    dt = np.diff(t_nodes)
    mid = 0.5 * (t_nodes[:-1] + t_nodes[1:])
    weight = a * dt
    prefix1 = np.concatenate([[0.0], np.cumsum(weight)])
    prefix2 = np.concatenate([[0.0], np.cumsum(weight * mid)])
    half = width / 2
    times = np.asarray(times, dtype=float)
    past = np.searchsorted(t_nodes[1:], times - half, side="right")  # intervals [0, past) ended before t - half
    future = np.searchsorted(t_nodes[:-1], times + half, side="left")  # intervals from `future` start after
    if level == 0:
        out = s0 + v0 * (times - t0) + times * prefix1[past] - prefix2[past]
    elif level == 1:
        out = v0 + prefix1[past]
    else:
        out = np.zeros(times.size)
    span = int((future - past).max()) if times.size else 0
    for k in range(span):
        i = past + k
        ok = i < future
        ii = np.minimum(i, len(a) - 1)
        term = _kernel_integral(times - t_nodes[ii], width, 3 - level) \
            - _kernel_integral(times - t_nodes[ii + 1], width, 3 - level)
        out = out + np.where(ok, a[ii] * term, 0.0)
    return out


def _fit_time_law(profile: SpeedProfile, width: float) -> tuple[ca.Function, float]:
    """The smoothed law as a degree-7 B-spline ``t -> s`` and its duration (rest to rest, or the lap)."""
    L = float(profile.s[-1])
    fractions = np.array([0.0, 0.15, 0.38, 0.62, 0.85])
    if profile.closed:
        T = profile.duration
        n = max(int(math.ceil(T / (width / _KNOTS_PER_KERNEL))), 16)
        breaks = np.linspace(0.0, T, n + 1)
        x = (breaks[:-1, None] + (T / n) * fractions).ravel()
        periodic = smoothed_law(profile, width, x) - L / T * x
        coefficients = fit_spline(breaks, x, periodic.reshape(-1, 1), periodic=True)
        wave = spline_function("time_law_periodic", breaks, coefficients, periodic=True)
        t = ca.SX.sym("t")
        return ca.Function("time_law", [t], [L / T * t + wave(t)], ["t"], ["s"]), T
    T = profile.duration + width
    n = max(int(math.ceil(T / (width / _KNOTS_PER_KERNEL))), 2 * _HELD + 2)
    breaks = np.linspace(0.0, T, n + 1)
    x = np.append((breaks[:-1, None] + (T / n) * fractions).ravel(), T)
    values = smoothed_law(profile, width, x - width / 2)
    n_coef = n + 7
    fixed = {i: np.zeros(1) for i in range(_HELD)} | {n_coef - 1 - i: np.full(1, L) for i in range(_HELD)}
    coefficients = fit_spline(breaks, x, values.reshape(-1, 1), periodic=False, fixed=fixed)
    return spline_function("time_law", breaks, coefficients, periodic=False), T


# ---------------------------------------------------------------------------------------------------------------
# Checking the reference and the driver


def _peaks(robot: Robot, reference: PathReference, duration: float, limits: _Limits, step: float
           ) -> tuple[np.ndarray, float | None, float]:
    """Peak |torque| / limit per input, peak wheel speed / limit and peak speed, sampled every ``step``.

    The torques are those of :func:`models.feedforward_function` ("exact" mode: the robot's
    flatness map on ``reference.derivatives``, its state_from_output and inverse model), in one
    mapped Function of t.
    """
    times = np.arange(0.0, duration + 0.5 * step, step)
    if reference.period is not None:  # one lap and a little beyond: the join
        times = np.append(times, duration + np.arange(1, 51) * step)
    t = ca.SX.sym("t")
    D = reference.derivatives(robot.flat_order)(t)
    x_out, vdot = robot.flat_output(D)
    state = robot.state_from_output(x_out)
    assert robot.inverse is not None  # check_controlled / path_dynamics refuse a robot without one
    outputs = [robot.inverse(state, vdot), ca.norm_2(D[:, 1])]
    if math.isfinite(limits.wheel_speed) and robot.wheel_speeds is not None:
        outputs.append(robot.wheel_speeds(state))
    values = [np.asarray(v) for v in ca.Function("check", [t], outputs).map(times.size)(times.reshape(1, -1))]
    if not all(np.all(np.isfinite(v)) for v in values):
        raise RuntimeError(f"time_optimal: the reference of path {reference.path.name!r} has non-finite torques")
    with np.errstate(divide="ignore"):
        torque = np.abs(values[0]).max(axis=1) / limits.torque
    wheel_ratio = float(np.abs(values[2]).max() / limits.wheel_speed) if len(values) > 2 else None
    return np.where(np.isfinite(limits.torque), torque, 0.0), wheel_ratio, float(values[1].max())


def time_optimal(path: Path, robot: Robot, torque_limit: float | ArrayLike | None = None,
                 wheel_speed_limit: float | None = None, speed_limit: float | None = None, margin: float = 0.0,
                 grid_step: float = DEFAULT_GRID_STEP, smoothing_time: float = DEFAULT_SMOOTHING_TIME,
                 rest_speed: float = DEFAULT_REST_SPEED, check_step: float = CHECK_STEP,
                 name: str | None = None) -> PathReference:
    """The reference that drives ``path`` in least time with the robot's inverse-dynamics torques within limits.

    Parameters
    ----------
    path : Path
        Open: from rest at s = 0 (t = 0) to rest at s = L, then held there.
        Closed: lap after lap with the lap time as the period.
    robot : Robot
        Any robot whose torques along a path are A s'' + B s'^2 + C s' + D
        (the differential drive, the car; checked).
    torque_limit : float or sequence, optional
        |u_i| <= limit_i in the inputs' units (default: the robot's
        ``default_torque_limit``); inf for none.
    wheel_speed_limit : float, optional
        |wheel speed| in rad/s (robots with ``wheel_speeds``).
    speed_limit : float, optional
        Speed of the output point in m/s.
    margin : float
        Fraction of every limit kept free (0.1: 10 %).
    grid_step : float
        Grid step in m of the discretised problem.
    smoothing_time : float
        Width in s of the smoothing kernel (see the module docstring).
    rest_speed : float
        Speed in m/s the flatness map sees at rest (see the module docstring).
    check_step : float
        The torques, wheel speeds and speed of the result are checked at this step in s.
    name : str, optional
        The reference's name (default: the path's).

    Returns
    -------
    PathReference
        A :class:`models.Reference`; ``report`` is its :class:`TimingReport`.

    Raises
    ------
    ValueError
        On bad limits, nothing bounding the speed, a path the robot cannot
        drive (:func:`check_drivable`), or torques not of the form above.
    RuntimeError
        If the solver fails, or the smoothed reference still exceeds a limit
        after several passes.
    """
    robot = check_controlled(robot)
    if not isinstance(path, Path):
        raise TypeError(f"path must be a models.Path; got {type(path).__name__}")
    step = check_positive("grid_step", grid_step)
    width = check_positive("smoothing_time", smoothing_time)
    check_step = check_positive("check_step", check_step)
    rest_speed = check_positive("rest_speed", rest_speed)
    limits = _limits(robot, torque_limit, wheel_speed_limit, speed_limit, margin)
    check_drivable(path, robot, step)
    torque_scale = np.ones(robot.nu)
    speed_scale = 1.0
    seconds = 0.0
    problem = _Problem(path, robot, limits, step)
    passes = 0
    while True:
        passes += 1
        profile = problem.solve(torque_scale, speed_scale)
        seconds += profile.solve_seconds
        if passes == 1:
            optimal = profile.duration
            if path.closed and width >= optimal / 2:
                raise ValueError(f"smoothing_time={width!r} s must be below half the lap time ({optimal:.4g} s)")
        law, duration = _fit_time_law(profile, width)
        reference = path_reference(path, law, name=name, period=duration if path.closed else None,
                                   rest_speed=rest_speed)
        torque, wheel, speed = _peaks(robot, reference, duration, limits, check_step)
        speed_ratio = speed / limits.speed
        over = max(float(torque.max()), wheel or 0.0, speed_ratio)
        if over <= 1.0 + 1e-9:
            break
        if passes == _MAX_PASSES:
            raise RuntimeError(f"time_optimal: the smoothed reference of path {path.name!r} still exceeds a limit by "
                               f"{over - 1:.3g} (relative) after {_MAX_PASSES} passes; try a smaller smoothing_time")
        # Scale down each exceeded limit by its overshoot (and 2e-5 more: the time law's fit) and solve again.
        torque_scale = torque_scale * np.where(torque > 1.0, (1 - 2e-5) / np.maximum(torque, 1e-300), 1.0)
        motion = max(wheel or 0.0, speed_ratio)
        if motion > 1.0:
            speed_scale *= (1 - 2e-5) / motion
    report = TimingReport(optimal_duration=optimal, duration=duration, smoothing_cost=duration - optimal,
                          torque_scale=torque_scale, speed_scale=speed_scale, passes=passes,
                          peak_torque_ratio=torque, peak_wheel_speed_ratio=wheel, peak_speed=speed,
                          check_step=check_step, solve_seconds=seconds, profile=profile)
    return path_reference(path, law, name=name, period=duration if path.closed else None, rest_speed=rest_speed,
                          report=report)


__all__ = ["CHECK_STEP", "DEFAULT_REST_SPEED", "DEFAULT_SMOOTHING_TIME", "PathReference", "SpeedProfile",
           "TimingReport", "optimal_speed_profile", "path_reference", "smoothed_law", "time_optimal"]
