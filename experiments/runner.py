"""Closed-loop runs: any controller against a plant, with zero-order hold between samples.

One sample k (t_k = k dt, k = 0..K-1):

1. measure: the sensor (:mod:`models.sensors`, bound to the plant model)
   measures the plant state x_k; every sensor sees the robot through its
   output point (``plant_model.output_from_state``: the axle midpoint of a
   differential drive, the rear-axle midpoint of a car), so a plant whose mass
   centre sits elsewhere (another d) is measured as a real sensor would. The
   default is the full output state (:class:`models.FullStateSensor`, noise
   from ``noise``). A sensor with a ``delay`` sends its readings through a
   :class:`models.MeasurementQueue`: the reading of t_j reaches the estimator
   at the first sample at or after t_j + delay (none before the first one
   arrives: a NaN reading, prediction only);
2. estimate: without an estimator the measured output state is mapped into
   the controller model's coordinates (``controller_model.state_from_output``);
   with one (:mod:`mpc.estimation`), ``estimator.update(y_k, u_{k-1}, t_k)``
   gives the state estimate and the input-disturbance estimate d_k (a late
   reading is given as ``update(y, u_{k-1}, t_k, measured_at=t_j)`` when the
   estimator's own sensor declares a delay, so it fuses the reading at t_j;
   else as a reading of now, the uncompensated loop), and the
   controller gets both (``step(x_hat, t_k, disturbance=d_k)``: offset-free
   tracking). A sensor that does not measure the whole state needs an
   estimator (a ValueError says so), except for a controller that declares
   ``needs_state = False`` (open loop), which is given the reference state;
3. ``controller.step`` returns the commanded torque (an exception
   raised by the controller propagates: nothing is swallowed);
4. the actuator clips the command to the plant's torque limit (counted), an
   input-torque disturbance is added, and the plant integrates one sample
   with that torque held (:class:`models.Plant`, CVODES by default).

Random numbers (disturbance noise, measurement noise) are drawn up front from
``numpy.random.default_rng(seed)``, so a run repeats exactly: two runs with the
same arguments give identical records except for the wall-clock solve times.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike

from models.feedforward import sample_reference
from models.integrate import Plant
from models.reference import Reference
from models.robot import Robot, check_controlled, torque_limits
from models.sensors import FullStateSensor, MeasurementQueue, Sensor
from models.timing import PathReference
from models.validation import check_vector
from mpc.contract import Controller, Status

#: Relative tolerance of the clip count: a command above the limit by less than
#: this (a solver's own bound tolerance, e.g. IPOPT's 1e-8) is clipped but not counted.
CLIP_TOLERANCE = 1e-6

#: Callback ``progress(done, total)`` called after every sample.
ProgressCallback = Callable[[int, int], None]


@dataclass(frozen=True)
class TorqueDisturbance:
    """Input-torque disturbance added to the applied torque (after the actuator limit).

    Attributes
    ----------
    step : tuple of float
        Constant torque per input (e.g. [tau_r, tau_l] in N m) added while
        ``start <= t < stop``; empty: none.
    start, stop : float
        Window of the step in s.
    noise_std : float or tuple of float
        Standard deviation of white torque noise, one for every input or one
        per input, drawn once per sample and held over it (0: none).
    """

    step: tuple[float, ...] = ()
    start: float = 0.0
    stop: float = 0.0
    noise_std: float | tuple[float, ...] = 0.0

    def __post_init__(self) -> None:
        step = np.asarray(self.step, dtype=float)
        if step.ndim != 1 or not np.all(np.isfinite(step)):
            raise ValueError(f"TorqueDisturbance.step must be finite torques, one per input; got {self.step!r}")
        object.__setattr__(self, "step", tuple(float(v) for v in step))
        for name in ("start", "stop"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"TorqueDisturbance.{name} must be finite; got {getattr(self, name)!r}")
        if self.stop < self.start:
            raise ValueError(f"TorqueDisturbance window must have start <= stop; got ({self.start}, {self.stop})")
        std = np.asarray(self.noise_std, dtype=float)
        if std.ndim > 1 or not np.all(np.isfinite(std)) or np.any(std < 0):
            raise ValueError(f"TorqueDisturbance.noise_std must be non-negative finite numbers; got {self.noise_std!r}")
        object.__setattr__(self, "noise_std", float(std) if std.ndim == 0 else tuple(float(v) for v in std))

    def sample(self, times: np.ndarray, rng: np.random.Generator, nu: int) -> np.ndarray:
        """Disturbance torques (K, nu) held over [t_k, t_k + dt) for ``times`` (K,)."""
        if self.step and len(self.step) != nu:
            raise ValueError(f"TorqueDisturbance.step has {len(self.step)} entries for a model with {nu} inputs")
        std = np.asarray(self.noise_std, dtype=float)
        if std.ndim == 1 and std.size != nu:
            raise ValueError(f"TorqueDisturbance.noise_std has {std.size} entries for a model with {nu} inputs")
        times = np.asarray(times, dtype=float)
        on = (times >= self.start) & (times < self.stop)
        out = np.outer(on, self.step if self.step else np.zeros(nu))
        noise = rng.standard_normal((times.size, nu))
        return out + std * noise


#: The full-state measurement noise of earlier versions: :class:`models.FullStateSensor` (same fields,
#: same numbers).
MeasurementNoise = FullStateSensor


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
    state : ndarray (K + 1, nx)
        Plant states in the plant model's coordinates.
    output : ndarray (K + 1, nx)
        Plant output-point states (the differential drive's axle midpoint
        [x, y, phi, v, omega]), heading continuous; also ``axle``.
    reference_output : ndarray (K + 1, nx)
        Output-point reference (heading continuous); also ``reference_axle``.
    reference_state : ndarray (K + 1, nx)
        Reference state in the controller model's coordinates.
    measured : ndarray (K, nx)
        The state the controller was given, in its model's coordinates (the
        estimate when an estimator ran).
    measurement : ndarray (K, ny) or None
        What the sensor measured at each t_k (``measurement_labels``; ``sensor`` says what it is); a
        sensor with a delay delivered it later.
    estimate_output : ndarray (K, nx) or None
        The estimate mapped to the output point (``controller_model.output_from_state``),
        comparable with ``output``; None without an estimator.
    disturbance_estimate : ndarray (K, nu) or None
        The estimator's input-disturbance estimate given to the controller.
    estimate_std : ndarray (K, nz) or None
        Square roots of the diagonal of the estimator's covariance (states, then disturbances).
    estimate_skipped : ndarray (K,) of bool or None
        Samples whose measurement the estimator skipped (not finite).
    estimator_time : ndarray (K,) or None
        Wall-clock seconds of each estimator update.
    obstacles : tuple
        The controller's constraints that have a clearance (``mpc.CircleObstacle``,
        ``mpc.HalfPlane``: ``config.constraints``), for the metrics and the figures.
    u_command : ndarray (K, nu)
        Inputs returned by the controller (N m).
    u_applied : ndarray (K, nu)
        Inputs after the actuator limit (before the disturbance).
    disturbance : ndarray (K, nu)
        Disturbance torques added to the inputs.
    u_feedforward : ndarray (K, nu)
        Held-sample feedforward of the controller model along the reference.
    clipped : ndarray (K,) of bool
        Samples where the actuator clipped at least one input (by more than
        :data:`CLIP_TOLERANCE` of the limit).
    status : tuple of Status (K,)
    solve_time : ndarray (K,)
        Wall-clock seconds of each ``step`` call.
    iterations : ndarray (K,) of int
    cost : ndarray (K,)
    torque_limit : ndarray (nu,)
        The plant's actuator limits (inf: none).
    torque_bound : ndarray (nu,)
        The bounds the commanded inputs are checked against (the controllers'
        configured limits).
    predictions : tuple of ndarray or None
        ``x_pred`` of every step (controller coordinates) when requested.
    u_drive : ndarray (K, nu) or None
        What the plant's drive applied over each sample (its mean,
        :attr:`models.Plant.last_applied`; before the disturbance): the
        applied inputs delayed, rate-limited and lagged as the drive does.
    torque_rate_bound : ndarray (nu,) or None
        The torque-rate limit in N m / s the metrics count ``u_drive``'s
        sample-to-sample changes against (None: none).
    seed : int
    position_indices : tuple of int
        Where the output point's (x, y) sit in ``output``.
    heading_index : int
        Where its heading sits.
    input_labels, state_labels : tuple of str
        Names of the inputs and states (the plant model's).
    state_lower, state_upper : ndarray (nx,) or None
        The plant robot's own state limits (a car's steering angle), checked
        by the metrics.
    output_name : str
        What the output point is ("axle midpoint", "rear-axle midpoint").
    path : models.Path or None
        The geometric path of a reference timed along one (a ``models.PathReference``), for the
        contouring and lap-time metrics; None otherwise.
    optimal_duration : float or None
        The least time of that path under the timing's limits (its ``TimingReport.optimal_duration``;
        None: not a time-optimal reference).
    """

    controller: str
    scenario: str
    dt: float
    t: np.ndarray
    state: np.ndarray
    output: np.ndarray
    reference_output: np.ndarray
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
    torque_limit: np.ndarray
    torque_bound: np.ndarray
    predictions: tuple[np.ndarray, ...] | None = None
    seed: int = 0
    position_indices: tuple[int, int] = (0, 1)
    heading_index: int = 2
    input_labels: tuple[str, ...] = ()
    state_labels: tuple[str, ...] = ()
    state_lower: np.ndarray | None = None
    state_upper: np.ndarray | None = None
    output_name: str = "axle midpoint"
    measurement: np.ndarray | None = None
    measurement_labels: tuple[str, ...] = ()
    sensor: str = "full state"
    estimator: str = "none"
    estimate_output: np.ndarray | None = None
    disturbance_estimate: np.ndarray | None = None
    estimate_std: np.ndarray | None = None
    estimate_skipped: np.ndarray | None = None
    estimator_time: np.ndarray | None = None
    obstacles: tuple = ()
    u_drive: np.ndarray | None = None
    torque_rate_bound: np.ndarray | None = None
    path: Any = None
    optimal_duration: float | None = None

    @property
    def positions(self) -> np.ndarray:
        """(K + 1, 2) output-point positions."""
        return self.output[:, list(self.position_indices)]

    @property
    def reference_positions(self) -> np.ndarray:
        """(K + 1, 2) reference positions."""
        return self.reference_output[:, list(self.position_indices)]

    @property
    def axle(self) -> np.ndarray:
        """The output-point states (the differential drive's axle midpoint)."""
        return self.output

    @property
    def reference_axle(self) -> np.ndarray:
        """The output-point reference (the differential drive's axle midpoint)."""
        return self.reference_output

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


def start_state(model: Robot, reference: Reference, offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
                t0: float = 0.0) -> np.ndarray:
    """State of ``model`` whose output point is on the reference at ``t0``, its pose shifted by ``offset``.

    Parameters
    ----------
    offset : (dx, dy, dphi)
        Offset of the output point's pose (for the differential drive the axle
        midpoint, not the mass centre) in m, m, rad (world frame); the other
        states are the reference's.
    """
    model = check_controlled(model)
    offset_arr = check_vector("offset", offset, 3)
    output = sample_reference(model, reference, [t0]).output[0].copy()
    output[[*model.position_indices, model.heading_index]] += offset_arr
    return np.asarray(model.state_from_output(output)).ravel()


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
    plant_model: Robot,
    reference: Reference,
    steps: int,
    dt: float,
    *,
    controller_model: Robot | None = None,
    x0: np.ndarray | None = None,
    plant_method: str = "cvodes",
    plant_steps: int = 1,
    torque_limit: ArrayLike = math.inf,
    torque_bound: ArrayLike | None = None,
    disturbance: TorqueDisturbance | None = None,
    noise: MeasurementNoise | None = None,
    sensor: Sensor | None = None,
    estimator: Any = None,
    estimator_label: str | None = None,
    seed: int = 0,
    reference_mode: str = "exact",
    store_predictions: bool = False,
    reset: bool = True,
    controller_label: str | None = None,
    scenario_label: str = "",
    progress: ProgressCallback | None = None,
    input_delay: float = 0.0,
    actuator_time_constant: ArrayLike | None = None,
    torque_rate_limit: ArrayLike | None = None,
    torque_rate_bound: ArrayLike | None = None,
) -> ClosedLoopRecord:
    """Run ``controller`` against the plant for ``steps`` samples of ``dt``.

    Parameters
    ----------
    controller : Controller
        Anything with ``step(x, t) -> StepResult`` and ``reset()``.
    plant_model : Robot
        The plant: the model with its own (possibly wrong) parameters.
    reference : Reference
        Path of the output point.
    steps : int
        Number of samples K (>= 1); t_k = k dt.
    dt : float
        Sample time in s; each commanded input is held over one sample.
    controller_model : Robot, optional
        Coordinates the controller measures in (default: ``plant_model``); the
        same robot (sizes) as the plant.
    x0 : array (nx,), optional
        Initial plant state (default: output point on the reference at t = 0,
        :func:`start_state`).
    plant_method : {"cvodes", "rk4", "euler"}
        Integrator of :class:`models.Plant`.
    plant_steps : int
        Substeps per sample of the explicit plant methods (RK4 with 8 matches CVODES at 1e-12 to
        below 1e-4 of every reported metric, at a third of its cost; see the campaigns).
    torque_limit : float or array (nu,)
        Actuator limits: applied inputs are clipped to +-torque_limit (inf: none).
    torque_bound : float or array (nu,), optional
        Bounds recorded for the metrics' violation count (default: ``torque_limit``).
    disturbance : TorqueDisturbance, optional
    noise : MeasurementNoise, optional
        Noise of the default full-state sensor (``FullStateSensor``); not with ``sensor``.
    sensor : Sensor, optional
        What is measured (:mod:`models.sensors`; default: the full output
        state, with ``noise``). Bound to the plant model here. With a
        ``delay`` its readings arrive late (module docstring) and an
        estimator is required.
    estimator : optional
        An estimator of :mod:`mpc.estimation` (``update(y, u_prev, t)``,
        ``reset(x0)``) on the controller's model and this sensor; with
        ``reset`` it is reset to the reference state at t = 0 (it does not
        know the start offset). Its disturbance estimate is passed to the
        controller.
    estimator_label : str, optional
        Name of the estimator in the record (default: its ``name``).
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
    input_delay, actuator_time_constant, torque_rate_limit
        The plant's drive (:class:`models.Plant`: dead time in s, first-order
        lag in s, slew-rate limit of the set point in N m / s; defaults: none).
        The disturbance is a load at the wheel, after the drive.
    torque_rate_bound : float or array (nu,), optional
        Rate limit in N m / s recorded for the metrics' count of rate
        violations (default: ``torque_rate_limit``; None: not counted).

    Returns
    -------
    ClosedLoopRecord
    """
    plant_model = check_controlled(plant_model, "plant_model")
    controller_model = plant_model if controller_model is None else check_controlled(controller_model,
                                                                                     "controller_model")
    nx, nu = plant_model.nx, plant_model.nu
    if (controller_model.nx, controller_model.nu) != (nx, nu):
        raise ValueError(f"controller_model {controller_model.name!r} (nx = {controller_model.nx}, nu = "
                         f"{controller_model.nu}) is not the plant's robot {plant_model.name!r} (nx = {nx}, nu = {nu})")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be a positive integer; got {steps!r}")
    limit = torque_limits("torque_limit", torque_limit, nu)
    bound = limit if torque_bound is None else torque_limits("torque_bound", torque_bound, nu)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer; got {seed!r}")
    config_dt = getattr(getattr(controller, "config", None), "dt", None)
    if config_dt is not None and abs(config_dt - dt) > 1e-12 * max(1.0, dt):
        raise ValueError(f"dt={dt!r} differs from the controller's config.dt={config_dt!r}: "
                         "the controller holds each torque over its own sample time")
    if noise is not None and sensor is not None:
        raise ValueError("give the measurement noise either as noise= (full-state sensor) or in sensor=, not both")
    if sensor is None:
        sensor = noise if noise is not None else FullStateSensor()
    meas = sensor.on(plant_model)
    full_state = isinstance(sensor, FullStateSensor)
    needs_state = bool(getattr(controller, "needs_state", True))
    queue = MeasurementQueue(meas) if meas.delay > 0 else None
    if queue is not None and estimator is None and needs_state:
        raise ValueError(f"the {meas.name} sensor's readings arrive {meas.delay!r} s late: give an estimator, which "
                         "fuses each at its own time and predicts it to now (mpc.ExtendedKalmanFilter or "
                         "mpc.MovingHorizonEstimator with the sensor's delay; in a scenario estimator = 'ekf')")
    # an estimator whose sensor declares a delay is told each reading's instant; one that declares none fuses
    # what arrives as a reading of now (the uncompensated loop)
    timestamps = float(getattr(getattr(estimator, "measurement", None), "delay", 0.0)) > 0
    if estimator is None and not full_state and needs_state:
        raise ValueError(f"the sensor measures only {meas.name} ({', '.join(meas.labels)}); "
                         f"{getattr(controller, 'name', 'the controller')!r} needs the whole state: give an "
                         "estimator (mpc.ExtendedKalmanFilter or mpc.MovingHorizonEstimator; in a scenario "
                         "estimator = 'ekf' or 'mhe')")
    plant = Plant(plant_model, dt, method=plant_method, steps=plant_steps, input_delay=input_delay,
                  actuator_time_constant=actuator_time_constant, torque_rate_limit=torque_rate_limit)
    rate_bound = torque_rate_limit if torque_rate_bound is None else torque_rate_bound
    rate_bound = None if rate_bound is None else torque_limits("torque_rate_bound", rate_bound, nu)
    times = np.arange(steps + 1) * float(dt)
    x = start_state(plant_model, reference) if x0 is None else check_vector("x0", x0, nx)

    disturbance_rng, noise_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    disturbances = (np.zeros((steps, nu)) if disturbance is None
                    else disturbance.sample(times[:-1], disturbance_rng, nu))
    noise_draws = noise_rng.standard_normal((steps, meas.ny))
    ref = sample_reference(controller_model, reference, times, mode=reference_mode, zoh_dt=float(dt))

    states = np.empty((steps + 1, nx))
    measured = np.empty((steps, nx))
    measurements = np.empty((steps, meas.ny))
    u_command = np.empty((steps, nu))
    u_applied = np.empty((steps, nu))
    u_drive = np.empty((steps, nu))
    solve_time, cost = np.empty(steps), np.empty(steps)
    iterations = np.empty(steps, dtype=int)
    statuses: list[Status] = []
    predictions: list[np.ndarray] = []
    estimates: list[Any] = []
    states[0] = x
    if reset:
        controller.reset()
        if estimator is not None:
            estimator.reset(ref.state[0])
    from_output = controller_model.state_from_output
    no_reading = np.full(meas.ny, np.nan)  # what the estimator is given before the first reading arrives
    for k in range(steps):
        t_k = float(times[k])
        y = meas.measure(x, noise_draws[k])
        measurements[k] = y
        measured_at = t_k
        if queue is not None:  # the reading of t_k arrives at t_k + delay: the estimator gets what has arrived
            queue.measure(t_k, x, noise_draws[k])
            arrived = queue.arrived(t_k)
            if len(arrived) > 1:
                raise RuntimeError(f"{len(arrived)} readings arrived at t = {t_k!r} (one per sample is expected "
                                   "of a constant delay)")
            y, measured_at = (arrived[0].y, arrived[0].t) if arrived else (no_reading, t_k)
        if estimator is not None:
            u_prev = u_applied[k - 1] if k > 0 else None
            est = (estimator.update(y, u_prev, t_k, measured_at=measured_at) if timestamps
                   else estimator.update(y, u_prev, t_k))
            estimates.append(est)
            x_c = est.x
            result = controller.step(x_c, t_k, disturbance=est.d)
        else:
            x_c = np.asarray(from_output(y)).ravel() if full_state and queue is None else ref.state[k]
            result = controller.step(x_c, t_k)
        u = np.asarray(result.u, dtype=float).reshape(nu)
        measured[k], u_command[k] = x_c, u
        u_applied[k] = np.clip(u, -limit, limit)
        statuses.append(result.status)
        solve_time[k], iterations[k], cost[k] = result.solve_time, result.iterations, result.cost
        if store_predictions:
            predictions.append(np.array(result.x_pred, dtype=float))
        x = plant.step(x, u_applied[k], disturbances[k])  # the ideal drive: the held u_applied + d, as before
        assert plant.last_applied is not None
        u_drive[k] = plant.last_applied.mean
        states[k + 1] = x
        if progress is not None:
            progress(k + 1, steps)

    estimated: dict[str, Any] = {}
    if estimator is not None:
        x_hat = np.array([e.x for e in estimates])
        estimated = {
            "estimator": estimator_label or str(getattr(estimator, "name", type(estimator).__name__)),
            "estimate_output": np.asarray(controller_model.output_from_state.map(steps)(x_hat.T)).T,
            "disturbance_estimate": np.array([e.d for e in estimates]),
            "estimate_std": np.sqrt(np.maximum(np.array([np.diag(e.P) for e in estimates]), 0.0)),
            "estimate_skipped": np.array([not e.updated for e in estimates]),
            "estimator_time": np.array([e.solve_time for e in estimates]),
        }
    to_output = plant_model.output_from_state
    outputs = np.asarray(to_output.map(steps + 1)(states.T)).T
    return finished_record(
        plant_model, reference, meas, limit,
        controller=controller_label if controller_label is not None else str(getattr(controller, "name", "")),
        scenario=scenario_label, dt=float(dt), t=times, state=states, output=outputs,
        reference_output=ref.output, reference_state=ref.state, measured=measured, measurement=measurements,
        u_command=u_command,
        u_applied=u_applied, disturbance=disturbances, u_feedforward=ref.torque[:-1],
        status=tuple(statuses), solve_time=solve_time, iterations=iterations, cost=cost,
        torque_bound=np.array(bound),
        predictions=tuple(predictions) if store_predictions else None, seed=int(seed), **estimated,
        u_drive=u_drive, torque_rate_bound=rate_bound,
        obstacles=tuple(c for c in getattr(getattr(controller, "config", None), "constraints", ())
                        if hasattr(c, "clearance")),
    )


def finished_record(plant_model: Robot, reference: Reference, bound_sensor: Any, torque_limit: np.ndarray,
                    **loop: Any) -> ClosedLoopRecord:
    """The record of a finished closed loop (this module's, or one run elsewhere, e.g. in C).

    ``loop``: the :class:`ClosedLoopRecord` fields the loop produced (its arrays, labels of the run, the
    estimator's fields); added here: the samples whose command exceeded ``torque_limit`` (``clipped``), the
    limit, the plant's labels and bounds, the labels of ``bound_sensor`` (the sensor bound to the plant), the
    reference's path and least time when it is a path's timing. Every array of the record is read-only.
    """
    path_timing = reference if isinstance(reference, PathReference) else None
    record = ClosedLoopRecord(
        **loop, clipped=np.any(np.abs(loop["u_command"]) > torque_limit * (1 + CLIP_TOLERANCE), axis=1),
        torque_limit=np.array(torque_limit), position_indices=plant_model.position_indices,
        heading_index=plant_model.heading_index, input_labels=plant_model.input_labels,
        state_labels=plant_model.state_labels, state_lower=plant_model.state_lower,
        state_upper=plant_model.state_upper, output_name=plant_model.output_name,
        measurement_labels=bound_sensor.labels, sensor=bound_sensor.name,
        path=None if path_timing is None else path_timing.path,
        optimal_duration=(None if path_timing is None or path_timing.report is None
                          else path_timing.report.optimal_duration),
    )
    for value in vars(record).values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    return record


def _non_negative(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a non-negative finite number; got {value!r}")
