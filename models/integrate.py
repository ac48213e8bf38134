"""Discretisations shared by plants and controllers.

- :func:`discrete_map`: one sample of length dt of explicit Euler (the seed's
  Listing 2.3) or RK4 with substeps, input held (zero-order hold); a CasADi
  Function usable with numbers or symbols (the controllers' prediction model).
- :class:`Plant`: the accurate simulator (CVODES, tolerances 1e-12 by default,
  or one of the explicit schemes), with the input held over each sample or
  given as a CasADi function of time.
"""

from __future__ import annotations

from typing import Callable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .lagrange import ReducedModel

METHODS = ("euler", "rk4")
PLANT_METHODS = ("cvodes", "rk4", "euler")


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
    _check_dt(dt)
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive integer; got {steps!r}")
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    h = dt / steps
    xn = x
    for _ in range(steps):
        xn = _STEPS[method](model.forward, xn, u, h)
    return ca.Function(f"{method}_{steps}", [x, u], [xn], ["x", "u"], ["x_next"])


class Plant:
    """Simulator of a model, stepped sample by sample with the input held.

    Parameters
    ----------
    model : ReducedModel
        The plant's own model (its parameters may differ from a controller's).
    dt : float
        Sample time in s.
    method : {"cvodes", "rk4", "euler"}
        ``"cvodes"`` (default) is the adaptive BDF/Adams integrator of SUNDIALS
        with the tolerances below; the others use :func:`discrete_map`.
    steps : int
        Substeps per sample for the explicit methods.
    tol : float
        Absolute and relative tolerance of CVODES.
    """

    def __init__(
        self, model: ReducedModel, dt: float, method: str = "cvodes", steps: int = 1, tol: float = 1e-12
    ) -> None:
        if method not in PLANT_METHODS:
            raise ValueError(f"method={method!r}: expected one of {PLANT_METHODS}")
        self.model, self.dt, self.method = model, _check_dt(dt), method
        if not (isinstance(tol, (int, float, np.floating)) and np.isfinite(tol) and 0 < tol < 1):
            raise ValueError(f"tol must be a number in (0, 1); got {tol!r}")
        if method == "cvodes":
            x = ca.SX.sym("x", model.nx)
            u = ca.SX.sym("u", model.nu)
            self._tol = tol
            self._step = ca.integrator(
                "plant",
                "cvodes",
                {"x": x, "p": u, "ode": model.forward(x, u)},
                0.0,
                dt,
                {"abstol": tol, "reltol": tol, "max_num_steps": 100000},
            )
        else:
            self._step = discrete_map(model, dt, method, steps)

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """State after one sample from ``x`` with ``u`` held."""
        x = check_vector("x", x, self.model.nx)
        u = check_vector("u", u, self.model.nu)
        if self.method == "cvodes":
            return np.asarray(self._step(x0=x, p=u)["xf"]).ravel()
        return np.asarray(self._step(x, u)).ravel()

    def simulate(self, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """States (K + 1, nx) from ``x0`` under held inputs (K, nu)."""
        inputs = np.asarray(inputs, dtype=float)
        if inputs.ndim != 2 or inputs.shape[1] != self.model.nu:
            raise ValueError(f"inputs must have shape (K, {self.model.nu}); got {inputs.shape}")
        xs = [check_vector("x0", x0, self.model.nx)]
        for u in inputs:
            xs.append(self.step(xs[-1], u))
        return np.array(xs)


def simulate_continuous(
    model: ReducedModel, x0: np.ndarray, input_of_time: ca.Function, times: np.ndarray, tol: float = 1e-12
) -> np.ndarray:
    """Integrate x' = f(x, u(t)) with CVODES and report the state at ``times``.

    Parameters
    ----------
    input_of_time : casadi.Function
        ``t -> u`` (nu), e.g. the continuous feedforward torques.
    times : array_like (K,)
        Increasing output times; the first is the initial time.

    Returns
    -------
    ndarray (K, nx)
    """
    times = np.asarray(times, dtype=float)
    if not (isinstance(tol, (int, float, np.floating)) and np.isfinite(tol) and 0 < tol < 1):
        raise ValueError(f"tol must be a number in (0, 1); got {tol!r}")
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
    xf = np.asarray(integ(x0=x0)["xf"]).T
    return np.vstack([x0, xf])


def check_vector(name: str, value: ArrayLike, size: int) -> np.ndarray:
    """Return ``value`` as a float vector of length ``size`` or raise a ValueError naming it."""
    arr = np.asarray(value, dtype=float)
    if arr.shape not in ((size,), (size, 1)):
        raise ValueError(f"{name} must have {size} entries; got shape {arr.shape}")
    arr = arr.reshape(size)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite; got {arr}")
    return arr


def _check_dt(dt: float) -> float:
    if not isinstance(dt, (int, float, np.floating)) or not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt must be a positive finite number of seconds; got {dt!r}")
    return float(dt)
