"""Monte-Carlo campaign descriptions: what is run, how often, and what is sampled.

A campaign is a TOML file (:func:`load_campaign`); every key is checked and
unknown keys are rejected with the valid ones::

    name = "mismatch"
    description = "plant m, J, d and the start offset sampled"
    controllers = ["open_loop", "nmpc", "lmpc"]   # names of experiments.scenarios.CONTROLLERS
    samples = 200
    seed = 2026
    success_rms_error_m = 0.01      # success: finished, no fallback step, RMS error after 2 s <= this
    # scenario_file = "my_scenarios.toml"   # scenarios that [scenario] base may name (path relative to this file)

    [scenario]                      # the base scenario: a table as in a scenario file (experiments/scenario_files.py)
    base = "offset"                 # or simply: scenario = "offset"; a waypoint file (path = "route.csv")
                                    # is relative to this file, in a scenario_file relative to that one

    [controller.nmpc]               # optional, per controller: solver and options
    solver = "rti"
    options = { codegen = true }    # { compiled = true }: the controller as exported C (rti-c, lmpc-c)

    [plant]                         # optional: the simulated plant (default: default_plant())
    method = "cvodes"

    [parameters]                    # distributions of scenario fields and robot parameters
    plant.m = { dist = "uniform", low = 0.7, high = 1.3, relative = true }   # x the base value
    plant.d = { dist = "uniform", low = 0.0, high = 0.03 }
    initial_offset = { dist = "uniform", low = [-0.1, -0.1, -0.4], high = [0.1, 0.1, 0.4] }
    seed = { dist = "integers", low = 0, high = 1000000 }                      # noise seeds

Distributions (:data:`DISTRIBUTIONS`): ``uniform`` (low, high), ``normal``
(mean, std), ``loguniform`` (low, high > 0), ``choice`` (values, optional
weights), ``integers`` (low, high, both included) and ``fixed`` (value). Numbers
are scalars or, for a vector field (``initial_offset``, ``disturbance_step``,
``disturbance_window``, a per-input ``torque_limit``), one per component;
``relative = true`` multiplies the base scenario's value. Sampled keys
(:func:`sampled_keys`): ``plant.<field>`` and ``model.<field>`` (the robot's
parameters; sampling ``model`` rebuilds the controllers for every sample),
``initial_offset``, ``torque_limit``, ``disturbance_step``,
``disturbance_window``, ``disturbance_noise``, ``noise_position``,
``noise_heading``, ``noise_speed`` and ``seed``.

Sample i is drawn from ``numpy.random.default_rng([seed, i, crc32(key)])`` for
each key, so it is the same whatever the number of workers, the order in
which tasks run, the number of samples or the other keys sampled.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from models.integrate import PLANT_METHODS
from mpc.registry import ControllerSpec

from ..errors import ConfigError
from ..limits import MAX_CAMPAIGN_SAMPLES, MAX_NAME_LENGTH, MAX_SAMPLES_PER_RUN
from ..runner import run_closed_loop
from ..scenario_files import read_toml, scenario_from_table
from ..scenarios import CONTROLLERS, SCENARIOS, Scenario
from .sampling import Parameter, check_keys, flatten_parameters, parameter_from_table

#: Keys of a campaign file.
CAMPAIGN_KEYS = ("name", "description", "scenario", "scenario_file", "controllers", "controller", "samples", "seed",
                 "success_rms_error_m", "retries", "plant", "parameters")
#: Keys of a ``[controller.<name>]`` table.
CONTROLLER_KEYS = ("solver", "options")
#: Keys of the ``[plant]`` table.
PLANT_KEYS = ("method", "steps", "tol")
_DEFAULT_TOL = 1e-12


@dataclass(frozen=True)
class PlantChoice:
    """The simulated plant of a campaign's runs (:class:`models.Plant`).

    Attributes
    ----------
    method : {"cvodes", "rk4", "euler"}
    steps : int
        Substeps per sample of the explicit methods.
    tol : float
        CVODES tolerance.
    """

    method: str = "cvodes"
    steps: int = 1
    tol: float = _DEFAULT_TOL

    def __post_init__(self) -> None:
        if self.method not in PLANT_METHODS:
            raise ConfigError(f"plant method = {self.method!r}: expected one of {PLANT_METHODS}")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ConfigError(f"plant steps must be a positive integer; got {self.steps!r}")
        if self.method == "cvodes" and self.steps != 1:
            raise ConfigError("plant steps are substeps of the explicit methods; CVODES takes tol")
        if not (isinstance(self.tol, (int, float)) and not isinstance(self.tol, bool) and 0 < self.tol < 1):
            raise ConfigError(f"plant tol must be a number in (0, 1); got {self.tol!r}")
        if self.method != "cvodes" and self.tol != _DEFAULT_TOL:
            raise ConfigError(f"plant tol is CVODES's tolerance; method {self.method!r} takes steps")
        missing = [name for name in self.runner_options() if not _runner_takes(name)]
        if missing:
            raise ConfigError(f"plant {self.label}: experiments.runner.run_closed_loop takes no {missing[0]} yet "
                              "(the plant's substeps and tolerance cannot reach models.Plant); "
                              'use method = "cvodes" with the default tol or method = "rk4" with steps = 1')

    @property
    def label(self) -> str:
        """``"cvodes(tol=1e-12)"``, ``"rk4(steps=8)"``."""
        return f"cvodes(tol={self.tol:g})" if self.method == "cvodes" else f"{self.method}(steps={self.steps})"

    def runner_options(self) -> dict[str, Any]:
        """Keyword arguments of :func:`experiments.runner.run_closed_loop` beyond ``plant_method``."""
        out: dict[str, Any] = {}
        if self.steps != 1:
            out["plant_steps"] = self.steps
        if self.tol != _DEFAULT_TOL:
            out["plant_tol"] = self.tol
        return out


def _runner_takes(name: str) -> bool:
    return name in inspect.signature(run_closed_loop).parameters


#: The plant chosen for campaigns (``python -m experiments.bench.campaign --parts plants`` measures it):
#: RK4 with 8 substeps per sample is several times cheaper than CVODES at 1e-12 and moves no resolved
#: tracking metric of the built-in scenarios by more than 1e-4 of its value (the README's campaign section).
MEASURED_CAMPAIGN_PLANT = ("rk4", 8)


def default_plant() -> PlantChoice:
    """The campaign plant: RK4 with 8 substeps once the runner passes substeps to the plant, else CVODES at 1e-12."""
    method, steps = MEASURED_CAMPAIGN_PLANT
    return PlantChoice(method, steps) if _runner_takes("plant_steps") else PlantChoice()


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign (see the module docstring).

    Attributes
    ----------
    name, description : str
    scenario : Scenario
        The base scenario every sample modifies.
    scenario_tables : dict
        Plain description of the base scenario (rebuilt in the workers): ``{"file": {name: table},
        "table": {...}}``.
    controllers : tuple of ControllerSpec
    samples : int
    seed : int
    parameters : tuple of Parameter
    plant : PlantChoice
    success_rms_error_m : float
    retries : int
        Extra attempts of a task whose worker raised outside the run (a run that raises is a failed row).
    """

    name: str
    description: str
    scenario: Scenario
    scenario_tables: Mapping[str, Any]
    controllers: tuple[ControllerSpec, ...]
    samples: int
    seed: int
    parameters: tuple[Parameter, ...]
    plant: PlantChoice
    success_rms_error_m: float = 0.01
    retries: int = 1

    @property
    def parameter_columns(self) -> tuple[str, ...]:
        return tuple(c for p in self.parameters for c in p.columns)

    @property
    def base_scenario(self) -> str:
        """Name of the scenario the samples vary (the ``base`` of ``[scenario]``)."""
        return str(self.scenario_tables["table"].get("base", self.name))

    @property
    def controller_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.controllers)

    def with_samples(self, samples: int) -> CampaignSpec:
        """The same campaign with another number of samples (samples 0..n-1 are unchanged)."""
        return replace(self, samples=_count("samples", samples))

    def plain(self) -> dict[str, Any]:
        """JSON-ready description that :func:`campaign_from_plain` turns back into this spec."""
        return {
            "name": self.name, "description": self.description, "scenario_tables": dict(self.scenario_tables),
            "controllers": [c.plain() for c in self.controllers], "samples": self.samples, "seed": self.seed,
            "parameters": {p.key: {"dist": p.dist, **_plain(p.args), **({"relative": True} if p.relative else {})}
                           for p in self.parameters},
            "plant": {"method": self.plant.method, "steps": self.plant.steps, "tol": self.plant.tol},
            "success_rms_error_m": self.success_rms_error_m, "retries": self.retries,
        }

    def json(self) -> str:
        """:meth:`plain` as canonical JSON (the form sent to the workers)."""
        return json.dumps(self.plain(), sort_keys=True, allow_nan=False)

    def fingerprint(self) -> str:
        """Hash of everything but the number of samples (a resumed campaign must match it)."""
        plain = self.plain()
        plain.pop("samples")
        return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()[:16]

    def draw(self, sample: int) -> dict[str, np.ndarray]:
        """Sampled values of sample ``sample`` by key."""
        return {p.key: p.draw(self.seed, sample) for p in self.parameters}

    def row_values(self, values: Mapping[str, np.ndarray]) -> dict[str, float | int]:
        """The draws by column name (plain numbers)."""
        out: dict[str, float | int] = {}
        for p in self.parameters:
            for column, v in zip(p.columns, values[p.key]):
                out[column] = int(v) if p.integer else float(v)
        return out

    def scenario_for(self, values: Mapping[str, np.ndarray]) -> Scenario:
        """The base scenario with the sampled values (raises ValueError for values it rejects)."""
        s = self.scenario
        changes: dict[str, Any] = {}
        model_changes: dict[str, float] = {}
        plant_changes: dict[str, float] = {}
        for p in self.parameters:
            v = values[p.key]
            group, _, field = p.key.partition(".")
            if group == "model":
                model_changes[field] = float(v[0])
            elif group == "plant":
                plant_changes[field] = float(v[0])
            elif p.integer:
                changes[p.key] = int(v[0])
            else:
                changes[p.key] = tuple(float(x) for x in v) if p.vector else float(v[0])
        model = replace(s.model, **model_changes) if model_changes else s.model
        if model_changes:
            changes["model"] = model
        if plant_changes:
            changes["plant"] = replace(model if s.plant is None else s.plant, **plant_changes)
        return replace(s, **changes) if changes else s


# ---------------------------------------------------------------------------------------------- loading
def load_campaign(path: str | Path) -> CampaignSpec:
    """The campaign described by the TOML file ``path``.

    Raises
    ------
    ConfigError
        Unreadable file, bad TOML, unknown keys (the message lists the valid ones), bad
        distributions, unknown controllers or values the scenario rejects.
    """
    path = Path(path)
    data = read_toml(path, "campaign file")
    try:
        return campaign_from_table(data, path.parent)
    except ConfigError as err:
        raise ConfigError(f"campaign {path}: {err}") from None


def campaign_from_table(data: Mapping[str, Any], base_dir: Path | None = None) -> CampaignSpec:
    """A campaign from a parsed TOML document (see the module docstring); paths are relative to ``base_dir``."""
    check_keys("key", data, CAMPAIGN_KEYS)
    file_tables: dict[str, Any] = {}
    file_dir = None  # the folders a scenario's waypoint file (path = "route.csv") is relative to
    table_dir = None if base_dir is None else str(Path(base_dir).resolve())
    if "scenario_file" in data:
        scenario_file = Path(_typed("scenario_file", data["scenario_file"], str))
        if not scenario_file.is_absolute() and base_dir is not None:
            scenario_file = base_dir / scenario_file
        file_tables = read_toml(scenario_file, "scenario_file", label="scenario_file ")
        file_dir = str(scenario_file.parent.resolve())
    if "scenario" not in data:
        raise ConfigError(f"scenario is required: a scenario name ({', '.join(SCENARIOS)} or one of scenario_file) "
                          "or a table [scenario] with base = ... and the fields to change")
    table = data["scenario"]
    if isinstance(table, str):
        table = {"base": table}
    if not isinstance(table, dict):
        raise ConfigError(f"scenario must be a scenario name or a table [scenario]; got {table!r}")
    return _campaign(data, {"file": file_tables, "table": dict(table), "file_dir": file_dir, "table_dir": table_dir})


def campaign_from_plain(plain: Mapping[str, Any]) -> CampaignSpec:
    """The spec of :meth:`CampaignSpec.plain` (in the workers)."""
    data: dict[str, Any] = {k: plain[k] for k in ("name", "description", "samples", "seed", "success_rms_error_m",
                                                  "retries", "plant")}
    data["controllers"] = [c["name"] for c in plain["controllers"]]
    data["controller"] = {c["name"]: {k: c[k] for k in ("solver", "options") if c[k] is not None}
                          for c in plain["controllers"]}
    data["parameters"] = {key: dict(p) for key, p in plain["parameters"].items()}
    return _campaign(data, plain["scenario_tables"])


def _campaign(data: Mapping[str, Any], tables: Mapping[str, Any]) -> CampaignSpec:
    name = data.get("name", "campaign")
    if not isinstance(name, str) or not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ConfigError(f"name must be a word (letters, digits, _ or -); got {name!r}")
    if len(name) > MAX_NAME_LENGTH:
        raise ConfigError(f"name has {len(name)} characters, more than the {MAX_NAME_LENGTH} a name may have (it "
                          "names the scenario and the output folder)")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ConfigError(f"description must be a string; got {description!r}")
    scenario = _scenario_from_tables(name, tables)
    controllers = _controllers(data)
    parameters = tuple(parameter_from_table(key, value, scenario) for key, value in flatten_parameters(
        _typed("parameters", data.get("parameters", {}), dict)).items())
    plant_table = _typed("plant", data.get("plant", {}), dict)
    check_keys("plant key", plant_table, PLANT_KEYS)
    plant = PlantChoice(**plant_table) if plant_table else default_plant()
    threshold = data.get("success_rms_error_m", 0.01)
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not threshold > 0 \
            or not math.isfinite(threshold):
        raise ConfigError(f"success_rms_error_m must be a positive number of metres; got {threshold!r}")
    retries = data.get("retries", 1)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ConfigError(f"retries must be a non-negative integer; got {retries!r}")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer; got {seed!r}")
    try:
        steps = scenario.steps()
    except ValueError as err:
        raise ConfigError(f"[scenario]: {err}") from None
    if steps > MAX_SAMPLES_PER_RUN:
        raise ConfigError(f"[scenario] duration = {scenario.duration:g} s at dt = {scenario.dt:g} s is {steps:,} "
                          f"samples per run, more than the {MAX_SAMPLES_PER_RUN:,} a run may have "
                          "(MAX_SAMPLES_PER_RUN); shorten the duration or lengthen dt")
    spec = CampaignSpec(name, description, scenario, tables, controllers, _count("samples", data.get("samples", 100)),
                        seed, parameters, plant, float(threshold), retries)
    try:
        json.dumps(spec.plain(), allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"values must be numbers, strings, booleans, lists or tables (no dates, no nan): {err}") \
            from None
    return spec


def _scenario_from_tables(name: str, tables: Mapping[str, Any]) -> Scenario:
    known: dict[str, Scenario] = dict(SCENARIOS)
    for key, table in tables["file"].items():
        if not isinstance(table, dict):
            raise ConfigError(f"scenario_file: top-level key {key!r} must be a table describing a scenario")
        try:
            known[key] = scenario_from_table(key, table, known, base_dir=_folder(tables.get("file_dir")))
        except (ValueError, TypeError) as err:
            raise ConfigError(f"scenario {key!r} of scenario_file: {err}") from None
    try:
        return scenario_from_table(name, tables["table"], known, base_dir=_folder(tables.get("table_dir")))
    except (ValueError, TypeError) as err:
        raise ConfigError(f"[scenario]: {err}") from None


def _folder(path: str | None) -> Path | None:
    return None if path is None else Path(path)


def _controllers(data: Mapping[str, Any]) -> tuple[ControllerSpec, ...]:
    names = data.get("controllers", [n for n in CONTROLLERS if not ControllerSpec(n).follows_path])
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"controllers must be a non-empty list of names from {list(CONTROLLERS)}; got {names!r}")
    unknown = [n for n in names if n not in CONTROLLERS]
    if unknown:
        raise ConfigError(f"unknown controller(s) {unknown}; valid: {', '.join(CONTROLLERS)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"controllers lists a name twice: {names}")
    settings = _typed("controller", data.get("controller", {}), dict)
    extra = sorted(set(settings) - set(names))
    if extra:
        raise ConfigError(f"[controller.{extra[0]}] configures a controller that is not in controllers = {names}")
    out = []
    for name in names:
        table = _typed(f"controller.{name}", settings.get(name, {}), dict)
        check_keys(f"controller.{name} key", table, CONTROLLER_KEYS)
        solver = table.get("solver")
        options = dict(_typed(f"controller.{name}.options", table.get("options", {}), dict))
        if "compiled" in options:
            solver = _compiled_solver(name, solver, options.pop("compiled"))
        try:
            out.append(ControllerSpec(name, solver, options))
        except (ValueError, TypeError) as err:
            raise ConfigError(f"controller.{name}: {err}") from None
    return tuple(out)


#: ``options = {compiled = true}``: the solver of a controller setting that runs as exported C, by controller and
#: Python solver (mpc.registry: the RTI's export ``rti-c``, the LinearMPC's ``lmpc-c``).
COMPILED_SOLVERS = {("nmpc", "rti"): "rti-c", ("nmpc", "rti-c"): "rti-c", ("lmpc", None): "lmpc-c",
                    ("lmpc", "lmpc-c"): "lmpc-c"}


def _compiled_solver(name: str, solver: Any, compiled: Any) -> Any:
    """The solver of ``[controller.<name>] options = {compiled = ...}`` (the controller as exported C)."""
    if not isinstance(compiled, bool):
        raise ConfigError(f"controller.{name}.options.compiled must be true or false; got {compiled!r}")
    if not compiled:
        return solver
    key = (name, solver)
    if key not in COMPILED_SOLVERS:
        runs = sorted({f"{n} (solver {s!r})" if s else n for n, s in COMPILED_SOLVERS if s != "rti-c"
                       and s != "lmpc-c"})
        raise ConfigError(f"controller.{name}: compiled = true runs a controller as exported C, which "
                          f"{', '.join(runs)} can; {name} with solver {solver!r} cannot")
    return COMPILED_SOLVERS[key]


def _count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name} must be a positive integer; got {value!r}")
    if value > MAX_CAMPAIGN_SAMPLES:
        raise ConfigError(f"{name} = {value:,} is more than the {MAX_CAMPAIGN_SAMPLES:,} a campaign may have "
                          "(MAX_CAMPAIGN_SAMPLES); split it into campaigns with other seeds")
    return value


def check_campaign(spec: CampaignSpec) -> None:
    """Build once, in this process, what every task of ``spec`` builds: the base scenario's reference
    and estimator, each controller, and sample 0's draw and scenario.

    Called by :func:`experiments.campaign.run_campaign` before anything is submitted, so that a
    setting that fails every run (a wrong-size ``Q``, ``reference_options`` the reference rejects,
    an MHE horizon of 1) is one error rather than a table of failed rows.

    Raises
    ------
    ConfigError
        Naming the part that cannot be built and why.
    """
    base = spec.scenario
    try:
        reference = base.path()  # built from reference_options and evaluated at t = 0
    except (ValueError, TypeError) as err:
        raise ConfigError(f"[scenario] {spec.base_scenario!r}: {err}") from None
    try:
        base.make_estimator()
    except (ValueError, TypeError) as err:
        raise ConfigError(f"[scenario] estimator {base.estimator!r} (estimator_options "
                          f"{base.estimator_options!r}): {err}") from None
    model, config = base.controller_model(), base.mpc_config()
    for choice in spec.controllers:
        try:
            choice.build(model, reference, config)
        except Exception as err:  # noqa: BLE001 - whatever a backend raises, every run would raise it too
            raise ConfigError(f"controller {choice.name!r} cannot be built for scenario {spec.base_scenario!r}: "
                              f"{type(err).__name__}: {err}") from None
    try:
        values = spec.draw(0)
    except (ValueError, OverflowError, TypeError) as err:
        raise ConfigError(f"[parameters]: sample 0 cannot be drawn: {type(err).__name__}: {err}") from None
    try:
        spec.scenario_for(values)
    except ValueError:
        pass  # a sample the scenario rejects is an "invalid" row, not a campaign that cannot run


def _typed(name: str, value: Any, kind: type) -> Any:
    if not isinstance(value, kind):
        what = "a table" if kind is dict else f"a {kind.__name__}"
        raise ConfigError(f"{name} must be {what}; got {value!r}")
    return value


def _plain(args: Mapping[str, Any]) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in args.items()}


