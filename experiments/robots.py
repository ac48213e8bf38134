"""The robots a scenario can name (:data:`ROBOTS`): their parameter classes and how to build them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from models.car import CarParams, car_like
from models.diffdrive import COORDINATES, DiffDriveParams, diff_drive
from models.robot import Robot


@dataclass(frozen=True)
class RobotKind:
    """A robot the scenarios can name: its parameter class and how to build it.

    Attributes
    ----------
    params : type
        The frozen parameter dataclass (its fields are the TOML ``[name.plant]`` keys).
    build : callable
        ``build(params, coordinates) -> Robot``.
    coordinates : tuple of str
        Coordinate choices (the first is the default); empty: the robot has one.
    """

    params: type
    build: Callable[[Any, str | None], Robot]
    coordinates: tuple[str, ...] = ()


#: Robots by name (the ``robot`` of a scenario).
ROBOTS: dict[str, RobotKind] = {
    "diff_drive": RobotKind(DiffDriveParams, lambda p, c: diff_drive(p, c or COORDINATES[0]), COORDINATES),
    "car": RobotKind(CarParams, lambda p, c: car_like(p)),
}


__all__ = ["ROBOTS", "RobotKind"]
