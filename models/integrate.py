"""Discretisations shared by plants and controllers.

- :func:`discrete_map`: one sample of length dt of explicit Euler (the seed's
  Listing 2.3) or RK4 with substeps, input held (zero-order hold); a CasADi
  Function usable with numbers or symbols (the controllers' prediction model).
- :class:`Plant`: the accurate simulator (CVODES, tolerances 1e-12 by default,
  or one of the explicit schemes), with the input held over each sample or
  given as a CasADi function of time. A step that cannot give a finite state
  (an input far too large for the model, CVODES giving up) raises a ValueError
  naming the state, input and sample time; it never returns NaN or inf.
"""

from __future__ import annotations

from typing import Callable

import casadi as ca
import numpy as np

from .lagrange import ReducedModel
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


_STEPS = {"euler": euler_step, "rk4": rk4_step}


def discrete_map(model: ReducedModel, dt: float, method: str = "rk4", steps: int = 1) -> ca.Function:
    """Sampled model ``(x, u) -> x_next`` over one sample dt with u held.

    Parameters
    ----------
    model : ReducedModel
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
    for _ in range(steps):
        xn = _STEPS[method](model.forward, xn, u, h)
    return ca.Function(f"{method}_{steps}", [x, u], [xn], ["x", "u"], ["x_next"])


class Plant:
    """Simulator of a model, stepped sample by sample with the input held.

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
        own steps, so with ``"cvodes"`` only 1 is accepted.
    tol : float
        Absolute and relative tolerance of CVODES, in :data:`PLANT_TOLERANCES`
        ([1e-14, 1e-2]); the explicit methods take no tolerance (only the
        default is accepted with them).

    Notes
    -----
    :meth:`step` raises a ValueError when the state after the sample is not
    finite (e.g. an RK4 step under a torque of 1e200 N m overflows) or CVODES
    fails on the sample; the message gives the state, input and sample time.
    """

    def __init__(
        self,
        model: ReducedModel,
        dt: float,
        method: str = "cvodes",
        steps: int = 1,
        tol: float = DEFAULT_PLANT_TOLERANCE,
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

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State after one sample from ``x`` with ``u`` held.

        Raises
        ------
        ValueError
            When ``x`` or ``u`` is not a finite real vector of the model's size,
            or the state after the sample is not finite or CVODES fails on it.
        """
        x = check_vector("x", x, self.model.nx)
        u = check_vector("u", u, self.model.nu)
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

    def _where(self, x: np.ndarray, u: np.ndarray) -> str:
        return f"plant step ({self.method}, dt={self.dt:g} s) from x={x.tolist()} with u={u.tolist()}"

    def simulate(self, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """States (K + 1, nx) from ``x0`` under held inputs (K, nu).

        Raises the ValueError of :meth:`step` at the first sample whose state is not finite.
        """
        inputs = np.asarray(inputs, dtype=float)
        if inputs.ndim != 2 or inputs.shape[1] != self.model.nu:
            raise ValueError(f"inputs must have shape (K, {self.model.nu}); got {inputs.shape}")
        xs = [check_vector("x0", x0, self.model.nx)]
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
