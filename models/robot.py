"""What a model must provide to be controlled: the reduced model plus a little robot knowledge.

The builder (:func:`models.reduce_lagrangian`) gives sizes, labels, the forward
and the inverse model. A controller, a feedforward and the metrics also need to
know, about the robot:

- which states are **angles** (wrapped, and aligned to the reference's branch
  of 2 pi before they are compared with it);
- the **output point** the reference and the metrics describe (the axle
  midpoint of a differential drive, the rear-axle midpoint of a car): the map
  between the model's state and the *output state* (the same state written
  for the output point, its first entries the point's position and heading)
  and back;
- the **flatness map**: from the output point's path p(t) and its time
  derivatives up to ``flat_order`` to the output state and the
  pseudo-accelerations, and so (through the inverse model) to the torques
  that produce that motion;
- whether the dynamics are **invariant under rotations** of the plane (a
  robot on a flat floor; not one on an incline), which the terminal weight
  may exploit;
- default weights and torque limits in the robot's own units.

:class:`ControlledModel` writes this down as a Protocol; :class:`Robot` is the
frozen dataclass that implements it, and :func:`make_robot` turns any
:class:`models.ReducedModel` into one, checking what it is given.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .lagrange import ReducedModel

#: ``flatness(D) -> (output_state, vdot)``: D is the 2 x (flat_order + 1) matrix [p, p', p'', ...].
FlatnessMap = Callable[[ca.SX], tuple[ca.SX, ca.SX]]


@runtime_checkable
class ControlledModel(Protocol):
    """The interface every controller, feedforward, plant and metric relies on.

    Attributes
    ----------
    name : str
    nx, nu, nq, nv : int
        Numbers of states (nq + nv), inputs, coordinates and pseudo-velocities.
    state_labels, input_labels : tuple of str
    forward : casadi.Function
        ``(x, u) -> xdot`` (seed eq. 2.57).
    inverse : casadi.Function
        ``(x, vdot) -> u`` (seed eq. 2.56).
    angle_indices : tuple of int
        States that are angles: wrapped in metrics, moved by multiples of
        2 pi into the reference's branch by the controllers.
    position_indices : tuple of int
        The two entries of the output state that are the output point's (x, y).
    heading_index : int
        The entry of the output state that is the output point's heading; it
        equals the heading of the path's tangent along a reference.
    output_from_state, state_from_output : casadi.Function
        ``x -> x_out`` and back (nx -> nx).
    flat_order : int
        Highest path derivative the flatness map needs.
    flat_output : casadi.Function
        ``D (2 x (flat_order + 1)) -> (x_out (nx), vdot (nv))``; the heading
        of ``x_out`` lies in (-pi, pi].
    rotation_invariant : bool
        True when rotating the plane (positions and heading) maps solutions
        to solutions.
    """

    name: str
    nx: int
    nu: int
    nq: int
    nv: int
    state_labels: tuple[str, ...]
    input_labels: tuple[str, ...]
    forward: ca.Function
    inverse: ca.Function | None
    angle_indices: tuple[int, ...]
    position_indices: tuple[int, int]
    heading_index: int
    output_from_state: ca.Function
    state_from_output: ca.Function
    flat_order: int
    flat_output: ca.Function
    rotation_invariant: bool


@dataclass(frozen=True, kw_only=True)
class Robot(ReducedModel):
    """A :class:`ReducedModel` with what a controller needs to know (see :class:`ControlledModel`).

    Its attributes, besides those of :class:`ReducedModel`, follow.

    Attributes
    ----------
    angle_indices, position_indices, heading_index, output_from_state, state_from_output,
    flat_order, flat_output, rotation_invariant
        See :class:`ControlledModel`.
    output_name : str
        What the output point is ("axle midpoint", ...), for labels.
    default_Q, default_R : ndarray or None
        Weights on the state error and on u - u_ff in the robot's units,
        used when ``MPCConfig.Q`` / ``R`` are not given.
    default_torque_limit : ndarray (nu,) or None
        Bounds |u_i| <= limit_i used when ``MPCConfig.torque_limit`` is not
        given (None: unbounded).
    wheel_speeds : casadi.Function or None
        ``x -> wheel angular speeds`` (linear in x), where the robot has a
        wheel-speed limit.
    state_lower, state_upper : ndarray (nx,) or None
        Limits the robot itself imposes on its states (a car's steering
        angle), +-inf for none; every MPC enforces them as soft bounds with
        an exact penalty, together with ``MPCConfig.state_lower`` / ``state_upper``.
    """

    angle_indices: tuple[int, ...]
    position_indices: tuple[int, int] = (0, 1)
    heading_index: int = 2
    output_from_state: ca.Function
    state_from_output: ca.Function
    flat_order: int
    flat_output: ca.Function
    rotation_invariant: bool = False
    output_name: str = "output point"
    default_Q: np.ndarray | None = None
    default_R: np.ndarray | None = None
    default_torque_limit: np.ndarray | None = None
    wheel_speeds: ca.Function | None = None
    state_lower: np.ndarray | None = None
    state_upper: np.ndarray | None = None


@dataclass(frozen=True)
class ParametricRobot:
    """A robot's equations with its physical parameters an input ``p``: one Function for every value of them.

    Built by the robot's own builder on symbols (e.g. :func:`models.diff_drive_parametric`), so the
    equations are the robot's; for a plant whose parameters change from run to run (compiled once,
    given each run's values, ``values(params)``).

    Attributes
    ----------
    name : str
    nq, nx, nu : int
        Numbers of coordinates, states and inputs.
    parameter_labels : tuple of str
        The fields of the robot's parameter dataclass, in the order of ``p``.
    forward : casadi.Function
        ``(x, u, p) -> xdot`` (seed eq. 2.57).
    output_from_state, state_from_output : casadi.Function
        ``(x, p) -> x_out`` and ``(x_out, p) -> x`` (see :class:`ControlledModel`).
    """

    name: str
    nq: int
    nx: int
    nu: int
    parameter_labels: tuple[str, ...]
    forward: ca.Function
    output_from_state: ca.Function
    state_from_output: ca.Function

    def values(self, params: object) -> np.ndarray:
        """``p`` for the parameter dataclass ``params`` (its fields ``parameter_labels``, in that order)."""
        missing = [name for name in self.parameter_labels if not hasattr(params, name)]
        if missing:
            raise ValueError(f"params {params!r} has no {missing[0]!r}: {self.name} takes "
                             f"{', '.join(self.parameter_labels)}")
        return np.array([float(getattr(params, name)) for name in self.parameter_labels])


def identity_map(nx: int, name: str) -> ca.Function:
    """``x -> x`` on nx states (the output state of a robot whose coordinates describe the output point)."""
    x = ca.SX.sym("x", nx)
    return ca.Function(name, [x], [x], ["x"], ["x_out"])


def make_robot(
    model: ReducedModel,
    *,
    flatness: FlatnessMap | ca.Function,
    flat_order: int,
    angle_indices: Sequence[int],
    output_from_state: ca.Function | None = None,
    state_from_output: ca.Function | None = None,
    position_indices: Sequence[int] = (0, 1),
    heading_index: int = 2,
    rotation_invariant: bool = False,
    output_name: str = "output point",
    default_Q: ArrayLike | None = None,
    default_R: ArrayLike | None = None,
    default_torque_limit: ArrayLike | None = None,
    wheel_speeds: ca.Function | None = None,
    state_lower: ArrayLike | None = None,
    state_upper: ArrayLike | None = None,
    cls: type[Robot] = Robot,
    **extra: Any,
) -> Robot:
    """Make ``model`` controllable by declaring what the controllers need to know.

    Parameters
    ----------
    model : ReducedModel
        From :func:`models.reduce_lagrangian`; it must have an inverse model
        (as many inputs as pseudo-velocities).
    flatness : callable or casadi.Function
        ``flatness(D) -> (x_out, vdot)`` with D = [p, p', ..., p^(flat_order)]
        (2 x (flat_order + 1), CasADi SX): the output state (heading in
        (-pi, pi]) and the pseudo-accelerations of a robot whose output point
        follows p. :func:`models.diff_drive_flatness` is the differential
        drive's (its axle midpoint), reusable by any robot with the same
        kinematics.
    flat_order : int
        Highest derivative of p that ``flatness`` uses (>= 1).
    angle_indices : sequence of int
        States that are free angles (wrapped, aligned to the reference's branch).
    output_from_state, state_from_output : casadi.Function, optional
        ``x -> x_out`` and its inverse; default: the identity (the
        coordinates already describe the output point).
    position_indices, heading_index
        Where the output point's (x, y) and heading sit in x_out.
    rotation_invariant : bool
        Declare the dynamics invariant under rotations of the plane.
    output_name : str
    default_Q, default_R : array, optional
        Weights in the robot's units (nx x nx, nu x nu, or their diagonals).
    default_torque_limit : float or sequence, optional
        A bound for every input or one per input (None: unbounded).
    wheel_speeds : casadi.Function, optional
        ``x -> wheel speeds``, linear in x.
    state_lower, state_upper : array (nx,), optional
        The robot's own state limits (+-inf for none), e.g. a steering angle.
    cls : type
        A subclass of :class:`Robot` to build (``extra`` are its own fields).

    Raises
    ------
    ValueError
        On indices out of range, functions of the wrong size, an output map
        whose inverse is not its inverse, or weights of the wrong size.
    """
    if not isinstance(model, ReducedModel):
        raise TypeError(f"model must be a models.ReducedModel; got {type(model).__name__}")
    if model.inverse is None:
        raise ValueError(f"model {model.name!r} has no inverse model (nu = {model.nu} inputs for nv = {model.nv} "
                         "pseudo-velocities): a feedforward needs one input per pseudo-velocity")
    nx = model.nx
    if isinstance(flat_order, bool) or not isinstance(flat_order, (int, np.integer)) or flat_order < 1:
        raise ValueError(f"flat_order must be a positive integer; got {flat_order!r}")
    angles = _indices("angle_indices", angle_indices, nx)
    positions = _indices("position_indices", position_indices, nx)
    if len(positions) != 2:
        raise ValueError(f"position_indices must name two states (x, y); got {position_indices!r}")
    (heading,) = _indices("heading_index", [heading_index], nx)
    out_map = identity_map(nx, "output_from_state") if output_from_state is None else output_from_state
    in_map = identity_map(nx, "state_from_output") if state_from_output is None else state_from_output
    for name, f in (("output_from_state", out_map), ("state_from_output", in_map)):
        if f.n_in() != 1 or f.n_out() != 1 or f.size1_in(0) * f.size2_in(0) != nx or f.nnz_out(0) != nx:
            raise ValueError(f"{name} must be a CasADi Function x ({nx}) -> ({nx})")
    rng = np.random.default_rng(4)
    for _ in range(3):
        x = rng.uniform(-2, 2, nx)
        back = np.asarray(in_map(out_map(x))).ravel()
        if np.abs(back - x).max() > 1e-9 * (1 + np.abs(x).max()):
            raise ValueError("state_from_output is not the inverse of output_from_state "
                             f"(at x = {x}: {back})")
    D = ca.SX.sym("D", 2, int(flat_order) + 1)
    if isinstance(flatness, ca.Function):
        x_out, vdot = flatness(D)
    else:
        x_out, vdot = flatness(D)
    x_out, vdot = ca.SX(x_out), ca.SX(vdot)
    if x_out.numel() != nx or vdot.numel() != model.nv:
        raise ValueError(f"flatness must return an output state of {nx} and {model.nv} pseudo-accelerations; "
                         f"got {x_out.numel()} and {vdot.numel()}")
    flat_fn = ca.Function("flat_output", [D], [ca.reshape(x_out, nx, 1), ca.reshape(vdot, model.nv, 1)],
                          ["D"], ["x_out", "vdot"])
    Q = None if default_Q is None else square_weight("default_Q", default_Q, nx, definite=False)
    R = None if default_R is None else square_weight("default_R", default_R, model.nu, definite=True)
    limit = None if default_torque_limit is None else torque_limits("default_torque_limit",
                                                                    default_torque_limit, model.nu)
    if wheel_speeds is not None and (wheel_speeds.n_in() != 1 or wheel_speeds.nnz_in(0) != nx):
        raise ValueError(f"wheel_speeds must be a CasADi Function of the state ({nx})")
    lower = None if state_lower is None else _bound("state_lower", state_lower, nx, -1.0)
    upper = None if state_upper is None else _bound("state_upper", state_upper, nx, 1.0)
    if lower is not None and upper is not None and np.any(lower >= upper):
        raise ValueError("state_lower must lie below state_upper")
    base = {f.name: getattr(model, f.name) for f in fields(ReducedModel)}
    return cls(**base, angle_indices=angles, position_indices=(positions[0], positions[1]), heading_index=heading,
               output_from_state=out_map, state_from_output=in_map, flat_order=int(flat_order),
               flat_output=flat_fn, rotation_invariant=bool(rotation_invariant), output_name=output_name,
               default_Q=Q, default_R=R, default_torque_limit=limit, wheel_speeds=wheel_speeds,
               state_lower=lower, state_upper=upper, **extra)


def _bound(name: str, value: ArrayLike, n: int, side: float) -> np.ndarray:
    """A read-only (n,) vector of state limits without NaN (``side`` * inf: none)."""
    arr = np.array(value, dtype=float)
    if arr.shape != (n,) or np.isnan(arr).any() or np.any(arr == -side * np.inf):
        raise ValueError(f"{name} must be {n} numbers ({'+' if side > 0 else '-'}inf for none); got {value!r}")
    arr.setflags(write=False)
    return arr


def check_controlled(model: object, what: str = "model") -> Robot:
    """Return ``model`` if it implements :class:`ControlledModel`, else raise a TypeError saying what is missing."""
    if isinstance(model, Robot):
        return model
    if isinstance(model, ReducedModel):
        raise TypeError(f"{what} {model.name!r} is a ReducedModel without robot knowledge (output point, angles, "
                        "flatness map): wrap it with models.make_robot(model, flatness=..., flat_order=..., "
                        "angle_indices=...)")
    raise TypeError(f"{what} must be a models.Robot (e.g. models.diff_drive()); got {type(model).__name__}")


def check_parameters(params: object, names: dict[str, str], signed: tuple[str, ...] = (),
                     non_negative: tuple[str, ...] = ()) -> None:
    """Validate and float the fields of a frozen parameter dataclass, with errors naming the field.

    Every field must be a finite number; positive unless listed in ``signed`` (any sign) or
    ``non_negative`` (>= 0). ``names`` gives each field's meaning for the messages.
    """
    cls = type(params).__name__
    for f in fields(params):  # type: ignore[arg-type]
        value = getattr(params, f.name)
        label = f"{cls}.{f.name} ({names[f.name]})"
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            raise ValueError(f"{label} must be a number; got {value!r}")
        if not np.isfinite(value):
            raise ValueError(f"{label} must be finite; got {value!r}")
        if f.name in non_negative and value < 0:
            raise ValueError(f"{label} must be non-negative; got {value!r}")
        if f.name not in signed and f.name not in non_negative and value <= 0:
            raise ValueError(f"{label} must be positive; got {value!r}")
        object.__setattr__(params, f.name, float(value))


def square_weight(name: str, value: object, n: int, definite: bool) -> np.ndarray:
    """``value`` as a read-only symmetric n x n PSD (PD if ``definite``) matrix, or a ValueError naming ``name``.

    A vector of n entries is taken as the diagonal.
    """
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a matrix of numbers; got {value!r}") from None
    if arr.shape == (n,):
        arr = np.diag(arr)
    if arr.shape != (n, n):
        raise ValueError(f"{name} must be {n} x {n} (or its diagonal of {n}); got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    if not np.allclose(arr, arr.T, rtol=1e-12, atol=0):
        raise ValueError(f"{name} must be symmetric")
    eig = np.linalg.eigvalsh(arr)
    scale = max(1.0, float(np.abs(eig).max()))
    if definite and eig.min() <= 1e-12 * scale:
        raise ValueError(f"{name} must be positive definite; smallest eigenvalue {eig.min():.3g}")
    if eig.min() < -1e-12 * scale:
        raise ValueError(f"{name} must be positive semidefinite; smallest eigenvalue {eig.min():.3g}")
    arr.setflags(write=False)
    return arr


def torque_limits(name: str, value: object, nu: int) -> np.ndarray:
    """A scalar or one positive value per input (inf allowed) as a read-only (nu,) array."""
    if isinstance(value, bool):
        raise TypeError(f"{name} must be a number or {nu} numbers in the inputs' units; got {value!r}")
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number or {nu} numbers in the inputs' units; got {value!r}") from None
    if arr.shape == ():
        arr = np.full(nu, float(arr))
    if arr.shape != (nu,):
        raise ValueError(f"{name} must be one number or {nu} (one per input); got shape {arr.shape}")
    if np.isnan(arr).any() or np.any(arr <= 0):
        raise ValueError(f"{name} must be positive (inf: no bound); got {value!r}")
    arr.setflags(write=False)
    return arr


def _indices(name: str, value: Sequence[int], n: int) -> tuple[int, ...]:
    out = []
    for i in value:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < n:
            raise ValueError(f"{name} must be state indices in 0..{n - 1}; got {list(value)!r}")
        out.append(int(i))
    if len(set(out)) != len(out):
        raise ValueError(f"{name} must not repeat an index; got {list(value)!r}")
    return tuple(out)


__all__ = ["ControlledModel", "FlatnessMap", "ParametricRobot", "Robot", "check_controlled", "identity_map",
           "make_robot", "square_weight", "torque_limits"]

