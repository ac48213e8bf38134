"""Scenarios on a geometric path: the path's source and its timing (the ``route`` of a Scenario).

A scenario's ``route`` names a :class:`models.Path`: a built-in one
(:data:`models.BUILTIN_PATHS`: ``"warehouse_route"``, ``"race_loop"``), a
waypoint CSV file (header ``x,y``, one point a line; in a TOML scenario file
``path = "route.csv"``, relative to that file) or a ready ``models.Path``.
``route_options`` are the path's own options (``closed``, ``smoothing``).
Its timing (``timing``):

- ``"time_optimal"``: :func:`models.time_optimal` with ``timing_options``
  (its keyword arguments :data:`TIMING_OPTIONS`: ``margin``, ``torque_limit``
  (default: the scenario's torque limit when finite, else the robot's
  default), ``wheel_speed_limit``, ``speed_limit``, ``smoothing_time``);
- ``"speed"``: a cruising speed ``speed`` in m/s: the time-optimal timing
  with that speed limit (and the torque limit above), so the reference starts
  and stops at rest within the torque limit and cruises at ``speed`` where
  the corners allow it.

The timed references are cached per setting (a timing takes about a second).
"""

from __future__ import annotations

import math
import os
from functools import lru_cache
from typing import Any, Callable

import numpy as np

from models.path import BUILTIN_PATHS, Path, builtin_path
from models.robot import Robot
from models.timing import PathReference, time_optimal

#: Timings a scenario on a route can have.
TIMINGS = ("time_optimal", "speed")
#: Keys of ``Scenario.timing_options`` (keyword arguments of :func:`models.time_optimal`).
TIMING_OPTIONS = ("margin", "torque_limit", "wheel_speed_limit", "speed_limit", "smoothing_time")
#: Keys of ``Scenario.route_options``.
ROUTE_OPTIONS = ("closed", "smoothing")


def check_route(route: Any, route_options: dict, timing: str, timing_options: dict, speed: float | None) -> None:
    """Raise a ValueError naming the field unless the route settings of a scenario are well formed."""
    if not (route is None or isinstance(route, (str, os.PathLike, Path))):
        raise ValueError(f"Scenario.route must be a built-in path's name {sorted(BUILTIN_PATHS)}, a waypoint CSV "
                         f"file or a models.Path; got {route!r}")
    if isinstance(route, str) and route not in BUILTIN_PATHS and not route.lower().endswith(".csv"):
        raise ValueError(f"Scenario.route={route!r}: expected one of {sorted(BUILTIN_PATHS)} or a waypoint file "
                         "ending in .csv")
    for name, value, valid in (("route_options", route_options, ROUTE_OPTIONS),
                               ("timing_options", timing_options, TIMING_OPTIONS)):
        if not isinstance(value, dict):
            raise ValueError(f"Scenario.{name} must be a dict of keyword arguments; got {value!r}")
        unknown = sorted(set(value) - set(valid))
        if unknown:
            raise ValueError(f"Scenario.{name}: unknown key(s) {unknown}; valid: {', '.join(valid)}")
    if timing not in TIMINGS:
        raise ValueError(f"Scenario.timing={timing!r}: expected one of {TIMINGS}")
    if timing == "speed":
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not math.isfinite(speed) or speed <= 0:
            raise ValueError(f"Scenario.speed must be a positive speed in m/s with timing = 'speed'; got {speed!r}")
        if "speed_limit" in timing_options:
            raise ValueError("Scenario.timing_options: speed_limit is the speed itself with timing = 'speed'; "
                             "give one of them")
    elif speed is not None:
        raise ValueError(f"Scenario.speed={speed!r} goes with timing = 'speed'; timing is {timing!r}")
    if route is None and (route_options or timing_options or speed is not None):
        raise ValueError("Scenario.route_options, timing_options and speed need a route")
    if isinstance(route, (os.PathLike, str)) and route not in BUILTIN_PATHS and not os.path.isfile(route):
        raise ValueError(f"Scenario.route: waypoint file {os.fspath(route)!r} not found")


def load_route(route: str | os.PathLike[str] | Path, route_options: dict) -> Path:
    """The models.Path of a route (see the module docstring)."""
    if isinstance(route, Path):
        if route_options:
            raise ValueError(f"Scenario.route_options {route_options!r} apply to a named route or a file; this "
                             "route is a models.Path, built already")
        return route
    if isinstance(route, str) and route in BUILTIN_PATHS:
        if "closed" in route_options:
            raise ValueError(f"Scenario.route_options: closed is fixed for the built-in path {route!r}")
        return builtin_path(route, smoothing=route_options.get("smoothing"))
    return Path.from_csv(route, **route_options)


def route_reference(route: str | os.PathLike[str] | Path, route_options: dict,
                    build: Callable[[Any, str | None], Robot], params: Any, coordinates: str | None, timing: str,
                    timing_options: dict, speed: float | None, torque_limit: Any) -> PathReference:
    """The timed reference of a route on the robot ``build(params, coordinates)`` (cached per setting; see the
    module docstring)."""
    key_route = route if isinstance(route, Path) or route in BUILTIN_PATHS else os.path.abspath(os.fspath(route))
    return _cached(key_route, _frozen(route_options), build, params, coordinates, timing, _frozen(timing_options),
                   speed, _frozen(torque_limit))


def _frozen(value: Any) -> Any:
    if isinstance(value, dict):
        return tuple(sorted((k, _frozen(v)) for k, v in value.items()))
    if isinstance(value, (list, tuple, np.ndarray)):
        return tuple(float(v) for v in np.ravel(value))
    return value


@lru_cache(maxsize=16)
def _cached(route: Any, route_options: tuple, build: Callable[[Any, str | None], Robot], params: Any,
            coordinates: str | None, timing: str, timing_options: tuple, speed: float | None,
            torque_limit: Any) -> PathReference:
    path = load_route(route, dict(route_options))
    robot = build(params, coordinates)
    options: dict[str, Any] = {k: (np.array(v) if isinstance(v, tuple) else v) for k, v in timing_options}
    if "torque_limit" not in options and torque_limit is not None:
        limit = np.array(torque_limit, dtype=float) if isinstance(torque_limit, tuple) else float(torque_limit)
        if np.all(np.isfinite(limit)):
            options["torque_limit"] = limit
    if timing == "speed":
        options["speed_limit"] = float(speed)  # type: ignore[arg-type]
    return time_optimal(path, robot, **options)


__all__ = ["ROUTE_OPTIONS", "TIMINGS", "TIMING_OPTIONS", "check_route", "load_route", "route_reference"]
