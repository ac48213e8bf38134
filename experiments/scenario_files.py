"""Scenarios written in TOML (``--config FILE``).

Each top-level table is one scenario, named by its key; every key is
optional and unknown keys are rejected with the list of valid ones::

    [wide_offset]
    base = "offset"                 # start from a built-in (or earlier) scenario
    description = "larger initial offset"
    initial_offset = [0.2, -0.1, 0.5]
    duration = 20.0

    [wide_offset.plant]             # the simulated robot; omitted keys: the model's
    m = 0.9

    [wide_offset.mpc]               # MPCConfig fields except dt
    horizon = 30

Scalar keys are the fields of :class:`experiments.scenarios.Scenario`
(:data:`SCENARIO_KEYS`); ``robot`` names the robot (``"diff_drive"``, the
default, or ``"car"``), and ``model`` and ``plant`` take the fields of that
robot's parameters (:class:`models.DiffDriveParams` or
:class:`models.CarParams`; other keys are rejected), ``mpc`` those of
:class:`mpc.MPCConfig` but ``dt`` (the scenario's ``dt`` is everyone's sample
time), and ``reference_options`` the keyword arguments of the named reference.
A scenario whose ``robot`` differs from its base's starts from that robot's
default parameters.

A scenario on a path (:mod:`experiments.routes`) names a waypoint file
(header ``x,y``, relative to the TOML file) or a built-in path, and its timing::

    [my_route]
    path = "route.csv"              # or "warehouse_route"
    route_options = {smoothing = 0.1}
    timing = "time_optimal"         # the default
    timing_options = {margin = 0.2, torque_limit = 4e-3}
    # or: speed = 0.2               # cruising at 0.2 m/s (timing = "speed")
"""

from __future__ import annotations

import os
import stat
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, Mapping

from models.path import BUILTIN_PATHS
from mpc.config import MPCConfig

from .errors import ConfigError
from .limits import MAX_INPUT_FILE_BYTES, MAX_NAME_LENGTH
from .scenarios import ROBOTS, SCENARIOS, Scenario

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib

#: Keys a scenario table may have (``path``: the Scenario's ``route``, a waypoint file relative to the TOML file).
SCENARIO_KEYS = ("base",) + tuple("path" if f.name == "route" else f.name for f in fields(Scenario)
                                  if f.name != "name")
#: Keys of ``[name.model]`` / ``[name.plant]`` per robot.
PARAMS_KEYS = {name: tuple(f.name for f in fields(kind.params)) for name, kind in ROBOTS.items()}
MPC_KEYS = tuple(f.name for f in fields(MPCConfig) if f.name not in ("dt", "constraints"))  # obstacles: top level


def load_scenarios(path: str | Path, known: Mapping[str, Scenario] | None = None) -> dict[str, Scenario]:
    """Scenarios defined in the TOML file ``path``, in file order.

    Parameters
    ----------
    path : str or Path
    known : mapping, optional
        Scenarios ``base`` may name (default: the built-in :data:`SCENARIOS`).

    Raises
    ------
    ConfigError
        Unreadable or non-UTF-8 file, bad TOML, unknown keys (the message lists
        the valid ones), unknown base, values the dataclasses reject, or
        ``reference_options`` the reference rejects (each scenario's reference
        is built and evaluated at t = 0).
    """
    path = Path(path)
    data = read_toml(path, "scenario file")
    known = dict(SCENARIOS if known is None else known)
    out: dict[str, Scenario] = {}
    if not data:
        raise ConfigError(f"{path} defines no scenario; write one table per scenario, e.g. [my_run]")
    for name, table in data.items():
        where = f"scenario {name!r} in {path}"
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: top-level key {name!r} must be a table [{name}] describing a scenario")
        check_scenario_name(name, where)
        if name in SCENARIOS:
            raise ConfigError(f"{where}: the name is built in; choose another (base = {name!r} derives from it)")
        try:
            scenario = scenario_from_table(name, table, {**known, **out}, base_dir=path.parent)
            scenario.path()  # builds the reference and evaluates it at t = 0: bad reference_options fail here
            out[name] = scenario
        except ConfigError as err:
            raise ConfigError(f"{where}: {err}") from None
        except (ValueError, TypeError) as err:
            raise ConfigError(f"{where}: {err}") from err
    return out


def read_toml(path: Path, what: str, label: str = "") -> dict[str, Any]:
    """The parsed TOML file ``path``.

    Raises a ConfigError "cannot read <what> <path>" or "<label><path> is not valid TOML" (also for
    a file that is not UTF-8 text, which TOML requires).
    """
    try:
        info = os.stat(path)  # before opening: opening a FIFO would wait for a writer
        if not stat.S_ISREG(info.st_mode):
            raise ConfigError(f"cannot read {what} {path}: not a regular file (a device, a FIFO or a folder)")
        if info.st_size > MAX_INPUT_FILE_BYTES:
            raise ConfigError(f"cannot read {what} {path}: {info.st_size:,} bytes, more than the "
                              f"{MAX_INPUT_FILE_BYTES:,} a {what} may have (MAX_INPUT_FILE_BYTES)")
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        with os.fdopen(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):  # replaced between stat and open
                raise ConfigError(f"cannot read {what} {path}: not a regular file")
            data = fh.read(MAX_INPUT_FILE_BYTES + 1)
        if len(data) > MAX_INPUT_FILE_BYTES:
            raise ConfigError(f"cannot read {what} {path}: more than the {MAX_INPUT_FILE_BYTES:,} bytes a "
                              f"{what} may have (MAX_INPUT_FILE_BYTES)")
        return tomllib.loads(data.decode("utf-8"))
    except OSError as err:
        raise ConfigError(f"cannot read {what} {path}: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{label}{path} is not valid TOML: {err}") from err
    except UnicodeDecodeError as err:
        raise ConfigError(f"{label}{path} is not valid TOML: it is not UTF-8 text (byte {err.object[err.start]:#04x} "
                          f"at offset {err.start}: {err.reason})") from err


def check_scenario_name(name: str, where: str) -> None:
    """Raise a ConfigError unless ``name`` can be part of a file name: at most :data:`MAX_NAME_LENGTH`
    characters, no path separator, no control character."""
    if len(name) > MAX_NAME_LENGTH:
        raise ConfigError(f"{where}: the name has {len(name)} characters, more than the {MAX_NAME_LENGTH} a "
                          "scenario name may have (it is part of the output file names)")
    if not name or any(c in name for c in "/\\") or not name.isprintable():
        raise ConfigError(f"{where}: the name must be printable text without '/' or '\\' (it is part of the "
                          "output file names)")


def scenario_from_table(name: str, table: Mapping[str, Any], known: Mapping[str, Scenario],
                        base_dir: Path | None = None) -> Scenario:
    """One scenario from a parsed TOML table (see the module docstring); ``path`` is relative to ``base_dir``."""
    _check_keys("key", table, SCENARIO_KEYS)
    table = dict(table)
    if "path" in table:
        route = table.pop("path")
        if not isinstance(route, str) or not route:
            raise ConfigError(f"path must be a waypoint file name (a string); got {route!r}")
        table["route"] = route if route in BUILTIN_PATHS or base_dir is None else str(Path(base_dir) / route)
    if "speed" in table and "timing" not in table:
        table["timing"] = "speed"  # speed = 0.2 alone: cruising at that speed
    base_name = table.pop("base", None)
    if base_name is None:
        base = Scenario(name)
    elif base_name in known:
        base = known[base_name]
    else:
        raise ConfigError(f"base = {base_name!r} is not a known scenario; valid: {sorted(known)}")
    mpc_table = table.pop("mpc", None)
    model_table = table.pop("model", None)
    plant_table = table.pop("plant", None)
    changes: dict[str, Any] = {"name": name, **table}
    if "reference" in table and "reference_options" not in table:
        changes["reference_options"] = {}
    robot = table.get("robot", base.robot)
    if robot not in ROBOTS:
        raise ConfigError(f"robot = {robot!r} is not a robot; valid: {', '.join(ROBOTS)}")
    base_model, base_plant = base.model, base.plant
    if robot != base.robot:  # another robot: its defaults, not the base's parameters
        base_model, base_plant = ROBOTS[robot].params(), None
        changes.update(model=base_model, plant=None, coordinates=table.get("coordinates"))
        if base.mpc is not None and "mpc" not in table:
            changes["mpc"] = None
    model = base_model
    if model_table is not None:
        _check_keys("model key", _table("model", model_table), PARAMS_KEYS[robot], f" for robot {robot!r}")
        model = replace(base_model, **model_table)
        changes["model"] = model
    if plant_table is not None:
        _check_keys("plant key", _table("plant", plant_table), PARAMS_KEYS[robot], f" for robot {robot!r}")
        changes["plant"] = replace(model if base_plant is None else base_plant, **plant_table)
    if base.mpc is not None and changes.get("mpc", base.mpc) is not None:
        changes["mpc"] = replace(base.mpc, dt=changes.get("dt", base.dt))
    scenario = replace(base, **changes)
    if mpc_table is not None:
        if "dt" in _table("mpc", mpc_table):
            raise ConfigError("mpc.dt is not a key: set dt at the top level of the scenario (one sample time "
                              "for controllers and plant)")
        _check_keys("mpc key", mpc_table, MPC_KEYS)
        scenario = replace(scenario, mpc=replace(scenario.base_mpc_config(), **mpc_table))
    return scenario


def _table(key: str, value: Any) -> Mapping[str, Any]:
    if not isinstance(value, dict):
        raise ConfigError(f"{key} must be a table ([name.{key}] or {key} = {{...}}); got {value!r}")
    return value


def _check_keys(what: str, table: Mapping[str, Any], valid: tuple[str, ...], where: str = "") -> None:
    unknown = sorted(set(table) - set(valid))
    if unknown:
        raise ConfigError(f"unknown {what}(s) {unknown}{where}; valid: {', '.join(valid)}")
