"""Closed-loop runs: any controller against a plant, with zero-order hold between samples.

One sample k (t_k = k dt, k = 0..K-1):

1. measure: the plant state x_k is mapped to the pose of its axle midpoint
   (``plant_model.axle_from_state``), measurement noise is added to that pose
   and speeds, and the result is mapped into the controller model's
   coordinates (``controller_model.state_from_axle``). A plant whose mass
   centre sits elsewhere (another d) is therefore measured through the axle
   midpoint, as a real pose sensor would;
2. ``controller.step(y_k, t_k)`` returns the commanded torque (an exception
   raised by the controller propagates: nothing is swallowed);
3. the actuator clips the command to the plant's torque limit (counted), a
   wheel-torque disturbance is added, and the plant integrates one sample
   with that torque held (:class:`models.Plant`, CVODES by default).

Random numbers (disturbance noise, measurement noise) are drawn up front from
``numpy.random.default_rng(seed)``, so a run repeats exactly: two runs with the
same arguments give identical records except for the wall-clock solve times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from models.diffdrive import DiffDrive
from models.feedforward import sample_reference
from models.integrate import Plant, check_vector
from models.reference import Reference
from mpc.base import NU, NX, Controller, Status

#: Relative tolerance of the clip count: a command above the limit by less than
#: this (a solver's own bound tolerance, e.g. IPOPT's 1e-8) is clipped but not counted.
CLIP_TOLERANCE = 1e-6

#: Callback ``progress(done, total)`` called after every sample.
ProgressCallback = Callable[[int, int], None]


@dataclass(frozen=True)
class TorqueDisturbance:
    """Wheel-torque disturbance added to the applied torque (after the actuator limit).

    Attributes
    ----------
    step : tuple of float
        Constant torque [tau_r, tau_l] in N m added while ``start <= t < stop``.
    start, stop : float
        Window of the step in s.
    noise_std : float
        Standard deviation in N m of white torque noise on each wheel, drawn
        once per sample and held over it (0: none).
    """

    step: tuple[float, float] = (0.0, 0.0)
    start: float = 0.0
    stop: float = 0.0
    noise_std: float = 0.0

    def __post_init__(self) -> None:
        step = np.asarray(self.step, dtype=float)
        if step.shape != (NU,) or not np.all(np.isfinite(step)):
            raise ValueError(f"TorqueDisturbance.step must be two finite torques in N m; got {self.step!r}")
        object.__setattr__(self, "step", (float(step[0]), float(step[1])))
        for name in ("start", "stop"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"TorqueDisturbance.{name} must be finite; got {getattr(self, name)!r}")
        if self.stop < self.start:
            raise ValueError(f"TorqueDisturbance window must have start <= stop; got ({self.start}, {self.stop})")
        _non_negative("TorqueDisturbance.noise_std", self.noise_std)

    def sample(self, times: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Disturbance torques (K, 2) held over [t_k, t_k + dt) for ``times`` (K,)."""
        times = np.asarray(times, dtype=float)
        on = (times >= self.start) & (times < self.stop)
        out = np.outer(on, self.step)
        noise = rng.standard_normal((times.size, NU))
        return out + self.noise_std * noise


@dataclass(frozen=True)
class MeasurementNoise:
    """White Gaussian noise on the measured axle-midpoint pose and speeds.

    Attributes
    ----------
    position_std : float
        Standard deviation in m of the noise on x and y.
    heading_std : float
        Standard deviation in rad of the noise on the heading.
    speed_relative_std : float
        Standard deviation of the noise on v and omega relative to their true
        values (0.01: 1 % of the current speed and yaw rate).
    """

    position_std: float = 0.0
    heading_std: float = 0.0
    speed_relative_std: float = 0.0

    def __post_init__(self) -> None:
        for name in ("position_std", "heading_std", "speed_relative_std"):
            _non_negative(f"MeasurementNoise.{name}", getattr(self, name))

    def apply(self, axle_state: np.ndarray, standard_normal: np.ndarray) -> np.ndarray:
        """Noisy copy of ``axle_state`` (5,) given five standard normal draws."""
        scale = np.array([self.position_std, self.position_std, self.heading_std,
                          self.speed_relative_std * abs(axle_state[3]),
                          self.speed_relative_std * abs(axle_state[4])])
        return axle_state + scale * standard_normal


@dataclass(frozen=True)
class ClosedLoopRecord:
    """Everything a closed-loop run produced; arrays are read-only.

    K is the number of samples (controller calls); the state-like arrays have
    K + 1 rows (t_0 .. t_K), the input-like arrays K rows (held over
    [t_k, t_k + dt)).

    Attributes
    ----------
    controller, scenario : str
        Labels.
    dt : float
        Sample time in s.
    t : ndarray (K + 1,)
        t_k = k dt.
    state : ndarray (K + 1, 5)
        Plant states in the plant model's coordinates.
    axle : ndarray (K + 1, 5)
        Plant axle-midpoint states [x, y, phi, v, omega] (heading continuous).
    reference_axle : ndarray (K + 1, 5)
        Axle-midpoint reference [x_r, y_r, phi_r, v_r, omega_r] (heading continuous).
    reference_state : ndarray (K + 1, 5)
        Reference state in the controller model's coordinates.
    measured : ndarray (K, 5)
        What the controller was given, in its model's coordinates.
    u_command : ndarray (K, 2)
        Torques returned by the controller in N m.
    u_applied : ndarray (K, 2)
        Torques after the actuator limit (before the disturbance) in N m.
    disturbance : ndarray (K, 2)
        Disturbance torques added at the wheels in N m.
    u_feedforward : ndarray (K, 2)
        Held-sample feedforward of the controller model along the reference.
    clipped : ndarray (K,) of bool
        Samples where the actuator clipped at least one wheel (by more than
        :data:`CLIP_TOLERANCE` of the limit).
    status : tuple of Status (K,)
    solve_time : ndarray (K,)
        Wall-clock seconds of each ``step`` call.
    iterations : ndarray (K,) of int
    cost : ndarray (K,)
    torque_limit : float
        The plant's actuator limit in N m (inf: none).
    torque_bound : float
        The bound the commanded torques are checked against (the controllers'
        configured limit).
    predictions : tuple of ndarray or None
        ``x_pred`` of every step (controller coordinates) when requested.
    seed : int
    """

    controller: str
    scenario: str
    dt: float
    t: np.ndarray
    state: np.ndarray
    axle: np.ndarray
    reference_axle: np.ndarray
    reference_state: np.ndarray
    measured: np.ndarray
    u_command: np.ndarray
    u_applied: np.ndarray
    disturbance: np.ndarray
    u_feedforward: np.ndarray
    clipped: np.ndarray
    status: tuple[Status, ...]
    solve_time: np.ndarray
    iterations: np.ndarray
    cost: np.ndarray
    torque_limit: float
    torque_bound: float
    predictions: tuple[np.ndarray, ...] | None = None
    seed: int = 0

    @property
    def steps(self) -> int:
        """Number of samples K."""
        return int(self.u_command.shape[0])

    @property
    def clipped_samples(self) -> int:
        """Samples where the actuator limit clipped the command."""
        return int(np.count_nonzero(self.clipped))

    @property
    def failures(self) -> int:
        """Steps whose status is not ok (fallbacks)."""
        return sum(not s.ok for s in self.status)


def start_state(model: DiffDrive, reference: Reference, offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
                t0: float = 0.0) -> np.ndarray:
    """State of ``model`` whose axle midpoint is on the reference at ``t0``, shifted by ``offset``.

    Parameters
    ----------
    offset : (dx, dy, dphi)
        Offset of the axle-midpoint pose in m, m, rad (world frame); the speeds
        are the reference speeds.
    """
    offset_arr = check_vector("offset", offset, 3)
    axle = reference.sample([t0])[0, :NX].copy()
    axle[:3] += offset_arr
    return np.asarray(model.state_from_axle(axle)).ravel()


def sample_count(duration: float, dt: float) -> int:
    """Number of samples of length ``dt`` that fit in ``duration`` (30 s / 0.033 s -> 909)."""
    if not (math.isfinite(duration) and duration > 0 and math.isfinite(dt) and dt > 0):
        raise ValueError(f"duration and dt must be positive finite numbers; got {duration!r}, {dt!r}")
    steps = int(math.floor(duration / dt + 1e-9))
    if steps < 1:
        raise ValueError(f"duration={duration!r} s is shorter than one sample dt={dt!r} s")
    return steps


def run_closed_loop(
    controller: Controller,
    plant_model: DiffDrive,
    reference: Reference,
    steps: int,
    dt: float,
    *,
    controller_model: DiffDrive | None = None,
    x0: np.ndarray | None = None,
    plant_method: str = "cvodes",
    torque_limit: float = math.inf,
    torque_bound: float | None = None,
    disturbance: TorqueDisturbance | None = None,
    noise: MeasurementNoise | None = None,
    seed: int = 0,
    reference_mode: str = "exact",
    store_predictions: bool = False,
    reset: bool = True,
    controller_label: str | None = None,
    scenario_label: str = "",
    progress: ProgressCallback | None = None,
) -> ClosedLoopRecord:
    """Run ``controller`` against the plant for ``steps`` samples of ``dt``.

    Parameters
    ----------
    controller : Controller
        Anything with ``step(x, t) -> StepResult`` and ``reset()``.
    plant_model : DiffDrive
        The plant: the model with its own (possibly wrong) parameters.
    reference : Reference
        Axle-midpoint reference.
    steps : int
        Number of samples K (>= 1); t_k = k dt.
    dt : float
        Sample time in s; each commanded torque is held over one sample.
    controller_model : DiffDrive, optional
        Coordinates the controller measures in (default: ``plant_model``).
    x0 : array (5,), optional
        Initial plant state (default: axle midpoint on the reference at t = 0,
        :func:`start_state`).
    plant_method : {"cvodes", "rk4", "euler"}
        Integrator of :class:`models.Plant`.
    torque_limit : float
        Actuator limit in N m: applied torques are clipped to +-torque_limit.
    torque_bound : float, optional
        Bound recorded for the metrics' violation count (default: ``torque_limit``).
    disturbance : TorqueDisturbance, optional
    noise : MeasurementNoise, optional
    seed : int
        Seed of the random numbers of ``disturbance`` and ``noise``.
    reference_mode : {"exact", "book"}
        How the recorded reference state and feedforward are formed.
    store_predictions : bool
        Keep every step's ``x_pred`` in the record (for animations).
    reset : bool
        Call ``controller.reset()`` first (forget warm starts of earlier runs),
        so that a run does not depend on what the controller did before.
    controller_label, scenario_label : str
        Labels stored in the record (default: ``controller.name``).
    progress : callable, optional
        ``progress(done, total)`` after every sample.

    Returns
    -------
    ClosedLoopRecord
    """
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive integer; got {steps!r}")
    if not (isinstance(torque_limit, (int, float)) and not math.isnan(torque_limit) and torque_limit > 0):
        raise ValueError(f"torque_limit must be a positive number in N m (inf: none); got {torque_limit!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer; got {seed!r}")
    config_dt = getattr(getattr(controller, "config", None), "dt", None)
    if config_dt is not None and abs(config_dt - dt) > 1e-12 * max(1.0, dt):
        raise ValueError(f"dt={dt!r} differs from the controller's config.dt={config_dt!r}: "
                         "the controller holds each torque over its own sample time")
    controller_model = plant_model if controller_model is None else controller_model
    plant = Plant(plant_model, dt, method=plant_method)
    times = np.arange(steps + 1) * float(dt)
    x = start_state(plant_model, reference) if x0 is None else check_vector("x0", x0, NX)

    disturbance_rng, noise_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    disturbances = (np.zeros((steps, NU)) if disturbance is None
                    else disturbance.sample(times[:-1], disturbance_rng))
    noise_draws = noise_rng.standard_normal((steps, NX))

    states = np.empty((steps + 1, NX))
    measured = np.empty((steps, NX))
    u_command = np.empty((steps, NU))
    u_applied = np.empty((steps, NU))
    solve_time, cost = np.empty(steps), np.empty(steps)
    iterations = np.empty(steps, dtype=int)
    statuses: list[Status] = []
    predictions: list[np.ndarray] = []
    states[0] = x
    if reset:
        controller.reset()
    for k in range(steps):
        axle = np.asarray(plant_model.axle_from_state(x)).ravel()
        if noise is not None:
            axle = noise.apply(axle, noise_draws[k])
        y = np.asarray(controller_model.state_from_axle(axle)).ravel()
        result = controller.step(y, float(times[k]))
        u = np.asarray(result.u, dtype=float).reshape(NU)
        measured[k], u_command[k] = y, u
        u_applied[k] = np.clip(u, -torque_limit, torque_limit)
        statuses.append(result.status)
        solve_time[k], iterations[k], cost[k] = result.solve_time, result.iterations, result.cost
        if store_predictions:
            predictions.append(np.array(result.x_pred, dtype=float))
        x = plant.step(x, u_applied[k] + disturbances[k])
        states[k + 1] = x
        if progress is not None:
            progress(k + 1, steps)

    axle_states = np.asarray(plant_model.axle_from_state.map(steps + 1)(states.T)).T
    ref = sample_reference(controller_model, reference, times, mode=reference_mode, zoh_dt=float(dt))
    clipped = np.any(np.abs(u_command) > torque_limit * (1 + CLIP_TOLERANCE), axis=1)
    record = ClosedLoopRecord(
        controller=controller_label if controller_label is not None else str(getattr(controller, "name", "")),
        scenario=scenario_label, dt=float(dt), t=times, state=states, axle=axle_states,
        reference_axle=ref.axle, reference_state=ref.state, measured=measured, u_command=u_command,
        u_applied=u_applied, disturbance=disturbances, u_feedforward=ref.torque[:-1], clipped=clipped,
        status=tuple(statuses), solve_time=solve_time, iterations=iterations, cost=cost,
        torque_limit=float(torque_limit), torque_bound=float(torque_limit if torque_bound is None else torque_bound),
        predictions=tuple(predictions) if store_predictions else None, seed=int(seed),
    )
    for value in vars(record).values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    return record


def _non_negative(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a non-negative finite number; got {value!r}")
