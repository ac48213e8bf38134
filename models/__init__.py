"""Physics: constrained Lagrangian models, the robot interface, the differential drive and the car, references,
integrators.

``models`` imports casadi and numpy only, never a solver.
"""

from .actuation import DELAY_TOLERANCE, AppliedTorque, Drive, DriveSegment, lag_response
from .angles import wrap_angle, wrap_rows
from .car import CarLike, CarParams, car_like
from .diffdrive import COORDINATES, DiffDrive, DiffDriveParams, diff_drive, diff_drive_flatness
from .feedforward import (
    FEEDFORWARD_MODES,
    ZOH_RULES,
    ReferenceSamples,
    feedforward_function,
    sample_reference,
    zoh_feedforward,
)
from .integrate import METHODS, PLANT_METHODS, Plant, discrete_map, simulate_continuous
from .lagrange import ReducedModel, null_space_from_constraints, reduce_lagrangian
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
from .robot import ControlledModel, Robot, make_robot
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
from .validation import check_vector

__all__ = [
    "ARRIVAL_TOLERANCE",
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
    "Plant",
    "PoseSensor",
    "Reading",
    "ReducedModel",
    "Reference",
    "ReferenceSamples",
    "Robot",
    "Sensor",
    "WheelEncoders",
    "car_like",
    "check_vector",
    "circle",
    "combine",
    "diff_drive",
    "diff_drive_flatness",
    "discrete_map",
    "feedforward_function",
    "figure_eight",
    "lag_response",
    "lemniscate_bernoulli",
    "make_robot",
    "null_space_from_constraints",
    "reduce_lagrangian",
    "reference_from_expression",
    "sample_reference",
    "simulate_continuous",
    "straight_line",
    "tangent_kinematics",
    "wrap_angle",
    "wrap_rows",
    "zoh_feedforward",
]
