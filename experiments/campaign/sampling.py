"""Distributions of a campaign's sampled keys and their deterministic draws.

A ``[parameters]`` entry is a distribution (:data:`DISTRIBUTIONS`) of one key
(:func:`sampled_keys`): ``uniform`` (low, high), ``normal`` (mean, std),
``loguniform`` (low, high > 0), ``choice`` (values, optional weights:
probabilities proportional to them), ``integers`` (low, high, both included)
and ``fixed`` (value). Numbers are scalars or one per component of a vector
field; ``relative = true`` multiplies the base scenario's value. Sample i of a
key is drawn from ``numpy.random.default_rng([seed, i, crc32(key)])``.
"""

from __future__ import annotations

import difflib
import math
import zlib
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError
from ..scenarios import ROBOTS, Scenario

__all__ = ["DISTRIBUTIONS", "MAX_SEED", "Parameter", "check_keys", "flatten_parameters", "parameter_from_table",
           "sampled_keys"]

#: Distributions and their keys (required, optional).
DISTRIBUTIONS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "uniform": (("low", "high"), ("relative",)),
    "normal": (("mean", "std"), ("relative",)),
    "loguniform": (("low", "high"), ("relative",)),
    "choice": (("values",), ("weights", "relative")),
    "integers": (("low", "high"), ()),
    "fixed": (("value",), ("relative",)),
}
#: Scenario fields that may be sampled (besides ``plant.<field>`` and ``model.<field>``).
SCENARIO_SAMPLED = ("initial_offset", "torque_limit", "disturbance_step", "disturbance_window", "disturbance_noise",
                    "noise_position", "noise_heading", "noise_speed", "seed")
_INTEGER_KEYS = ("seed",)
#: Largest sampled ``seed`` (``integers`` draws up to high + 1, which must fit numpy's int64); seeds are >= 0.
MAX_SEED = 2**63 - 2


@dataclass(frozen=True)
class Parameter:
    """One sampled key: its distribution bound to the key's size.

    Attributes
    ----------
    key : str
        ``"plant.m"``, ``"initial_offset"``, ...
    dist : str
        A key of :data:`DISTRIBUTIONS`.
    args : dict
        The distribution's numbers as plain lists (one entry per component).
    size : int
        Number of components (1 for a scalar field).
    vector : bool
        The field is a vector (its columns are ``key.0``, ``key.1``, ...).
    relative : bool
        Draws multiply ``base``.
    base : tuple of float
        The base scenario's value.
    """

    key: str
    dist: str
    args: Mapping[str, Any]
    size: int
    vector: bool
    relative: bool
    base: tuple[float, ...]

    @property
    def integer(self) -> bool:
        return self.key in _INTEGER_KEYS

    @property
    def columns(self) -> tuple[str, ...]:
        """Column names of the draws in the results table."""
        return tuple(f"{self.key}.{j}" for j in range(self.size)) if self.vector else (self.key,)

    def draw(self, seed: int, sample: int) -> np.ndarray:
        """The value of sample ``sample`` (size,), from ``default_rng([seed, sample, crc32(key)])``."""
        rng = np.random.default_rng([seed, sample, zlib.crc32(self.key.encode())])
        a, n = self.args, self.size
        value: np.ndarray
        if self.dist == "uniform":
            value = rng.uniform(a["low"], a["high"], n)
        elif self.dist == "normal":
            value = rng.normal(a["mean"], a["std"], n)
        elif self.dist == "loguniform":
            value = np.exp(rng.uniform(np.log(a["low"]), np.log(a["high"]), n))
        elif self.dist == "integers":
            value = rng.integers(a["low"], np.asarray(a["high"]) + 1, n)
        elif self.dist == "choice":
            weights = np.asarray(a["weights"], dtype=float)
            value = np.array(a["values"])[rng.choice(len(a["values"]), p=weights / weights.sum())]
        else:
            value = np.array(a["value"])
        if self.relative:
            value = value * np.asarray(self.base)
        return value.astype(int) if self.integer else value.astype(float)


def sampled_keys(robot: str) -> tuple[str, ...]:
    """Keys that may be sampled for ``robot``."""
    params = tuple(f.name for f in fields(ROBOTS[robot].params))
    return (*(f"plant.{p}" for p in params), *(f"model.{p}" for p in params), *SCENARIO_SAMPLED)


def flatten_parameters(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"plant": {"m": {...}}}`` -> ``{"plant.m": {...}}`` (a table with ``dist`` is a distribution)."""
    out: dict[str, Any] = {}
    arguments = {k for required, optional in DISTRIBUTIONS.values() for k in (*required, *optional)}
    for key, value in table.items():
        full = f"{prefix}{key}"
        if isinstance(value, dict) and "dist" not in value and arguments & set(value):
            raise ConfigError(f"parameters.{full} needs dist = one of {', '.join(DISTRIBUTIONS)}")
        if isinstance(value, dict) and "dist" not in value:
            out.update(flatten_parameters(value, full + "."))
        else:
            out[full] = value
    return out


def parameter_from_table(key: str, table: Any, scenario: Scenario) -> Parameter:
    where = f"parameters.{key}"
    valid = sampled_keys(scenario.robot)
    if key not in valid:
        close = difflib.get_close_matches(key, valid, n=2)
        hint = f" (did you mean {' or '.join(map(repr, close))}?)" if close else ""
        raise ConfigError(f"{where}: {key!r} cannot be sampled{hint}; valid keys for robot {scenario.robot!r}: "
                          f"{', '.join(valid)}")
    if not isinstance(table, dict):
        raise ConfigError(f"{where} must be a distribution table {{ dist = ..., ... }}; got {table!r}")
    dist = table.get("dist")
    if dist not in DISTRIBUTIONS:
        close = difflib.get_close_matches(str(dist), list(DISTRIBUTIONS), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"{where}: dist = {dist!r} is not a distribution{hint}; valid: {', '.join(DISTRIBUTIONS)}")
    required, optional = DISTRIBUTIONS[dist]
    check_keys(f"key of {where} ({dist})", table, ("dist", *required, *optional))
    missing = [k for k in required if k not in table]
    if missing:
        raise ConfigError(f"{where} ({dist}) needs {', '.join(missing)}")
    relative = table.get("relative", False)
    if not isinstance(relative, bool):
        raise ConfigError(f"{where}: relative must be true or false; got {relative!r}")
    base_value = _base_value(key, scenario)
    base = np.atleast_1d(np.asarray(base_value, dtype=float))
    vector = key in ("initial_offset", "disturbance_step", "disturbance_window") or (
        key == "torque_limit" and np.ndim(base_value) > 0)
    size = base.size
    if key == "torque_limit":  # one limit for all inputs or one per input
        lengths = {len(v) for v in _leaves(table, required) if isinstance(v, list)}
        nu = scenario.controller_model().nu if lengths else 1
        if lengths - {nu}:
            raise ConfigError(f"{where}: lists must have {nu} entries (one per input)")
        if lengths and size == 1:
            size, vector, base = nu, True, np.full(nu, base[0])
    if relative and (key in _INTEGER_KEYS or dist == "integers"):
        raise ConfigError(f"{where}: relative applies to real-valued keys, not to {key} / {dist}")
    if relative and not np.all(np.isfinite(base) & (base != 0)):
        raise ConfigError(f"{where}: relative = true multiplies the base value, which is {base_value!r}; "
                          "give absolute numbers")
    args = _distribution_args(where, key, dist, table, size)
    parameter = Parameter(key, dist, args, size, vector, relative, tuple(float(b) for b in base))
    try:  # what the numbers allow but numpy cannot draw (a range wider than the largest float)
        with np.errstate(over="raise", invalid="raise"):
            drawn = parameter.draw(0, 0)
    except (OverflowError, ValueError, FloatingPointError) as err:
        raise ConfigError(f"{where}: cannot draw from these numbers ({type(err).__name__}: {err})") from None
    if not np.all(np.isfinite(drawn)):
        raise ConfigError(f"{where}: the draws are not finite (the range is too wide for floats)")
    return parameter


def _leaves(table: Mapping[str, Any], keys: tuple[str, ...]) -> list[Any]:
    out = []
    for k in keys:
        v = table[k]
        out.extend(v if k == "values" and isinstance(v, list) else [v])
    return out


def _base_value(key: str, scenario: Scenario) -> Any:
    group, _, field = key.partition(".")
    if group == "model":
        return getattr(scenario.model, field)
    if group == "plant":
        return getattr(scenario.model if scenario.plant is None else scenario.plant, field)
    return getattr(scenario, key)


def _distribution_args(where: str, key: str, dist: str, table: Mapping[str, Any], size: int) -> dict[str, Any]:
    integer = key in _INTEGER_KEYS
    if integer and dist not in ("integers", "choice", "fixed"):
        raise ConfigError(f"{where}: {key} takes integers; use dist = integers, choice or fixed (not {dist!r})")

    def numbers(name: str, value: Any, whole: bool = False) -> list[float]:
        arr = np.asarray(value, dtype=object)
        if arr.ndim == 0:
            arr = np.full(size, value, dtype=object)
        if arr.shape != (size,) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in arr):
            raise ConfigError(f"{where}: {name} must be a number or a list of {size} numbers; got {value!r}")
        vals = np.asarray(arr, dtype=float)
        if not np.all(np.isfinite(vals)):
            raise ConfigError(f"{where}: {name} must be finite; got {value!r}")
        if whole and not all(isinstance(v, int) for v in arr):
            raise ConfigError(f"{where}: {name} must be integers for {key}; got {value!r}")
        if integer and any(not 0 <= v <= MAX_SEED for v in arr):
            raise ConfigError(f"{where}: {name} must be seeds from 0 to 2**63 - 2 = {MAX_SEED}; got {value!r}")
        return [int(v) for v in arr] if whole else [float(v) for v in vals]

    if dist in ("uniform", "loguniform", "integers"):
        whole = dist == "integers"
        low, high = numbers("low", table["low"], whole), numbers("high", table["high"], whole)
        if any(lo > hi for lo, hi in zip(low, high)) or (not whole and any(lo == hi for lo, hi in zip(low, high))):
            raise ConfigError(f"{where}: low must be below high; got low = {table['low']!r}, high = {table['high']!r}")
        if not whole and not all(math.isfinite(hi - lo) for lo, hi in zip(low, high)):
            raise ConfigError(f"{where}: high - low must be a finite number (at most about 1.8e308); got low = "
                              f"{table['low']!r}, high = {table['high']!r}")
        if dist == "loguniform" and min(low) <= 0:
            raise ConfigError(f"{where}: loguniform needs low > 0; got {table['low']!r}")
        return {"low": low, "high": high}
    if dist == "normal":
        mean, std = numbers("mean", table["mean"]), numbers("std", table["std"])
        if min(std) <= 0:
            raise ConfigError(f"{where}: std must be positive (use dist = fixed for a constant); got {table['std']!r}")
        return {"mean": mean, "std": std}
    if dist == "fixed":
        return {"value": numbers("value", table["value"], integer)}
    values = table["values"]
    if not isinstance(values, list) or not values:
        raise ConfigError(f"{where}: values must be a non-empty list; got {values!r}")
    choices = [numbers(f"values[{i}]", v, integer) for i, v in enumerate(values)]
    weights = table.get("weights", [1.0] * len(values))
    if not isinstance(weights, list) or len(weights) != len(values) or not all(
            isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) and w >= 0 for w in weights) \
            or sum(weights) <= 0:
        raise ConfigError(f"{where}: weights must be {len(values)} non-negative numbers, not all zero "
                          f"(probabilities proportional to them); got {weights!r}")
    return {"values": choices, "weights": [float(w) for w in weights]}


def check_keys(what: str, table: Mapping[str, Any], valid: tuple[str, ...]) -> None:
    unknown = sorted(set(table) - set(valid))
    if unknown:
        close = {k: difflib.get_close_matches(k, valid, n=1) for k in unknown}
        hints = "".join(f" ({k!r}: did you mean {c[0]!r}?)" for k, c in close.items() if c)
        raise ConfigError(f"unknown {what}(s) {unknown}{hints}; valid: {', '.join(valid)}")
