"""Physics: constrained Lagrangian models, the robot interface, the differential drive and the car, references,
geometric paths and their time-optimal timing, integrators, the plant's drive, sensors.

``models`` imports casadi and numpy only, never a solver.
"""

from .actuation import DELAY_TOLERANCE, AppliedTorque, Drive, DriveSegment, lag_response
from .angles import wrap_angle, wrap_rows
from .car import CarLike, CarParams, car_like
from .diffdrive import COORDINATES, DiffDrive, DiffDriveParams, diff_drive, diff_drive_flatness, diff_drive_parametric
from .feedforward import (
    FEEDFORWARD_MODES,
    ZOH_RULES,
    ReferenceSamples,
    feedforward_function,
    sample_reference,
    zoh_feedforward,
)
from .integrate import (
    METHODS,
    PLANT_METHODS,
    Plant,
    discrete_map,
    discrete_map_jacobian,
    drive_segment_map,
    scaled_discrete_map_jacobian,
    simulate_continuous,
)
from .lagrange import ReducedModel, null_space_from_constraints, reduce_lagrangian
from .path import BUILTIN_PATHS, Path, builtin_path, path_from_curve, path_from_waypoints
from .path_dynamics import TorqueCoefficients, check_drivable, torque_coefficients
from .path_projection import Projection, project_on_path
from .reference import (
    FLAT_LABELS,
    REFERENCES,
    Reference,
    circle,
    figure_eight,
    lemniscate_bernoulli,
    reference_from_expression,
    straight_line,
    tangent_kinematics,
)
from .robot import ControlledModel, ParametricRobot, Robot, make_robot
from .sensors import (
    ARRIVAL_TOLERANCE,
    CombinedSensor,
    FullStateSensor,
    Measurement,
    MeasurementQueue,
    PoseSensor,
    Reading,
    Sensor,
    WheelEncoders,
    combine,
)
from .timing import PathReference, SpeedProfile, TimingReport, optimal_speed_profile, time_optimal
from .validation import check_vector

__all__ = [
    "ARRIVAL_TOLERANCE",
    "BUILTIN_PATHS",
    "COORDINATES",
    "DELAY_TOLERANCE",
    "FEEDFORWARD_MODES",
    "FLAT_LABELS",
    "METHODS",
    "PLANT_METHODS",
    "REFERENCES",
    "ZOH_RULES",
    "AppliedTorque",
    "CarLike",
    "CarParams",
    "CombinedSensor",
    "ControlledModel",
    "DiffDrive",
    "DiffDriveParams",
    "Drive",
    "DriveSegment",
    "FullStateSensor",
    "Measurement",
    "MeasurementQueue",
    "Path",
    "ParametricRobot",
    "PathReference",
    "Projection",
    "Plant",
    "PoseSensor",
    "Reading",
    "ReducedModel",
    "Reference",
    "ReferenceSamples",
    "Robot",
    "Sensor",
    "SpeedProfile",
    "TimingReport",
    "TorqueCoefficients",
    "WheelEncoders",
    "builtin_path",
    "car_like",
    "check_drivable",
    "check_vector",
    "circle",
    "combine",
    "diff_drive",
    "diff_drive_flatness",
    "diff_drive_parametric",
    "discrete_map",
    "discrete_map_jacobian",
    "drive_segment_map",
    "feedforward_function",
    "figure_eight",
    "lag_response",
    "lemniscate_bernoulli",
    "make_robot",
    "null_space_from_constraints",
    "optimal_speed_profile",
    "path_from_curve",
    "path_from_waypoints",
    "project_on_path",
    "reduce_lagrangian",
    "reference_from_expression",
    "sample_reference",
    "scaled_discrete_map_jacobian",
    "simulate_continuous",
    "straight_line",
    "tangent_kinematics",
    "time_optimal",
    "torque_coefficients",
    "wrap_angle",
    "wrap_rows",
    "zoh_feedforward",
]
