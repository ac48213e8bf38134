"""Discretisations shared by plants and controllers.

- :func:`discrete_map`: one sample of length dt of explicit Euler (the seed's
  Listing 2.3) or RK4 with substeps, input held (zero-order hold); a CasADi
  Function usable with numbers or symbols (the controllers' prediction model).
- :class:`Plant`: the accurate simulator (CVODES, tolerances 1e-12 by default,
  or one of the explicit schemes), with the command held over each sample and,
  optionally, the effects of a real drive between command and wheel
  (:mod:`models.actuation`: input delay, torque rate limit, first-order lag),
  exact within a sample. A step that cannot give a finite state (an input far
  too large for the model, CVODES giving up) raises a ValueError naming the
  state, input and sample time; it never returns NaN or inf.
- :func:`simulate_continuous`: CVODES with the input a CasADi function of time.
"""

from __future__ import annotations

from typing import Callable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .actuation import AppliedTorque, Drive, DriveSegment, lag_response, per_input_positive
from .lagrange import ReducedModel
from .robot import ParametricRobot
from .validation import check_vector

METHODS = ("euler", "rk4")
PLANT_METHODS = ("cvodes", "rk4", "euler")
#: Range of the CVODES tolerance a :class:`Plant` accepts. Below 1e-14 the relative tolerance
#: nears the double-precision resolution (CVODES stops with "too much accuracy requested" from
#: 1e-16 on); above 1e-2 the plant is no longer the accurate simulator it stands for.
PLANT_TOLERANCES = (1e-14, 1e-2)
DEFAULT_PLANT_TOLERANCE = 1e-12


def euler_step(f: Callable, x, u, h: float):
    """One explicit Euler step x + h f(x, u)."""
    return x + h * f(x, u)


def rk4_step(f: Callable, x, u, h: float):
    """One classical Runge-Kutta step of x' = f(x, u) with u held."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * h * k1, u)
    k3 = f(x + 0.5 * h * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


#: The step rule of each integrator name (``METHODS``): ``STEP_RULES[method](f, x, u, h)``; the one table the
#: discrete maps here, the drive models (mpc.actuation) and the C export's drive use.
STEP_RULES = {"euler": euler_step, "rk4": rk4_step}


def discrete_map(model: ReducedModel | ParametricRobot, dt: float, method: str = "rk4", steps: int = 1) -> ca.Function:
    """Sampled model ``(x, u) -> x_next`` over one sample dt with u held.

    Parameters
    ----------
    model : ReducedModel or ParametricRobot
        With open parameters (a :class:`models.ParametricRobot`, or a model built with
        ``parameters=``): ``(x, u, p) -> x_next``.
    dt : float
        Sample time in s (> 0).
    method : {"euler", "rk4"}
    steps : int
        Integration substeps per sample (>= 1).
    """
    if method not in METHODS:
        raise ValueError(f"method={method!r}: expected one of {METHODS}")
    dt = _check_dt(dt)
    steps = _check_steps(steps)
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    h = dt / steps
    xn = x
    forward, extra = _open_forward(model)
    for _ in range(steps):
        xn = STEP_RULES[method](forward, xn, u, h)
    return ca.Function(f"{method}_{steps}", [x, u, *extra], [xn], ["x", "u", *["p"] * len(extra)], ["x_next"])


class _Tangent:
    """A state and its Jacobian in (x, u), carried through a step rule (:func:`rk4_step`, :func:`euler_step`):
    the sums and scalings a rule applies act on both."""

    def __init__(self, value: ca.SX, jacobian: ca.SX) -> None:
        self.value, self.jacobian = value, jacobian

    def __add__(self, other: _Tangent) -> _Tangent:
        return _Tangent(self.value + other.value, self.jacobian + other.jacobian)

    def __rmul__(self, scale: float) -> _Tangent:
        return _Tangent(scale * self.value, scale * self.jacobian)


def discrete_map_jacobian(model: ReducedModel, dt: float, method: str = "rk4", steps: int = 1) -> ca.Function:
    """``(x, u) -> (A, B)``: the Jacobians of :func:`discrete_map` in x and u by the chain rule through its step
    rule (the model's Jacobian at each stage point, times the stage point's Jacobian). The same derivatives as
    ``ca.jacobian`` of the expanded map (to round-off) in fewer operations: AD of the expanded RK4 does not
    see its stages' shared structure (the car, N = 1: 1,239 instructions against 1,856).

    Parameters
    ----------
    model : ReducedModel
        Without open parameters.
    dt, method, steps
        As in :func:`discrete_map`.
    """
    if method not in METHODS:
        raise ValueError(f"method={method!r}: expected one of {METHODS}")
    if model.forward.n_in() != 2:
        raise ValueError("discrete_map_jacobian: the model has open parameters (use ca.jacobian of discrete_map)")
    dt = _check_dt(dt)
    steps = _check_steps(steps)
    nx, nu = model.nx, model.nu
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    xs, us = ca.SX.sym("xs", nx), ca.SX.sym("us", nu)
    f = model.forward(xs, us)
    local = ca.Function("forward_jacobian", [xs, us], [f, ca.jacobian(f, xs), ca.jacobian(f, us)])

    def forward(z: _Tangent, _u: ca.SX) -> _Tangent:
        value, fx, fu = local(z.value, u)
        return _Tangent(value, ca.mtimes(fx, z.jacobian) + ca.horzcat(ca.SX(nx, nx), fu))

    xn = _Tangent(x, ca.horzcat(ca.SX.eye(nx), ca.SX(nx, nu)))
    for _ in range(steps):
        xn = STEP_RULES[method](forward, xn, u, dt / steps)
    J = xn.jacobian
    return ca.Function(f"{method}_{steps}_jacobian", [x, u], [J[:, :nx], J[:, nx:]], ["x", "u"], ["A", "B"])


def scaled_discrete_map_jacobian(model: ReducedModel, dt: float, method: str, steps: int,
                                 input_scale: ArrayLike) -> ca.Function:
    """``(x, s) -> (A, B_s)``: :func:`discrete_map_jacobian` at the input u = input_scale s, with B_s the
    Jacobian in the scaled input s, B's entries times their column's scale (B's sparsity). The stage Jacobians
    of a controller whose decision variables are scaled inputs (the RTI's constraint Jacobian, its exported
    step's loop form). ``model``, ``dt``, ``method`` and ``steps`` as in :func:`discrete_map_jacobian`;
    ``input_scale`` (nu,) positive and finite.
    """
    scale = check_vector("input_scale", input_scale, model.nu)
    if not np.all(scale > 0):
        raise ValueError(f"input_scale={scale.tolist()}: expected positive numbers")
    x, s = ca.SX.sym("x", model.nx), ca.SX.sym("s", model.nu)
    A, B = discrete_map_jacobian(model, dt, method, steps)(x, ca.DM(scale) * s)
    B_s = ca.SX(model.nx, model.nu)
    for i, j in zip(*B.sparsity().get_triplet()):  # entry by entry: structural zeros stay out
        B_s[i, j] = B[i, j] * scale[j]
    return ca.Function(f"{method}_{steps}_scaled_jacobian", [x, s], [A, B_s], ["x", "s"], ["A", "B_s"])


def _open_forward(model: ReducedModel | ParametricRobot) -> tuple[Callable, list[ca.SX]]:
    """``model.forward`` as ``(x, u) -> xdot`` and the symbols of its open parameters (none, or ``[p]``)."""
    if model.forward.n_in() != 3:
        return model.forward, []
    p = ca.SX.sym("p", model.forward.size1_in(2))
    return (lambda x, u: model.forward(x, u, p)), [p]


def _segment_rate(model: ReducedModel | ParametricRobot, time_constant: np.ndarray | None, x: ca.SX,
                  tau: ca.SX) -> tuple[Callable, ca.SX]:
    """The scaled rate ``(state, tau) -> h f(state, torque(h tau) + d)`` of one piece of a sample, and its p."""
    nu = model.nu
    a0, r0, slope, d = (ca.SX.sym(name, nu) for name in ("a0", "r0", "slope", "d"))
    h = ca.SX.sym("h")
    forward, extra = _open_forward(model)
    p = ca.vertcat(a0, r0, slope, d, h, *extra)  # (open parameters last)

    def rate(state: ca.SX, tau: ca.SX | float) -> ca.SX:
        t = h * tau
        if time_constant is None:
            torque = r0 + slope * t
        else:
            torque = lag_response(a0, r0, slope, t, ca.DM(time_constant), ca.expm1)
        return h * forward(state, torque + d)

    return rate, p


def drive_segment_map(model: ReducedModel | ParametricRobot, actuator_time_constant: ArrayLike | None,
                      method: str = "rk4", steps: int = 1) -> ca.Function:
    """``(x0, p) -> xf`` over one piece of a sample of a plant with a drive (:class:`models.actuation.Drive`).

    p = (applied, set point, slope, disturbance, duration) of the piece (:class:`models.actuation.DriveSegment`
    and the disturbance added to the drive's output; with open parameters, a :class:`models.ParametricRobot`,
    followed by them). The piece's time is scaled to [0, 1] (the duration is a parameter), so one map
    serves every piece; the torque is the drive's closed form (:func:`models.actuation.lag_response` with
    ``actuator_time_constant``, or the linear set point without a lag), integrated by ``steps`` steps of
    ``method`` ("euler" or "rk4").
    """
    if method not in METHODS:
        raise ValueError(f"method={method!r}: expected one of {METHODS}")
    steps = _check_steps(steps)
    time_constant = per_input_positive("actuator_time_constant", actuator_time_constant, model.nu, "s")
    x = ca.SX.sym("x", model.nx)
    rate, p = _segment_rate(model, time_constant, x, ca.SX.sym("tau"))
    xn, dtau = x, 1.0 / steps
    for i in range(steps):
        t0 = i * dtau
        if method == "euler":
            xn = xn + dtau * rate(xn, t0)
        else:  # classical RK4 of the time-varying x' = f(x, torque(t))
            k1 = rate(xn, t0)
            k2 = rate(xn + 0.5 * dtau * k1, t0 + 0.5 * dtau)
            k3 = rate(xn + 0.5 * dtau * k2, t0 + 0.5 * dtau)
            k4 = rate(xn + dtau * k3, t0 + dtau)
            xn = xn + dtau / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(f"plant_drive_{method}_{steps}", [x, p], [xn], ["x0", "p"], ["xf"])


class Plant:
    """Simulator of a model, stepped sample by sample, with the drive of a real robot optional.

    All parameters are checked here, at construction; a bad one raises a
    ValueError (TypeError for a model that is not a ReducedModel).

    Parameters
    ----------
    model : ReducedModel
        The plant's own model (its parameters may differ from a controller's).
    dt : float
        Sample time in s (> 0).
    method : {"cvodes", "rk4", "euler"}
        ``"cvodes"`` (default) is the adaptive BDF/Adams integrator of SUNDIALS
        with the tolerances below; the others use :func:`discrete_map`.
    steps : int
        Substeps per sample for the explicit methods (>= 1); CVODES chooses its
        own steps, so with ``"cvodes"`` only 1 is accepted. With a drive that
        splits a sample into pieces (below), each piece gets ``steps`` substeps.
    tol : float
        Absolute and relative tolerance of CVODES, in :data:`PLANT_TOLERANCES`
        ([1e-14, 1e-2]); the explicit methods take no tolerance (only the
        default is accepted with them).
    input_delay : float
        Transport delay of the command in s (>= 0; any multiple of dt, whole or
        not): the torque reaching the drive at t is the one commanded at
        t - input_delay. A fractional delay (n + f) dt splits each sample into
        two holds, u_{k-n-1} over its first f dt and u_{k-n} over the rest.
    actuator_time_constant : float or array (nu,), optional
        Time constant in s (> 0) of the first-order lag of the applied torque
        behind the drive's set point, tau' = (r - tau) / T; None: no lag.
    torque_rate_limit : float or array (nu,), optional
        Slew-rate limit in N m / s (> 0) of the drive's set point: it moves
        towards the delayed command at this rate, continuously (so the applied
        torque changes by at most ``torque_rate_limit * dt`` over a sample,
        and by no more over any interval of that length); None: no limit.
    initial_input : array (nu,), optional
        The command taken as sent before the first one after a reset (what a
        delay applies first, where the set point and the lag start); None
        (default): the first command itself, so a run starting at the
        feedforward torque sees no kick; zeros: a drive switched on at t = 0.

    Notes
    -----
    The drive (:class:`models.actuation.Drive`) acts in the order
    command -> delay -> rate limit -> lag: the delay is transport before the
    drive, whose controller rate-limits its set point and whose current loop
    lags behind it. Its state (the commands in flight, the set point, the lag
    state) is the plant's hidden state, kept between calls of :meth:`step`
    and cleared by :meth:`reset` (:meth:`simulate` resets first). Within a
    sample the drive is exact: the rate-limited set point is linear in time
    between its kinks and the lag has a closed form there, and the robot is
    integrated piece by piece with that torque as a function of time. With no
    drive effect (the defaults) :meth:`step` integrates exactly as it did
    before the drive existed (the same integrator with the same held input).

    After each :meth:`step`, :attr:`last_applied` holds what the drive applied
    over that sample (:class:`models.actuation.AppliedTorque`: its start, end
    and mean): the torques whose rate a metric counts.

    :meth:`step` raises a ValueError when the state after the sample is not
    finite (e.g. an RK4 step under a torque of 1e200 N m overflows) or CVODES
    fails on the sample; the message gives the state, input and sample time.
    The drive has then taken the command: :meth:`reset` before reusing the plant.
    """

    def __init__(
        self,
        model: ReducedModel,
        dt: float,
        method: str = "cvodes",
        steps: int = 1,
        tol: float = DEFAULT_PLANT_TOLERANCE,
        *,
        input_delay: float = 0.0,
        actuator_time_constant: ArrayLike | None = None,
        torque_rate_limit: ArrayLike | None = None,
        initial_input: ArrayLike | None = None,
    ) -> None:
        if not isinstance(model, ReducedModel):
            raise TypeError(f"model must be a models.ReducedModel (e.g. models.diff_drive()); "
                            f"got {type(model).__name__}")
        if not isinstance(method, str) or method not in PLANT_METHODS:
            raise ValueError(f"method={method!r}: expected one of {PLANT_METHODS}")
        self.model, self.dt, self.method = model, _check_dt(dt), method
        steps = _check_steps(steps)
        tol = _check_tol(tol)
        if method == "cvodes" and steps != 1:
            raise ValueError(f"steps={steps!r}: substeps are for the explicit methods {METHODS}; CVODES chooses its "
                             "own steps (set tol instead)")
        if method != "cvodes" and tol != DEFAULT_PLANT_TOLERANCE:
            raise ValueError(f"tol={tol!r} is CVODES's tolerance; method {method!r} takes steps instead")
        #: The drive between the commanded and the applied torque (:class:`models.actuation.Drive`).
        self.drive = Drive(model.nu, self.dt, input_delay=input_delay, actuator_time_constant=actuator_time_constant,
                           torque_rate_limit=torque_rate_limit, initial_input=initial_input)
        #: What the drive applied over the last sample (None before the first step and after a reset).
        self.last_applied: AppliedTorque | None = None
        if method == "cvodes":
            x = ca.SX.sym("x", model.nx)
            u = ca.SX.sym("u", model.nu)
            self._tol = tol
            self._step = ca.integrator(
                "plant",
                "cvodes",
                {"x": x, "p": u, "ode": model.forward(x, u)},
                0.0,
                self.dt,
                {"abstol": self._tol, "reltol": self._tol, "max_num_steps": 100000},
            )
        else:
            self._step = discrete_map(model, self.dt, method, steps)
        # pieces of a sample with the torque a function of time (a fractional delay, a rate limit, a lag)
        self._segment: ca.Function | None = None if self.drive.holds else self._segment_integrator(steps, tol)

    def reset(self) -> None:
        """Clear the drive's state (commands in flight, set point, lag state) and :attr:`last_applied`."""
        self.drive.reset()
        self.last_applied = None

    def step(self, x: np.ndarray, u: np.ndarray, disturbance: np.ndarray | None = None) -> np.ndarray:
        """State after one sample from ``x`` with ``u`` commanded over it (held, through the drive).

        Parameters
        ----------
        x : array (nx,)
            The robot's state at the sample's start.
        u : array (nu,)
            The command for this sample.
        disturbance : array (nu,), optional
            A torque held over the sample and added to the drive's output (a
            load at the wheel: it is neither delayed, nor rate-limited, nor
            lagged). Without a drive effect ``step(x, u, d)`` is ``step(x, u + d)``.

        Raises
        ------
        ValueError
            When ``x``, ``u`` or ``disturbance`` is not a finite real vector of
            the model's size, or the state after the sample is not finite or
            CVODES fails on it.
        """
        x = check_vector("x", x, self.model.nx)
        u = check_vector("u", u, self.model.nu)
        d = None if disturbance is None else check_vector("disturbance", disturbance, self.model.nu)
        if self.drive.ideal:
            x_next = self._held_step(x, u if d is None else u + d)
            self.last_applied = AppliedTorque.held(u)
            return x_next
        segments, applied = self.drive.advance(u)
        for seg in segments:
            if self._segment is None:  # a whole-sample delay only: the ideal plant's step with an older command
                x = self._held_step(x, seg.set_point if d is None else seg.set_point + d)
            else:
                x = self._segment_step(x, seg, d, len(segments))
        self.last_applied = applied
        return x

    def _held_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One sample with ``u`` held (the plant without a drive)."""
        if self.method == "cvodes":
            try:
                x_next = self._step(x0=x, p=u)["xf"]
            except RuntimeError as err:
                raise ValueError(f"{self._where(x, u)}: CVODES failed ({_cvodes_flag(err)}); the input or state is "
                                 "probably far outside what the model can integrate") from err
        else:
            x_next = self._step(x, u)
        if not x_next.is_regular():  # a DM with a NaN or inf entry
            raise ValueError(f"{self._where(x, u)}: the state became non-finite "
                             f"({_non_finite(np.asarray(x_next).ravel(), self.model.state_labels)})")
        return np.asarray(x_next).ravel()

    def _segment_step(self, x: np.ndarray, seg: DriveSegment, d: np.ndarray | None, count: int) -> np.ndarray:
        """``x`` after one piece of a sample, the drive's torque a function of time over it."""
        zeros = np.zeros(self.model.nu)
        p = np.concatenate([seg.applied, seg.set_point, seg.slope, zeros if d is None else d, [seg.duration]])
        assert self._segment is not None
        if self.method == "cvodes":
            try:
                x_next = self._segment(x0=x, p=p)["xf"]
            except RuntimeError as err:
                raise ValueError(f"{self._where(x, seg.set_point, seg, count)}: CVODES failed "
                                 f"({_cvodes_flag(err)}); the input or state is probably far outside what the "
                                 "model can integrate") from err
        else:
            x_next = self._segment(x, p)
        if not x_next.is_regular():
            raise ValueError(f"{self._where(x, seg.set_point, seg, count)}: the state became non-finite "
                             f"({_non_finite(np.asarray(x_next).ravel(), self.model.state_labels)})")
        return np.asarray(x_next).ravel()

    def _segment_integrator(self, steps: int, tol: float) -> ca.Function:
        """``(x, p) -> x_next`` over one piece of a sample (:func:`drive_segment_map`; CVODES's here)."""
        if self.method != "cvodes":
            return drive_segment_map(self.model, self.drive.actuator_time_constant, self.method, steps)
        x = ca.SX.sym("x", self.model.nx)
        tau = ca.SX.sym("tau")
        rate, p = _segment_rate(self.model, self.drive.actuator_time_constant, x, tau)
        return ca.integrator("plant_drive", "cvodes", {"x": x, "t": tau, "p": p, "ode": rate(x, tau)}, 0.0, 1.0,
                             {"abstol": tol, "reltol": tol, "max_num_steps": 100000})

    def _where(self, x: np.ndarray, u: np.ndarray, seg: DriveSegment | None = None, count: int = 1) -> str:
        where = f"plant step ({self.method}, dt={self.dt:g} s) from x={x.tolist()} with u={u.tolist()}"
        if seg is not None:
            where += f" (a piece of {seg.duration:g} s of the sample, one of {count}, slope {seg.slope.tolist()})"
        return where

    def simulate(self, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """States (K + 1, nx) from ``x0`` under held inputs (K, nu), the drive reset first.

        Raises the ValueError of :meth:`step` at the first sample whose state is not finite.
        """
        inputs = np.asarray(inputs, dtype=float)
        if inputs.ndim != 2 or inputs.shape[1] != self.model.nu:
            raise ValueError(f"inputs must have shape (K, {self.model.nu}); got {inputs.shape}")
        xs = [check_vector("x0", x0, self.model.nx)]
        self.reset()
        for u in inputs:
            xs.append(self.step(xs[-1], u))
        return np.array(xs)


def simulate_continuous(
    model: ReducedModel,
    x0: np.ndarray,
    input_of_time: ca.Function,
    times: np.ndarray,
    tol: float = DEFAULT_PLANT_TOLERANCE,
) -> np.ndarray:
    """Integrate x' = f(x, u(t)) with CVODES and report the state at ``times``.

    Parameters
    ----------
    input_of_time : casadi.Function
        ``t -> u`` (nu), e.g. the continuous feedforward torques.
    times : array_like (K,)
        Increasing output times; the first is the initial time.
    tol : float
        CVODES's absolute and relative tolerance, in :data:`PLANT_TOLERANCES`.

    Returns
    -------
    ndarray (K, nx)

    Raises
    ------
    ValueError
        For bad arguments, when CVODES fails, and when the state becomes non-finite at an output time.
    """
    times = np.asarray(times, dtype=float)
    tol = _check_tol(tol)
    if times.ndim != 1 or times.size < 2 or not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
        raise ValueError("times must be an increasing 1-D array with at least two entries")
    x0 = check_vector("x0", x0, model.nx)
    x = ca.SX.sym("x", model.nx)
    t = ca.SX.sym("t")
    ode = model.forward(x, input_of_time(t))
    integ = ca.integrator(
        "plant_continuous",
        "cvodes",
        {"x": x, "t": t, "ode": ode},
        float(times[0]),
        list(times[1:]),
        {"abstol": tol, "reltol": tol, "max_num_steps": 1000000},
    )
    try:
        xf = np.asarray(integ(x0=x0)["xf"]).T
    except RuntimeError as err:
        raise ValueError(f"simulate_continuous from x0={x0.tolist()} over [{times[0]:g}, {times[-1]:g}] s: CVODES "
                         f"failed ({_cvodes_flag(err)}); the input or state is probably far outside what the model "
                         "can integrate") from err
    bad = ~np.isfinite(xf).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"simulate_continuous: the state became non-finite at t={float(times[k + 1])!r} "
                         f"({_non_finite(xf[k], model.state_labels)})")
    return np.vstack([x0, xf])


def _non_finite(x: np.ndarray, labels: tuple[str, ...]) -> str:
    """``"x_next[1] (y) = nan, x_next[3] (v) = inf"`` for the non-finite entries of ``x``."""
    names = labels if len(labels) == x.size else ("",) * x.size
    return ", ".join(f"x_next[{i}]{f' ({names[i]})' if names[i] else ''} = {x[i]}"
                     for i in np.flatnonzero(~np.isfinite(x)))


def _cvodes_flag(err: RuntimeError) -> str:
    """The CVODES return flag quoted in a CasADi error (``CV_TOO_MUCH_WORK``), or the error's last line."""
    text = str(err)
    start = text.find('returned "')
    if start >= 0:
        end = text.find('"', start + 10)
        if end > 0:
            return text[start + 10 : end]
    return text.strip().splitlines()[-1] if text.strip() else type(err).__name__


def _check_dt(dt: float) -> float:
    if (isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating, np.integer))
            or not np.isfinite(dt) or dt <= 0):
        raise ValueError(f"dt must be a positive finite number of seconds; got {dt!r}")
    return float(dt)


def _check_tol(tol: float) -> float:
    lo, hi = PLANT_TOLERANCES
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.floating, np.integer)) or not lo <= tol <= hi:
        raise ValueError(f"tol must be a number in [{lo:g}, {hi:g}] (CVODES's absolute and relative tolerance); "
                         f"got {tol!r}")
    return float(tol)


def _check_steps(steps: int) -> int:
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive integer; got {steps!r}")
    return int(steps)
