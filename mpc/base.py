"""The controller contract shared by every controller: configuration, status, step result.

A controller is built once and stepped many times: ``ctrl.step(x, t)`` takes
the measured state and the current time (no hidden clock) and returns a frozen
:class:`StepResult`; ``ctrl.reset()`` forgets the warm start.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, fields
from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np

from models.feedforward import FEEDFORWARD_MODES, ZOH_RULES
from models.integrate import METHODS, check_vector

NX, NU = 5, 2


class Status(enum.Enum):
    """What the controller did on a step."""

    SOLVED = "solved"
    """The solver converged to its tolerances (for RTI: the QP was solved)."""
    SOLVED_INEXACT = "solved-inexact"
    """The solver stopped early (iteration cap, acceptable level) with a finite,
    bound-respecting solution, which is used."""
    FAILED_FALLBACK = "failed-fallback"
    """The solve failed or returned non-finite numbers; the input is the next one
    of the shifted previous plan, else the feedforward."""
    INFEASIBLE_FALLBACK = "infeasible-fallback"
    """The solver reported the problem infeasible; fallback as above."""
    OPEN_LOOP = "open-loop"
    """No optimisation: the feedforward torque (open-loop controller)."""

    @property
    def ok(self) -> bool:
        """True when the returned input comes from a usable solution."""
        return self in (Status.SOLVED, Status.SOLVED_INEXACT, Status.OPEN_LOOP)


class SolverFailure(RuntimeError):
    """Raised by a controller built with ``on_failure="raise"`` when a solve fails."""


@dataclass(frozen=True)
class StepResult:
    """Outcome of one controller step.

    Attributes
    ----------
    u : ndarray (nu,)
        Torques [tau_r, tau_l] in N m to hold over [t, t + dt).
    status : Status
    solve_time : float
        Wall-clock seconds spent inside ``step``.
    iterations : int
        Solver iterations (1 for RTI: one QP per step; ADMM iterations for the
        LMPC; 0 for open loop).
    x_pred : ndarray (N + 1, nx)
        Predicted states, in the model's coordinates, with the heading in the
        branch of the measured state.
    u_pred : ndarray (N, nu)
        Predicted inputs; ``u_pred[0]`` is ``u`` unless a fallback was taken.
    cost : float
        Optimal cost (NaN when not available).
    t : float
        The time the step was asked for.
    message : str
        The solver's own return status.
    failures : int
        Failed solves since construction (or the last ``reset``).
    """

    u: np.ndarray
    status: Status
    solve_time: float
    iterations: int
    x_pred: np.ndarray
    u_pred: np.ndarray
    cost: float
    t: float
    message: str = ""
    failures: int = 0


@runtime_checkable
class Controller(Protocol):
    """What every controller offers."""

    name: str

    def step(self, x: np.ndarray, t: float) -> StepResult:
        """Input to hold over [t, t + dt) for measured state ``x``."""
        ...

    def reset(self) -> None:
        """Forget warm starts and failure counts."""
        ...


def _default_q() -> np.ndarray:
    return np.diag([1e4, 1e4, 1e1, 1e0, 1e-2])


def _default_r() -> np.ndarray:
    return np.diag([1e5, 1e5])


@dataclass(frozen=True, eq=False)
class MPCConfig:
    """Tracking problem shared by the NMPC and the linearised MPC.

    Attributes
    ----------
    horizon : int
        Number of intervals N (>= 1).
    dt : float
        Sample time in s; each torque is held over one sample.
    Q : array (5, 5)
        Weight on the state error [x, y, phi, v, omega] (symmetric PSD; the
        heading error is taken in the branch of the reference).
    R : array (2, 2)
        Weight on u - u_ff in (N m)^-2 (symmetric positive definite).
    Q_terminal : array (5, 5) or None
        Weight on the final state error. None: the solution of the discrete
        Riccati equation (``control.dare``) of the linearisation at the
        horizon's end (tabulated along one period of a periodic reference;
        see :class:`mpc.problem.TrackingProblem`).
    torque_limit : float
        Symmetric per-wheel bound |tau| <= torque_limit in N m (> 0, may be inf).
    wheel_speed_limit : float
        Optional bound on |wheel angular speed| in rad/s (inf: none).
    state_lower, state_upper : array (5,) or None
        Optional soft bounds on the predicted states (NaN-free; +-inf for none),
        enforced with slack variables penalised by ``soft_penalty``.
    soft_penalty : float
        Weight of the squared (and absolute) slack of soft state bounds.
    integrator : {"rk4", "euler"}
        Discretisation of the prediction model (models.discrete_map).
    integrator_steps : int
        Substeps per sample.
    feedforward : bool
        Use the inverse-dynamics feedforward in the cost (R acts on u - u_ff)
        and in the warm start. False: u_ff = 0 in both.
    feedforward_rule : {"midpoint", "average", "start"}
        Held-sample feedforward rule (models.zoh_feedforward); "start" is the
        book's torque sampled at t.
    reference_mode : {"exact", "book"}
        How the reference state is formed (models.feedforward).
    """

    horizon: int = 20
    dt: float = 0.033
    Q: np.ndarray = field(default_factory=_default_q)
    R: np.ndarray = field(default_factory=_default_r)
    Q_terminal: np.ndarray | None = None
    torque_limit: float = 5e-3
    wheel_speed_limit: float = math.inf
    state_lower: np.ndarray | None = None
    state_upper: np.ndarray | None = None
    soft_penalty: float = 1e6
    integrator: str = "rk4"
    integrator_steps: int = 1
    feedforward: bool = True
    feedforward_rule: str = "midpoint"
    reference_mode: str = "exact"

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"MPCConfig.horizon must be a positive integer; got {self.horizon!r}")
        object.__setattr__(self, "horizon", int(self.horizon))
        _positive_number("dt", self.dt)
        object.__setattr__(self, "Q", _weight("Q", self.Q, NX, definite=False))
        object.__setattr__(self, "R", _weight("R", self.R, NU, definite=True))
        if self.Q_terminal is not None:
            object.__setattr__(self, "Q_terminal", _weight("Q_terminal", self.Q_terminal, NX, definite=False))
        _positive_number("torque_limit", self.torque_limit, allow_inf=True)
        _positive_number("wheel_speed_limit", self.wheel_speed_limit, allow_inf=True)
        _positive_number("soft_penalty", self.soft_penalty)
        for name, sign in (("state_lower", -1.0), ("state_upper", 1.0)):
            value = getattr(self, name)
            if value is None:
                continue
            arr = np.array(value, dtype=float)
            if arr.shape != (NX,) or np.isnan(arr).any():
                raise ValueError(f"MPCConfig.{name} must be {NX} numbers (+-inf for none, no NaN); got {value!r}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if self.state_lower is not None and self.state_upper is not None:
            if np.any(self.state_lower > self.state_upper):
                raise ValueError("MPCConfig.state_lower must not exceed state_upper")
        if self.integrator not in METHODS:
            raise ValueError(f"MPCConfig.integrator={self.integrator!r}: expected one of {METHODS}")
        if isinstance(self.integrator_steps, bool) or not isinstance(self.integrator_steps, (int, np.integer)) \
                or self.integrator_steps < 1:
            raise ValueError(f"MPCConfig.integrator_steps must be a positive integer; got {self.integrator_steps!r}")
        if not isinstance(self.feedforward, bool):
            raise ValueError(f"MPCConfig.feedforward must be True or False; got {self.feedforward!r}")
        if self.feedforward_rule not in ZOH_RULES:
            raise ValueError(f"MPCConfig.feedforward_rule={self.feedforward_rule!r}: expected one of {ZOH_RULES}")
        if self.reference_mode not in FEEDFORWARD_MODES:
            raise ValueError(f"MPCConfig.reference_mode={self.reference_mode!r}: expected one of {FEEDFORWARD_MODES}")

    def _key(self) -> tuple:
        return tuple(v.tobytes() + str(v.shape).encode() if isinstance(v, np.ndarray) else v
                     for v in (getattr(self, f.name) for f in fields(self)))

    def __eq__(self, other: object) -> bool:
        """Field-wise equality (arrays compared by value)."""
        return isinstance(other, MPCConfig) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @property
    def has_soft_bounds(self) -> bool:
        """True when any soft state bound is finite."""
        return any(b is not None and np.isfinite(b).any() for b in (self.state_lower, self.state_upper))


def _positive_number(name: str, value: float, allow_inf: bool = False) -> None:
    ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    ok = ok and not math.isnan(value) and value > 0 and (allow_inf or math.isfinite(value))
    if not ok:
        kind = "positive number (inf allowed)" if allow_inf else "positive finite number"
        raise ValueError(f"MPCConfig.{name} must be a {kind}; got {value!r}")


def _weight(name: str, value: np.ndarray, n: int, definite: bool) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.shape == (n,):
        arr = np.diag(arr)
    if arr.shape != (n, n):
        raise ValueError(f"MPCConfig.{name} must be {n} x {n} (or its diagonal of {n}); got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"MPCConfig.{name} must be finite")
    if not np.allclose(arr, arr.T, rtol=1e-12, atol=0):
        raise ValueError(f"MPCConfig.{name} must be symmetric")
    eig = np.linalg.eigvalsh(arr)
    scale = max(1.0, float(np.abs(eig).max()))
    if definite and eig.min() <= 1e-12 * scale:
        raise ValueError(f"MPCConfig.{name} must be positive definite; smallest eigenvalue {eig.min():.3g}")
    if eig.min() < -1e-12 * scale:
        raise ValueError(f"MPCConfig.{name} must be positive semidefinite; smallest eigenvalue {eig.min():.3g}")
    arr.setflags(write=False)
    return arr


#: A typed option specification: name -> (type, default, help).
OptionSpec = Mapping[str, tuple[type, Any, str]]


def validate_typed_options(spec: OptionSpec, options: Mapping[str, Any] | None, owner: str,
                           minimum: Mapping[str, int] | None = None) -> dict[str, Any]:
    """``options`` checked against ``spec`` with defaults filled in.

    Unknown keys raise a ValueError listing the allowed ones; floats must be
    positive and finite, ints integers >= ``minimum.get(key, 0)``, others of
    their type. ``owner`` names the solver in the messages.
    """
    if options is not None and not isinstance(options, Mapping):
        raise ValueError(f"options must be a mapping of option names to values; got {type(options).__name__}")
    options = dict(options or {})
    unknown = sorted(set(options) - set(spec))
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} for {owner}; allowed: {sorted(spec)}")
    minimum = minimum or {}
    out = {}
    for key, (typ, default, _) in spec.items():
        value = options.get(key, default)
        if typ is float:
            ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
            if not (ok and math.isfinite(value) and value > 0):
                raise ValueError(f"option {key!r} of {owner} must be a positive finite number; got {value!r}")
            value = float(value)
        elif typ is int:
            low = minimum.get(key, 0)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"option {key!r} of {owner} must be an integer >= {low}; got {value!r}")
            value = int(value)
        elif not isinstance(value, typ):
            raise ValueError(f"option {key!r} of {owner} must be {typ.__name__}; got {value!r}")
        out[key] = value
    return out


def check_state(x: np.ndarray, t: float, nx: int = NX) -> tuple[np.ndarray, float]:
    """Validate a measured state and time before any solver is called."""
    arr = check_vector("x", x, nx)
    if isinstance(t, bool) or not isinstance(t, (int, float, np.floating, np.integer)) or not math.isfinite(t):
        raise ValueError(f"t must be a finite number of seconds; got {t!r}")
    return arr, float(t)
