"""Path following (MPCC): the robot follows a :class:`models.Path` and decides its own progress along it.

``PathFollowingMPC(model, path, config, solver="rti")`` is an
:class:`mpc.backends.MPCController` on a :class:`mpc.path_problem.PathFollowingProblem`
(the progress s and its speed as virtual states, the progress acceleration as
an input, the contouring and lag errors and a speed target v*(s) in the cost),
solved by the real-time iteration (``"rti"``: one Gauss-Newton QP per step,
its Riccati / active-set path) or by IPOPT (``"ipopt"``, the reference).

``path`` is a :class:`models.Path` (the speed target is then the
time-optimal profile at the controller's own torque and wheel-speed limits,
:func:`models.time_optimal`: as fast as the limits allow) or a
:class:`models.PathReference` (its path, and its timing's speed profile as a
function of s: the reference's speeds, not its clock). ``speed`` caps the target.

A step is ``step(x, t)`` as for every controller (x the robot's state). The
progress is the controller's own state: on the first step (after
:meth:`reset`, or after a step that is not the next sample) s starts at the
projection of the robot's output point on the path
(:func:`models.path_projection.project_on_path`) and s' at the robot's speed
along the tangent, the plan at the path driven at that speed; after it s and
s' are the previous plan's at the next sample (:attr:`progress`). The
measured heading is moved by multiples of 2 pi next to the plan's. The
:class:`mpc.StepResult` holds the robot's inputs and states only.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Mapping

import casadi as ca
import numpy as np

from models.path import Path
from models.path_dynamics import path_dynamics
from models.path_projection import project_on_path
from models.robot import Robot, check_controlled
from models.timing import PathReference, time_optimal

from .backends import IpoptBackend, MPCController, RTIBackend
from .backends.base import Backend
from .config import MPCConfig
from .contract import StepResult, check_state
from .options import Option, OptionTable
from .path_problem import PathFollowingProblem, speed_target_function

#: Options of the path-following problem (added to the backend's).
PATH_OPTIONS = OptionTable(
    contour_weight=Option(float, 1e4, "weight on the squared contouring error (across the path), 1/m^2"),
    lag_weight=Option(float, 1e4, "weight on the squared lag error (along the path), 1/m^2"),
    speed_weight=Option(float, 10.0, "weight on the squared error of the progress speed to the target v*(s), s^2/m^2"),
    accel_weight=Option(float, 1e-3, "weight on the squared scaled progress acceleration"),
    terminal_factor=Option(float, 10.0, "the terminal stage's state terms weigh this many times a stage's"),
    progress_accel_limit=Option(float, 2.0, "bound on |s''| of the progress in m/s^2"),
    speed_fraction=Option(float, 1.0, "the speed target is this fraction of the timing's speed profile (below 1: "
                          "torque kept free for feedback, about 1 - fraction^2 of it)"),
    start_speed=Option(float, 0.1, "least speed target in m/s from the start of an open path up to where the profile "
                       "reaches it (from rest the profile rises as sqrt(s): s' = v*(s) lets the robot stand still)"),
)


TABLE_METHODS = ("linear", "bspline")


class PathRTIBackend(RTIBackend):
    """The RTI backend with the path-following options (the path's table interpolated linearly: cheapest)."""

    options = RTIBackend.options.extend(**PATH_OPTIONS, path_table=Option(
        str, "linear", "interpolation of the path table along s (path_problem.path_table)", choices=TABLE_METHODS),
        cse=Option(bool, False, "common-subexpression elimination in the RTI's Functions (off: a build 5x faster "
                   "for 5 % more instructions per step on this problem)"))


class PathIpoptBackend(IpoptBackend):
    """The IPOPT backend with the path-following options (the path's table by cubic B-splines: smooth, as an
    interior-point method with exact Hessians needs)."""

    options = IpoptBackend.options.extend(**PATH_OPTIONS, path_table=Option(
        str, "bspline", "interpolation of the path table along s (path_problem.path_table)", choices=TABLE_METHODS))


#: Solvers of the path-following MPC.
PATH_BACKENDS: dict[str, type[Backend]] = {"rti": PathRTIBackend, "ipopt": PathIpoptBackend}
#: Grid step in s of the time law sampled for the speed target.
SPEED_SAMPLE_STEP = 2e-3


def speed_profile(reference: PathReference) -> tuple[np.ndarray, np.ndarray]:
    """(s, s') of a timed path sampled every :data:`SPEED_SAMPLE_STEP` s of its first lap (or its duration)."""
    span = reference.period if reference.period is not None else (
        reference.report.duration if reference.report is not None else None)
    if span is None:
        raise ValueError(f"reference {reference.name!r} has neither a period nor a timing report: its duration "
                         "(the span of its speed profile) is unknown")
    t = np.arange(0.0, span + SPEED_SAMPLE_STEP, SPEED_SAMPLE_STEP)
    sym = ca.SX.sym("t")
    law = reference.time_law(sym)
    both = ca.Function("law", [sym], [ca.vertcat(law, ca.jacobian(law, sym))]).map(t.size)
    s, v = np.asarray(both(t.reshape(1, -1)))
    s = np.clip(s, 0.0, reference.path.length)
    keep = np.r_[True, np.diff(s) > 1e-9]  # strictly increasing for the interpolation
    return s[keep], np.maximum(v[keep], 0.0)


class PathFollowingMPC(MPCController):
    """Model predictive contouring control along a path (see the module docstring).

    Parameters
    ----------
    model : Robot
    path : Path or PathReference
    config : MPCConfig, optional
        Its torque limits must be finite (the default's are).
    solver : {"rti", "ipopt"}
    options : mapping, optional
        The backend's options and :data:`PATH_OPTIONS` (weights, limits).
    on_failure : {"fallback", "raise"}
    speed : float, optional
        Cap on the speed target in m/s.

    Attributes
    ----------
    path : Path
    speed_target : casadi.Function
        ``s -> v*(s)``.
    progress : ndarray (2,) or None
        (s, s') the next step starts from (None: it projects the robot on the path).
    """

    needs_state = True

    def __init__(self, model: Robot, path: Path | PathReference, config: MPCConfig | None = None,
                 solver: str = "rti", options: Mapping[str, Any] | None = None, on_failure: str = "fallback",
                 speed: float | None = None) -> None:
        if solver not in PATH_BACKENDS:
            raise ValueError(f"solver={solver!r}: expected one of {tuple(PATH_BACKENDS)}")
        model = check_controlled(model)
        if isinstance(path, PathReference):
            timed: PathReference | None = path
            geometry = path.path
        elif isinstance(path, Path):
            timed, geometry = None, path
        else:
            raise TypeError(f"path must be a models.Path or a models.PathReference; got {type(path).__name__}")
        if speed is not None and (isinstance(speed, bool) or not isinstance(speed, (int, float))
                                  or not np.isfinite(speed) or speed <= 0):
            raise ValueError(f"speed must be a positive speed in m/s or None; got {speed!r}")
        backend = PATH_BACKENDS[solver]
        values = backend.options.validate(options, f"solver {solver!r}")
        config = (MPCConfig() if config is None else config)
        resolved = config.resolved(model)
        if timed is None:  # as fast as the controller's own limits allow
            wheel = resolved.wheel_speed_limit if np.isfinite(resolved.wheel_speed_limit) else None
            timed = time_optimal(geometry, model, torque_limit=resolved.torque_limit, wheel_speed_limit=wheel)
        s_grid, speeds = speed_profile(timed)
        if values["speed_fraction"] > 1.0:
            raise ValueError(f"option 'speed_fraction' must be in (0, 1]; got {values['speed_fraction']!r}")
        speeds = speeds * values["speed_fraction"]
        self.path = geometry
        # (linear: a cubic B-spline of the profile, which rises as sqrt(s) from rest, made IPOPT fail at rest)
        self.speed_target = speed_target_function(geometry, s_grid, speeds, speed, values["start_speed"])
        problem = PathFollowingProblem(model, geometry, config, self.speed_target, values["contour_weight"],
                                       values["lag_weight"], values["speed_weight"], values["accel_weight"],
                                       values["terminal_factor"], values["progress_accel_limit"],
                                       values["path_table"])
        self.solver = solver
        self.name = f"mpcc-{solver}"
        self._robot_nx, self._robot_nu = model.nx, model.nu
        self._along = path_dynamics(geometry, model).map(config.horizon + 1)
        super().__init__(backend, model, None, config, values, on_failure, owner=f"solver {solver!r}",
                         problem=problem)
        self.model = model
        self.path_problem = problem

    def reset(self) -> None:
        """Forget the warm start and the progress (the next step projects the robot on the path)."""
        super().reset()
        self.progress: np.ndarray | None = None
        self._heading: float | None = None

    def _initial_plan(self, x: np.ndarray) -> tuple[np.ndarray, float]:
        """A plan from the projection of ``x`` on the path driven at x's speed along it, as the plan of the
        previous sample (stage k + 1 holds the guess of stage k); and the path's heading there."""
        model, problem = self.model, self.problem
        n, N, dt = self._robot_nx, self.config.horizon, self.config.dt
        out = np.asarray(model.output_from_state(x)).ravel()
        i, j = model.position_indices
        h = model.heading_index
        s0 = float(project_on_path(self.path, out[[i, j]]).s[0])
        theta = float(np.asarray(self.path.tangent_angle(s0)).ravel()[0])
        v0 = _speed_along(model, out, theta)
        s = s0 + v0 * dt * np.arange(-1, N)
        jet = np.zeros((model.flat_order + 1, N + 1))
        jet[0], jet[1] = s, max(v0, 1e-4)
        states, torques = (np.asarray(a) for a in self._along(jet))
        states[h] = np.unwrap(states[h])
        ms = self.backend.transcription  # type: ignore[attr-defined]
        w = np.zeros(ms.layout.nw)
        for k in range(N + 1):
            w[ms.xi[k]] = np.r_[states[:, k], s[k], v0]
            if k < N:
                w[ms.si[k]] = np.clip(np.r_[torques[:, k], 0.0] / problem.u_scale, -1.0, 1.0)
        w[ms.xi[1][:n]] = x  # the guess of stage 0 is the measurement
        return w, float(states[h, 1])

    def _step(self, x: np.ndarray, t: float, disturbance: np.ndarray | None = None) -> StepResult:
        x, t = check_state(x, t, self._robot_nx)
        h, n = self.model.heading_index, self._robot_nx
        if self.progress is None or not self._warm(t):
            plan, self._heading = self._initial_plan(x)
            self.seed(plan, t)
            progress = plan[self.backend.transcription.xi[1][n:]]  # type: ignore[attr-defined]
        else:
            progress = self.progress
        z = np.concatenate((x, progress))  # (np.r_ costs several us per call)
        z[h] += 2 * np.pi * round(float((self._heading - x[h]) / (2 * np.pi)))
        d = None if disturbance is None else np.r_[np.asarray(disturbance, dtype=float).ravel(), 0.0]
        result = super()._step(z, t, d)
        self.progress = result.x_pred[1, n:].copy()
        self._heading = float(result.x_pred[1, h])
        return replace(result, u=result.u[:self._robot_nu], u_pred=result.u_pred[:, :self._robot_nu],
                       x_pred=result.x_pred[:, :n])

    def export_c(self, folder: Any, name: str = "wmr_mpcc") -> Any:
        """Write this controller (``solver="rti"``) as C into ``folder`` (a ``pathlib.Path`` or str) and return
        the folder (:func:`mpc.export.export_path`: the RTI's C step and this step around it; a configuration the
        C step cannot carry out is refused by name)."""
        from .export import export_path

        return export_path(self, folder, name=name)

    def errors(self, x: np.ndarray, s: float) -> tuple[float, float]:
        """(contouring, lag) errors in m of robot state ``x`` against the path's point at progress ``s``."""
        e = np.asarray(self.path_problem.contouring(np.r_[check_state(x, 0.0, self._robot_nx)[0], s, 0.0])).ravel()
        return float(e[0]), float(e[1])


def _speed_along(model: Robot, out: np.ndarray, theta: float) -> float:
    """The output point's speed along the path's tangent ``theta`` (>= 0): its state ``v`` (the output point's
    forward speed, for the robots here) times the cosine of its heading's angle to the tangent; 0 without one."""
    speed_index = [k for k, label in enumerate(model.state_labels) if label == "v"]
    v = float(out[speed_index[0]]) if speed_index else 0.0
    return max(v * float(np.cos(out[model.heading_index] - theta)), 0.0)


__all__ = ["PATH_BACKENDS", "PATH_OPTIONS", "TABLE_METHODS", "PathFollowingMPC", "PathIpoptBackend", "PathRTIBackend",
           "speed_profile"]
