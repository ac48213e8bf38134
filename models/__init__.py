"""Physics: constrained Lagrangian models, the differential drive, references, integrators.

``models`` imports casadi and numpy only, never a solver.
"""

from .diffdrive import COORDINATES, DiffDrive, DiffDriveParams, diff_drive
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
)

__all__ = [
    "COORDINATES",
    "FEEDFORWARD_MODES",
    "FLAT_LABELS",
    "METHODS",
    "PLANT_METHODS",
    "REFERENCES",
    "ZOH_RULES",
    "DiffDrive",
    "DiffDriveParams",
    "Plant",
    "ReducedModel",
    "Reference",
    "ReferenceSamples",
    "circle",
    "diff_drive",
    "discrete_map",
    "feedforward_function",
    "figure_eight",
    "lemniscate_bernoulli",
    "null_space_from_constraints",
    "reduce_lagrangian",
    "reference_from_expression",
    "sample_reference",
    "simulate_continuous",
    "straight_line",
    "zoh_feedforward",
]
