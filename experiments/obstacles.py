"""Obstacles of the scenarios: from a scenario file's tables, and a disc placed beside a reference."""

from __future__ import annotations

from typing import Any

import numpy as np

from models.reference import Reference
from mpc import CircleObstacle, HalfPlane

__all__ = ["disc_beside_the_path", "obstacle_from"]


def obstacle_from(value: Any) -> CircleObstacle | HalfPlane:
    """An obstacle from an object or the keyword arguments of one (a TOML table)."""
    if isinstance(value, (CircleObstacle, HalfPlane)):
        return value
    if isinstance(value, dict):
        kind = CircleObstacle if "center" in value else HalfPlane if "normal" in value else None
        if kind is None:
            raise ValueError(f"Scenario.obstacles: {value!r} is neither a disc (center, radius, robot_radius) nor "
                             "a wall (normal, offset, robot_radius)")
        try:
            return kind(**value)
        except TypeError as err:
            raise ValueError(f"Scenario.obstacles: {value!r}: {err}") from None
    raise ValueError(f"Scenario.obstacles must hold mpc.CircleObstacle / mpc.HalfPlane or their keyword "
                     f"arguments; got {value!r}")


def disc_beside_the_path(reference: Reference, t: float, lateral: float, radius: float,
                         robot_radius: float) -> CircleObstacle:
    """A disc whose centre is ``lateral`` m to the left of the reference's point at ``t`` (its tangent's normal)."""
    s = reference.sample([t])[0]
    centre = s[:2] + lateral * np.array([-np.sin(s[2]), np.cos(s[2])])
    return CircleObstacle(center=(float(centre[0]), float(centre[1])), radius=radius, robot_radius=robot_radius)
