"""Named closed-loop scenarios and the controllers they are run with.

A :class:`Scenario` is a frozen description of one experiment: the robot
(:data:`ROBOTS`: ``diff_drive`` or ``car``), reference, sample time and
duration, the controller's model and the plant's (possibly different)
parameters, initial offset, actuator limit, disturbances, measurement noise
and the seed. The built-in ones (:data:`SCENARIOS`; :func:`scenarios_of` a
robot's) each say what they are in their ``description`` (``python -m
experiments compare --help`` and the documentation list them): for the
differential drive the figure-eight from the reference (``nominal``) or off it
(``offset``, the start of all others), with a wrong model (``mismatch``), a
torque disturbance, measurement noise (``noise``, ``pose_noise``), late pose
readings (``late_odometry``), a torque
limit below what the reference needs (``saturation``), a disc on the path
(``obstacle``), the drive's dead time, lag and rate limit (``delay``,
``actuator_lag``, ``rate_limit``) and the warehouse route (``route_timed``,
``route_follow``); for the car (``robot="car"``) the ``car_*`` ones (``car_route_follow`` its path
following).

Sensing and estimation: ``sensor`` names what is measured (:data:`SENSORS`:
the full output state, the pose, wheel encoders, or pose and encoders) with
the ``noise_*`` standard deviations, ``estimator`` the estimator between
sensor and controller (:data:`ESTIMATORS`), ``estimator_options`` its keyword
arguments (noise settings, ``horizon`` of the MHE), and ``compare_estimators``
the estimators the default comparison adds as rows (``nmpc+ekf``) for the
MPCs: the built-in ``mismatch``, ``disturbance`` and ``noise`` add the EKF,
``pose_noise`` the MHE.

The drive (``input_delay``, ``actuator_time_constant``, ``torque_rate_limit``) is the plant's and,
compensated, the controllers' (:class:`mpc.MPCConfig`): the comparison runs the MPCs with the
compensation (rows ``nmpc``) and without (rows ``nmpc-uncompensated``, :data:`UNCOMPENSATED`). So
does a ``measurement_delay``, whose compensation is the estimator's (it knows the delay or not).

Scenarios can also be written in TOML (:func:`load_scenarios`, keys in
:data:`SCENARIO_KEYS`).
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from models.actuation import Drive
from models.car import CarParams
from models.diffdrive import DiffDriveParams
from models.feedforward import sample_reference
from models.integrate import PLANT_METHODS
from models.reference import REFERENCES, Reference, figure_eight
from models.robot import Robot, torque_limits
from models.sensors import Sensor
from mpc import Controller, MPCConfig
from mpc.estimation.checks import delay_samples
from mpc.registry import CONTROLLERS as REGISTRY
from mpc.registry import ControllerSpec

from .obstacles import disc_beside_the_path, obstacle_from
from .robots import ROBOTS
from .routes import check_route, route_reference
from .runner import ClosedLoopRecord, ProgressCallback, TorqueDisturbance, run_closed_loop, sample_count, start_state
from .sensing import ESTIMATOR_OPTIONS, ESTIMATORS, MHE_HORIZON, SENSORS, scenario_estimator, scenario_sensor

#: Controller names of the registry (:data:`mpc.registry.CONTROLLERS`), accepted by the CLI.
CONTROLLERS = tuple(REGISTRY)

OFFSET = (0.05, -0.05, 0.2)
#: Suffix of the row of a controller run without the drive's compensation (``nmpc-uncompensated``).
UNCOMPENSATED = "-uncompensated"
#: Duration in s of the route scenarios (the route's time-optimal timing at 80 % of the limit: 20.5 s).
ROUTE_DURATION = 21.0


@dataclass(frozen=True)
class Scenario:
    """One closed-loop experiment.

    Attributes
    ----------
    name : str
        Label (used in file names).
    description : str
    robot : str
        A key of :data:`ROBOTS` (``"diff_drive"`` or ``"car"``).
    reference : str or Reference
        Path of the robot's output point: a name of :data:`models.REFERENCES`
        (built with ``reference_options``) or a :class:`models.Reference`.
    reference_options : dict
        Keyword arguments of the named reference (e.g. ``{"radius": 0.4}``).
    dt : float
        Sample time in s (controllers and plant).
    duration : float
        Length of the run in s (30 s at 0.033 s: 909 samples).
    coordinates : str or None
        Coordinates of the controller's model, for robots that have a choice
        (the differential drive: "mass" (default) or "geometric").
    model : DiffDriveParams, CarParams or None
        Parameters the controllers know (None: the robot's defaults).
    plant : same type or None
        Parameters of the simulated robot (None: the same as ``model``).
    plant_method : {"cvodes", "rk4", "euler"}
        Plant integrator.
    initial_offset : (dx, dy, dphi)
        Offset of the initial pose of the output point (axle midpoint,
        rear-axle midpoint) from the reference, m, m, rad.
    torque_limit : float or tuple of float
        Actuator limit in N m, one for all inputs or one per input (inf:
        none). When finite the controllers get the same bound unless ``mpc``
        says otherwise.
    disturbance_step : tuple of float
        Step torque on each input ([right, left] wheel) as a fraction of that
        input's peak feedforward torque, active for ``disturbance_window``.
    disturbance_window : (float, float)
        Start and stop of the step in s.
    disturbance_noise : float
        Standard deviation of white torque noise on each input as a fraction
        of that input's peak feedforward torque.
    noise_position, noise_heading : float
        Measurement noise standard deviations in m and rad.
    noise_speed : float
        Measurement noise on v and omega, relative to their values (full-state sensor).
    sensor : str
        What is measured, one of :data:`SENSORS`: ``"full"`` (the output
        point's whole state: pose and speeds), ``"pose"`` (its x, y and
        heading), ``"encoders"`` (wheel speeds from encoder counts over a
        sample) or ``"pose+encoders"``. Every sensor but ``"full"`` needs an
        estimator.
    encoder_counts : int
        Encoder counts per wheel revolution.
    measurement_delay : float
        Seconds (>= 0) from the instant measured to the reading's arrival (the sensor's ``delay``):
        compensated, the estimator knows it and fuses each reading at its instant; not (rows
        ``-uncompensated``), it fuses what arrives as a reading of now. Needs an estimator.
    estimator : str
        One of :data:`ESTIMATORS`: ``"none"`` (the controller gets the
        measured state), ``"ekf"`` or ``"mhe"`` (:mod:`mpc.estimation`, on
        the controller's model, with an input-disturbance estimate passed to
        the controller: offset-free tracking).
    estimator_options : dict
        Keyword arguments of the estimator (e.g. ``process_std``,
        ``disturbance_std``, ``horizon`` for the MHE).
    compare_estimators : tuple of str
        Estimators the default comparison runs the MPCs with besides
        ``estimator`` (rows ``nmpc+ekf``).
    obstacles : tuple
        Obstacles and walls every MPC must respect (``mpc.CircleObstacle``,
        ``mpc.HalfPlane``, or their keyword arguments as dicts: ``center``,
        ``radius``, ``robot_radius`` for a disc; ``normal``, ``offset``,
        ``robot_radius`` for a wall); added to the controllers'
        ``MPCConfig.constraints`` and scored by the metrics.
    seed : int
    mpc : MPCConfig or None
        The controllers' configuration (None: ``MPCConfig(dt=dt)`` with
        ``torque_limit`` when finite). Its ``dt`` must equal ``dt``.
    input_delay, actuator_time_constant : float
        The plant drive's dead time (s, >= 0) and first-order lag (s, > 0, one or per input; None: none).
    torque_rate_limit : float, tuple of float or None
        N m / s (> 0, one or per input): the controllers' limit when compensated, the bound of the
        metric ``rate_violations``, and with ``drive_slews`` the plant drive's own slew limit.
    drive_slews : bool
        True: the plant's drive itself limits the torque rate to ``torque_rate_limit``; False (the
        default): the drive applies what is commanded (the limit is the controllers' and the metric's).
    route : str, path-like, models.Path or None
        A geometric path replacing ``reference`` (:mod:`experiments.routes`): a built-in path's
        name, a waypoint CSV file or a ``models.Path``.
    route_options : dict
        The path's options (``closed``, ``smoothing``).
    timing : str
        ``"time_optimal"`` (``models.time_optimal`` with ``timing_options``) or ``"speed"``.
    timing_options : dict
        Keyword arguments of ``models.time_optimal`` (``margin``, ``torque_limit``, ...).
    speed : float or None
        Cruising speed in m/s of ``timing = "speed"``.
    path_following : bool
        The default comparison also runs the path-following controllers on it (a route needed).
    """

    name: str
    description: str = ""
    robot: str = "diff_drive"
    reference: str | Reference = "figure_eight"
    reference_options: dict[str, Any] = field(default_factory=dict)
    dt: float = 0.033
    duration: float = 30.0
    coordinates: str | None = None
    model: Any = None
    plant: Any = None
    plant_method: str = "cvodes"
    initial_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_limit: float | tuple[float, ...] = math.inf
    disturbance_step: tuple[float, ...] = (0.0, 0.0)
    disturbance_window: tuple[float, float] = (0.0, 0.0)
    disturbance_noise: float = 0.0
    noise_position: float = 0.0
    noise_heading: float = 0.0
    noise_speed: float = 0.0
    sensor: str = "full"
    encoder_counts: int = 2048
    measurement_delay: float = 0.0
    estimator: str = "none"
    estimator_options: dict[str, Any] = field(default_factory=dict)
    compare_estimators: tuple[str, ...] = ()
    obstacles: tuple = ()
    seed: int = 0
    mpc: MPCConfig | None = None
    input_delay: float = 0.0
    actuator_time_constant: float | tuple[float, ...] | None = None
    torque_rate_limit: float | tuple[float, ...] | None = None
    drive_slews: bool = False
    route: Any = None
    route_options: dict[str, Any] = field(default_factory=dict)
    timing: str = "time_optimal"
    timing_options: dict[str, Any] = field(default_factory=dict)
    speed: float | None = None
    path_following: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or not self.name.replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"Scenario.name must be a non-empty word (letters, digits, _ or -); got {self.name!r}")
        if isinstance(self.reference, str) and self.reference not in REFERENCES:
            raise ValueError(f"Scenario.reference={self.reference!r}: expected one of {sorted(REFERENCES)} "
                             "or a models.Reference")
        if not isinstance(self.reference, (str, Reference)):
            raise ValueError(f"Scenario.reference must be a name or a models.Reference; got {self.reference!r}")
        if not isinstance(self.reference_options, dict):
            raise ValueError(f"Scenario.reference_options must be a dict of keyword arguments; "
                             f"got {self.reference_options!r}")
        if isinstance(self.reference, Reference):
            if self.reference_options:
                raise ValueError(f"Scenario.reference_options={self.reference_options!r} apply to a named "
                                 "reference; this reference is a models.Reference, built already")
        else:  # the names the reference takes (its values are checked by path(), which builds it)
            parameters = inspect.signature(REFERENCES[self.reference]).parameters
            if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
                unknown = sorted(set(self.reference_options) - set(parameters))
                if unknown:
                    raise ValueError(f"Scenario.reference_options: unknown key(s) {unknown} for reference "
                                     f"{self.reference!r}; valid: {', '.join(parameters)}")
        for key in ("duration", "dt"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not (math.isfinite(value) and value > 0):
                raise ValueError(f"Scenario.{key} must be a positive number of seconds; got {value!r}")
        sample_count(self.duration, self.dt)  # at least one sample
        if self.robot not in ROBOTS:
            raise ValueError(f"Scenario.robot={self.robot!r}: expected one of {tuple(ROBOTS)}")
        kind = ROBOTS[self.robot]
        if self.coordinates is not None and self.coordinates not in kind.coordinates:
            choices = kind.coordinates or f"none (the {self.robot} has one set of coordinates)"
            raise ValueError(f"Scenario.coordinates={self.coordinates!r}: expected one of {choices}")
        if self.model is None:
            object.__setattr__(self, "model", kind.params())
        for name in ("model", "plant"):
            value = getattr(self, name)
            if not (isinstance(value, kind.params) or (name == "plant" and value is None)):
                raise ValueError(f"Scenario.{name} must be a {kind.params.__name__} for robot {self.robot!r}; "
                                 f"got {value!r}")
        if self.plant_method not in PLANT_METHODS:
            raise ValueError(f"Scenario.plant_method={self.plant_method!r}: expected one of {PLANT_METHODS}")
        object.__setattr__(self, "initial_offset", _floats("initial_offset", self.initial_offset, 3))
        object.__setattr__(self, "disturbance_step", _floats("disturbance_step", self.disturbance_step,
                                                             len(np.atleast_1d(self.disturbance_step))))
        object.__setattr__(self, "disturbance_window", _floats("disturbance_window", self.disturbance_window, 2))
        limit = torque_limits("Scenario.torque_limit", self.torque_limit, np.size(self.torque_limit))
        object.__setattr__(self, "torque_limit",
                           float(limit[0]) if np.ndim(self.torque_limit) == 0 else tuple(float(v) for v in limit))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"Scenario.seed must be an integer; got {self.seed!r}")
        if self.mpc is not None:
            if not isinstance(self.mpc, MPCConfig):
                raise ValueError(f"Scenario.mpc must be an MPCConfig or None; got {type(self.mpc).__name__}")
            if self.mpc.dt != self.dt:
                raise ValueError(f"Scenario.mpc.dt={self.mpc.dt!r} differs from Scenario.dt={self.dt!r}")
        if self.sensor not in SENSORS:
            raise ValueError(f"Scenario.sensor={self.sensor!r}: expected one of {SENSORS}")
        if isinstance(self.encoder_counts, bool) or not isinstance(self.encoder_counts, int) \
                or self.encoder_counts < 1:
            raise ValueError(f"Scenario.encoder_counts must be a positive integer; got {self.encoder_counts!r}")
        if isinstance(self.compare_estimators, str):
            raise ValueError(f"Scenario.compare_estimators must be a list of names; got {self.compare_estimators!r}")
        object.__setattr__(self, "compare_estimators", tuple(self.compare_estimators))
        object.__setattr__(self, "obstacles", tuple(obstacle_from(o) for o in self.obstacles))
        for name in (self.estimator, *self.compare_estimators):
            if name not in ESTIMATORS:
                raise ValueError(f"Scenario estimator {name!r}: expected one of {ESTIMATORS}")
        if not isinstance(self.estimator_options, dict):
            raise ValueError(f"Scenario.estimator_options must be a dict of keyword arguments; "
                             f"got {self.estimator_options!r}")
        unknown = sorted(set(self.estimator_options) - set(ESTIMATOR_OPTIONS))
        if unknown:
            raise ValueError(f"Scenario.estimator_options: unknown key(s) {unknown}; valid: "
                             f"{', '.join(ESTIMATOR_OPTIONS)}")
        self._check_drive()
        self._check_measurement_delay()
        check_route(self.route, self.route_options, self.timing, self.timing_options, self.speed)
        if self.path_following and self.route is None:
            raise ValueError("Scenario.path_following needs a route (a path to follow)")
        # the noise models validate their own numbers
        self.torque_disturbance(np.ones(len(self.disturbance_step)))
        self.sensor_spec()
        if "encoders" in self.sensor and ROBOTS[self.robot].build(self.model, self.coordinates).wheel_speeds is None:
            raise ValueError(f"Scenario.sensor={self.sensor!r} needs wheel speeds; robot {self.robot!r} declares none")

    def _check_drive(self) -> None:
        """The drive's fields, checked by the drive itself (the messages name the field)."""
        if not isinstance(self.drive_slews, bool):
            raise ValueError(f"Scenario.drive_slews must be true or false; got {self.drive_slews!r}")
        for name in ("actuator_time_constant", "torque_rate_limit"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(value))
        if self.drive_slews and self.torque_rate_limit is None:
            raise ValueError("Scenario.drive_slews needs a torque_rate_limit")
        try:
            Drive(len(self.disturbance_step), self.dt, input_delay=self.input_delay,
                  actuator_time_constant=self.actuator_time_constant, torque_rate_limit=self.torque_rate_limit)
        except ValueError as err:
            raise ValueError(f"Scenario.{err}") from None
        self.mpc_config(compensated=True)  # MPCConfig's own checks: a delay longer than the horizon, say

    def _check_measurement_delay(self) -> None:
        delay = self.measurement_delay
        if isinstance(delay, bool) or not isinstance(delay, (int, float)) or not math.isfinite(delay) or delay < 0:
            raise ValueError(f"Scenario.measurement_delay must be a non-negative finite number of seconds; got "
                             f"{delay!r}")
        estimators = (self.estimator, *self.compare_estimators)
        if delay > 0 and "none" in estimators:
            raise ValueError(f"Scenario.measurement_delay={delay!r}: late readings need an estimator (estimator = "
                             "'ekf' or 'mhe'), which fuses each at its own time")
        horizon = self.estimator_options.get("horizon", MHE_HORIZON)
        if "mhe" in estimators and isinstance(horizon, int) and delay_samples(delay, self.dt) > horizon - 1:
            raise ValueError(f"Scenario.measurement_delay={delay!r} s is {delay_samples(delay, self.dt)} samples: "
                             f"more than the MHE's window of {horizon} samples holds (horizon - 1)")

    @property
    def has_drive(self) -> bool:
        """True when the plant has a drive to compensate (a delay, a lag or a rate limit)."""
        return self.input_delay > 0 or self.actuator_time_constant is not None or self.torque_rate_limit is not None

    @property
    def compensations(self) -> tuple[bool, ...]:
        """The compensations the comparison runs: (True, False) with a drive or late readings, else (True,)."""
        return (True, False) if self.has_drive or self.measurement_delay > 0 else (True,)

    def plant_drive(self) -> dict[str, Any]:
        """Keyword arguments of :func:`experiments.runner.run_closed_loop` for the plant's drive."""
        return {"input_delay": self.input_delay, "actuator_time_constant": self.actuator_time_constant,
                "torque_rate_limit": self.torque_rate_limit if self.drive_slews else None,
                "torque_rate_bound": self.torque_rate_limit}

    # ------------------------------------------------------------ derived objects
    def path(self) -> Reference:
        """The reference as a :class:`models.Reference` (a route's: its timed ``models.PathReference``)."""
        if self.route is not None:
            return route_reference(self.route, self.route_options, ROBOTS[self.robot].build, self.model,
                                   self.coordinates, self.timing, self.timing_options, self.speed,
                                   self.torque_limit)
        if isinstance(self.reference, Reference):
            return self.reference
        try:  # built and evaluated at t = 0, so that a bad value is an error here, not in a run
            reference = REFERENCES[self.reference](**self.reference_options)
            start = reference.sample([0.0])
        except (TypeError, ValueError) as err:
            raise ValueError(f"reference_options {dict(self.reference_options)} do not fit "
                             f"reference {self.reference!r}: {err}") from err
        if not np.all(np.isfinite(start)):
            raise ValueError(f"reference_options {dict(self.reference_options)} do not fit reference "
                             f"{self.reference!r}: at t = 0 its tangent kinematics {start[0]} are not all finite "
                             "(does the path stand still there?)")
        return reference

    def controller_model(self) -> Robot:
        """The model the controllers are built on."""
        return ROBOTS[self.robot].build(self.model, self.coordinates)

    def plant_model(self) -> Robot:
        """The simulated robot (its own parameters)."""
        return ROBOTS[self.robot].build(self.model if self.plant is None else self.plant, self.coordinates)

    def base_mpc_config(self) -> MPCConfig:
        """The controllers' configuration without the scenario's obstacles (``mpc``, or the default)."""
        if self.mpc is not None:
            return self.mpc
        if np.all(np.isfinite(self.torque_limit)):
            return MPCConfig(dt=self.dt, torque_limit=self.torque_limit)
        return MPCConfig(dt=self.dt)

    def mpc_config(self, compensated: bool = True) -> MPCConfig:
        """The controllers' configuration, the scenario's obstacles added to its constraints; ``compensated``:
        with the scenario's drive (its delay, lag and rate limit, where set)."""
        config = self.base_mpc_config()
        if compensated:
            drive = {name: getattr(self, name) for name in ("actuator_time_constant", "torque_rate_limit")
                     if getattr(self, name) is not None}
            if self.input_delay > 0:
                drive["input_delay"] = self.input_delay
            if drive:
                config = replace(config, **drive)
        if self.obstacles:
            config = replace(config, constraints=(*config.constraints, *self.obstacles))
        return config

    def steps(self, duration: float | None = None) -> int:
        """Number of samples for ``duration`` (default: the scenario's)."""
        return sample_count(self.duration if duration is None else duration, self.dt)

    def peak_feedforward(self) -> np.ndarray:
        """Largest |feedforward torque| of each input in N m along the reference over the scenario's duration."""
        times = np.arange(self.steps() + 1) * self.dt
        return np.abs(sample_reference(self.controller_model(), self.path(), times).torque).max(axis=0)

    def torque_disturbance(self, peak_torque: np.ndarray) -> TorqueDisturbance | None:
        """The input-torque disturbance for each input's peak feedforward torque (None when there is none)."""
        start, stop = self.disturbance_window
        peak = np.asarray(peak_torque, dtype=float)
        if len(self.disturbance_step) != peak.size:
            raise ValueError(f"Scenario.disturbance_step has {len(self.disturbance_step)} entries; the robot "
                             f"{self.robot!r} has {peak.size} inputs")
        if not any(self.disturbance_step) and self.disturbance_noise == 0:
            return None
        return TorqueDisturbance(step=tuple(peak * np.asarray(self.disturbance_step)), start=start, stop=stop,
                                 noise_std=tuple(peak * self.disturbance_noise))

    def sensor_spec(self, assumed: bool = False, compensated: bool = True) -> Sensor:
        """The sensor (:mod:`models.sensors`) with the scenario's noise and ``measurement_delay``.

        ``assumed``: the sensor as an estimator models it (:func:`experiments.sensing.scenario_sensor`:
        an exact channel gets a small noise), with the delay when ``compensated``, else without.
        """
        delay = self.measurement_delay if compensated or not assumed else 0.0
        return scenario_sensor(self.sensor, (self.noise_position, self.noise_heading, self.noise_speed),
                               self.encoder_counts, self.dt, delay, assumed)

    def make_estimator(self, kind: str | None = None, compensated: bool = True) -> Any:
        """A fresh estimator ``kind`` (default: the scenario's) on the controller's model, or None for "none";
        ``compensated``: it knows the sensor's delay (it fuses late readings at their instants)."""
        kind = self.estimator if kind is None else kind
        if kind == "none":
            return None
        model, config = self.controller_model(), self.mpc_config()
        x0 = sample_reference(model, self.path(), [0.0]).state[0]
        return scenario_estimator(kind, model, self.sensor_spec(assumed=True, compensated=compensated), self.dt,
                                  x0, config.integrator, config.integrator_steps, self.estimator_options)


def _floats(name: str, value: Any, n: int) -> tuple[float, ...]:
    arr = np.asarray(value, dtype=float) if not isinstance(value, str) else np.array([])
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"Scenario.{name} must be {n} finite numbers; got {value!r}")
    return tuple(float(v) for v in arr)


#: Estimator options of the scenarios whose plant is the model: no disturbance is estimated (with one, the
#: disturbance, seen only through the noisy pose, shakes the robot: see the README).
EXACT_MODEL = {"disturbance": False}

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("nominal", "plant = model, start on the reference"),
        Scenario("offset", "start offset by (+0.05 m, -0.05 m, +0.2 rad)", initial_offset=OFFSET),
        Scenario("mismatch", "plant m and J x 1.2, d = 0.015 m; offset start", initial_offset=OFFSET,
                 plant=DiffDriveParams(m=0.75 * 1.2, J=0.001 * 1.2, d=0.015), compare_estimators=("ekf",)),
        Scenario("disturbance", "20 % peak-torque step on the right wheel for 10-15 s + white torque noise; "
                 "offset start", initial_offset=OFFSET, disturbance_step=(0.2, 0.0),
                 disturbance_window=(10.0, 15.0), disturbance_noise=0.05, compare_estimators=("ekf",)),
        Scenario("noise", "measurement noise 2 mm, 0.01 rad, 1 % on speeds; offset start", initial_offset=OFFSET,
                 noise_position=2e-3, noise_heading=0.01, noise_speed=0.01, compare_estimators=("ekf",),
                 estimator_options=EXACT_MODEL),
        Scenario("pose_noise", "only the axle-midpoint pose is measured, 2 mm and 0.01 rad noise; EKF; "
                 "offset start", initial_offset=OFFSET, sensor="pose", noise_position=2e-3, noise_heading=0.01,
                 estimator="ekf", compare_estimators=("mhe",), estimator_options=EXACT_MODEL),
        Scenario("late_odometry", "as pose_noise, but each pose reading arrives 1 sample (33 ms) late; EKF; "
                 "offset start", initial_offset=OFFSET, sensor="pose", noise_position=2e-3, noise_heading=0.01,
                 measurement_delay=0.033, estimator="ekf", estimator_options=EXACT_MODEL),
        Scenario("saturation", "torque limit 1.0e-3 N m (peak feedforward 1.26e-3 N m); offset start",
                 initial_offset=OFFSET, torque_limit=1.0e-3),
        Scenario("obstacle", "a disc of 5 cm (plus 5 cm of robot radius) 3 cm beside the path at t = 8 s; "
                 "offset start", initial_offset=OFFSET,
                 obstacles=(disc_beside_the_path(figure_eight(), 8.0, 0.03, 0.05, 0.05),)),
        Scenario("delay", "the drive acts 2 samples (66 ms) after the command; offset start", initial_offset=OFFSET,
                 input_delay=2 * 0.033),
        Scenario("actuator_lag", "the applied torque lags the command, time constant 2 samples (66 ms); offset "
                 "start", initial_offset=OFFSET, actuator_time_constant=2 * 0.033),
        Scenario("rate_limit", "torque rate at most 0.02 N m/s (6.6e-4 N m per sample), below what the offset "
                 "start asks for; offset start", initial_offset=OFFSET, torque_rate_limit=0.02),
        Scenario("route_timed", "the warehouse route timed by time_optimal at 80 % of the 5 mN m limit; "
                 "offset start", initial_offset=OFFSET, route="warehouse_route", timing_options={"margin": 0.2},
                 torque_limit=5e-3, duration=ROUTE_DURATION),
        Scenario("route_follow", "path following on the warehouse route with the full 5 mN m limit, against "
                 "tracking its time-optimal timing at that limit; offset start", initial_offset=OFFSET,
                 route="warehouse_route", torque_limit=5e-3, duration=ROUTE_DURATION, path_following=True),
        Scenario("car_nominal", "car: plant = model, start on the reference", robot="car"),
        Scenario("car_offset", "car: rear-axle pose offset by (+0.05 m, -0.05 m, +0.2 rad)", robot="car",
                 initial_offset=OFFSET),
        Scenario("car_mismatch", "car: plant m and J x 1.2, mass centre b = 0.035 m (0.025); offset start",
                 robot="car", initial_offset=OFFSET, plant=CarParams(m=0.75 * 1.2, J=0.001 * 1.2, b=0.035)),
        Scenario("car_saturation", "car: drive torque limit 1.4e-3 N m (peak feedforward 1.61e-3 N m); "
                 "offset start", robot="car", initial_offset=OFFSET, torque_limit=(1.4e-3, 2.5e-4)),
        Scenario("car_route", "car: one lap of the race loop timed by time_optimal at 80 % of its limits; offset "
                 "start", robot="car", initial_offset=OFFSET, route="race_loop", timing_options={"margin": 0.2},
                 duration=14.5),
        Scenario("car_route_follow", "car: path following on the race loop with the full limits, against tracking "
                 "its time-optimal timing at those limits (12.4 s a lap); offset start", robot="car",
                 initial_offset=OFFSET, route="race_loop", duration=14.5, path_following=True),
    )
}


def scenarios_of(robot: str) -> dict[str, Scenario]:
    """The built-in scenarios of ``robot`` (a key of :data:`ROBOTS`)."""
    if robot not in ROBOTS:
        raise ValueError(f"robot={robot!r}: expected one of {tuple(ROBOTS)}")
    return {name: s for name, s in SCENARIOS.items() if s.robot == robot}


def run_scenario(
    scenario: Scenario,
    controller: str | Controller,
    *,
    nmpc_solver: str = "ipopt",
    duration: float | None = None,
    store_predictions: bool = False,
    label: str | None = None,
    progress: ProgressCallback | None = None,
    estimator: str | None = None,
    compensated: bool = True,
) -> ClosedLoopRecord:
    """Run one controller on one scenario.

    Parameters
    ----------
    scenario : Scenario
    controller : str, ControllerSpec or Controller
        A name of :data:`CONTROLLERS` or a :class:`mpc.registry.ControllerSpec` (built on the
        scenario's model, reference and :meth:`Scenario.mpc_config`), or a ready controller.
    nmpc_solver : str
        Solver of a controller given by name that takes one (``nmpc``: :data:`mpc.nonlinear.SOLVERS`).
    duration : float, optional
        Shorter (or longer) run than the scenario's, in s.
    store_predictions : bool
        Keep each step's predicted states (for animations).
    label : str, optional
        Controller label in the record (default: the name given, or the
        controller's ``name``).
    progress : callable, optional
        ``progress(done, total)``.
    estimator : str, optional
        One of :data:`ESTIMATORS` instead of the scenario's own. A controller
        that does not use the state (``needs_state = False``: open loop) runs
        without one.
    compensated : bool
        Build a controller given by name with the scenario's drive in its
        configuration (:meth:`Scenario.mpc_config`), and the estimator with the
        sensor's delay (:meth:`Scenario.make_estimator`); False: without.
    """
    reference = scenario.path()
    model = scenario.controller_model()
    config = scenario.mpc_config(compensated)
    if isinstance(controller, str):
        label = controller if label is None else label
        controller = ControllerSpec(controller).with_solver(nmpc_solver).build(model, reference, config)
    elif isinstance(controller, ControllerSpec):
        label = controller.name if label is None else label
        controller = controller.build(model, reference, config)
    else:
        check_robot(controller, model, scenario)
        if label is None:
            label = str(getattr(controller, "name", type(controller).__name__))
    plant_model = scenario.plant_model()
    kind = scenario.estimator if estimator is None else estimator
    if not getattr(controller, "needs_state", True):
        kind = "none"  # open loop: nothing to estimate for
    return run_closed_loop(
        controller, plant_model, reference, scenario.steps(duration), scenario.dt,
        controller_model=model, x0=start_state(plant_model, reference, scenario.initial_offset),
        plant_method=scenario.plant_method, torque_limit=scenario.torque_limit,
        torque_bound=config.resolved(model).torque_limit,
        disturbance=scenario.torque_disturbance(scenario.peak_feedforward()), sensor=scenario.sensor_spec(),
        estimator=scenario.make_estimator(kind, compensated), estimator_label=kind,
        seed=scenario.seed, reference_mode=config.reference_mode, store_predictions=store_predictions,
        controller_label=label, scenario_label=scenario.name, progress=progress, **scenario.plant_drive(),
    )


def check_robot(controller: Controller, model: Robot, scenario: Scenario) -> None:
    """Raise a ValueError unless ``controller`` was built on the scenario's robot (its kind and sizes)."""
    own = getattr(controller, "model", None)
    if own is None:
        return  # a controller of your own that does not say its model: trusted
    if type(own) is not type(model) or (own.nx, own.nu) != (model.nx, model.nu):
        raise ValueError(f"the controller {getattr(controller, 'name', '')!r} is built on {type(own).__name__} "
                         f"{own.name!r} (nx = {own.nx}, nu = {own.nu}); scenario {scenario.name!r} runs the "
                         f"{scenario.robot!r} robot ({type(model).__name__}, nx = {model.nx}, nu = {model.nu})")
