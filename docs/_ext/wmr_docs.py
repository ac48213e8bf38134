"""Sphinx extension of the wmr-mpc documentation: pages generated from the code, so they cannot drift from it.

- ``api/<package>.rst``: written when the configuration is read, one autosummary entry (and page) per name in
  each package's ``__all__`` (:data:`API_PACKAGES`), so a new public name gets its page by itself;
- ``.. solver-options::``: a section per solver backend with every option of its
  :class:`mpc.backends.OptionTable` (read through the public tables :data:`mpc.SOLVER_OPTIONS` and
  :data:`mpc.OSQP_OPTIONS`): type, default, allowed values, where it goes in the solver, help;
- ``.. scenario-keys::``: every key of a scenario TOML file (:data:`experiments.scenario_files.SCENARIO_KEYS`,
  the robots' parameter keys, the ``[name.mpc]`` keys, ``estimator_options`` and ``reference_options``),
  described by the docstrings of the classes they set;
- ``.. campaign-keys::``: every key of a campaign TOML file (:mod:`experiments.campaign.spec`), the
  distributions and the sampled keys;
- a resolver for the project's cross-references written relative to a module or through a submodule
  (``mpc.nonlinear.NonlinearMPC`` is documented as ``mpc.NonlinearMPC``): the target is imported and
  linked to the page of the same object; a target that does not exist stays a warning.

A key or option without a description in the code is a warning (an error with ``-W``).
"""

from __future__ import annotations

import importlib
import inspect
import math
import re
from pathlib import Path
from typing import Any, Iterable

from docutils import nodes
from docutils.parsers.rst import Directive
from docutils.statemachine import StringList
from numpydoc.docscrape import NumpyDocString
from sphinx.application import Sphinx
from sphinx.util import logging

LOG = logging.getLogger(__name__)

#: Packages of the API reference, in order; a name exported by an earlier one is linked, not repeated.
API_PACKAGES = ("models", "mpc", "mpc.backends", "experiments")
#: What each API page says before the list of its names.
API_INTROS = {
    "models": "Physics: the model builder, the robot interface, the robots, references, integrators, sensors.",
    "mpc": "The user API of the controllers and estimators.",
    "mpc.backends": "The extension API: the controller skeleton, the solver backends and their option tables.",
    "experiments": "Closed-loop experiments: runner, metrics, scenarios, comparisons, campaigns.",
}
#: Project packages whose cross-references must resolve.
PROJECT = ("models", "mpc", "experiments")


# ---------------------------------------------------------------------------------------------- API pages


def public_names(package: str) -> list[str]:
    """The names of ``package.__all__`` in their order."""
    return list(importlib.import_module(package).__all__)


def api_entries() -> dict[str, tuple[list[str], list[tuple[str, str]]]]:
    """Per package: the names documented on its page and (name, canonical name) of those it re-exports."""
    seen: dict[int, str] = {}
    out: dict[str, tuple[list[str], list[tuple[str, str]]]] = {}
    for package in API_PACKAGES:
        module = importlib.import_module(package)
        own, again = [], []
        for name in public_names(package):
            obj = getattr(module, name)
            key = id(obj)
            if key in seen and not isinstance(obj, (int, float, str, tuple)):
                again.append((name, seen[key]))
            else:
                own.append(name)
                seen.setdefault(key, f"{package}.{name}")
        out[package] = (own, again)
    return out


def write_api_pages(app: Sphinx, config: Any = None) -> None:
    """``api/<package>.rst`` for each of :data:`API_PACKAGES` and ``api/modules/<module>.rst`` for every module.

    Files are rewritten only when their text changes (Sphinx then rereads only those).
    """
    folder = Path(app.srcdir) / "api"
    (folder / "modules").mkdir(parents=True, exist_ok=True)
    entries = api_entries()
    for package, (own, again) in entries.items():
        title = f"``{package}``"
        lines = [title, "=" * len(title), "", API_INTROS.get(package, ""), "",
                 f".. automodule:: {package}", "   :no-members:", "", f".. currentmodule:: {package}", "",
                 ".. autosummary::", "   :toctree: generated", "   :nosignatures:", ""]
        lines += [f"   {name}" for name in own]
        if again:
            lines += ["", "Also exported here: " + ", ".join(f":py:obj:`{name} <{target}>`" for name, target in again)
                      + "."]
        _write_if_changed(folder / f"{package}.rst", lines)
    exported = {id(getattr(importlib.import_module(p), n)): f"{p}.{n}" for p, (own, _) in entries.items() for n in own}
    modules = all_modules()
    for stale in (folder / "modules").glob("*.rst"):  # a module renamed or removed since the last build
        if stale.stem != "index" and (stale.stem not in modules or stale.stem in API_PACKAGES):
            stale.unlink()
    for module in modules:
        if module not in API_PACKAGES:  # those have their package's page
            _write_if_changed(folder / "modules" / f"{module}.rst", module_page(module, exported))
    index = ["Modules", "=======", "", "Every module of the three packages, with the names defined there that the "
             "package roots do not export (those are linked to their pages). The packages themselves: "
             + ", ".join(f":doc:`{p} <../{p}>`" for p in API_PACKAGES) + ".", "", ".. toctree::",
             "   :maxdepth: 1", ""] + [f"   {m}" for m in modules if m not in API_PACKAGES]
    _write_if_changed(folder / "modules" / "index.rst", index)


def _write_if_changed(path: Path, lines: list[str]) -> None:
    text = "\n".join(lines) + "\n"
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


def all_modules() -> list[str]:
    """Every module and package of :data:`PROJECT` (imported), sorted."""
    import pkgutil

    out = []
    for package in PROJECT:
        root = importlib.import_module(package)
        out.append(package)
        for info in pkgutil.walk_packages(root.__path__, prefix=f"{package}."):
            if info.name.split(".")[-1].startswith("_"):
                continue
            importlib.import_module(info.name)
            out.append(info.name)
    return sorted(out)


def module_members(module: str) -> list[tuple[str, str]]:
    """(kind, name) of the public names defined in ``module``: classes, functions and constants.

    A class or function counts when its ``__module__`` is ``module``; a constant when the module
    assigns an UPPER_CASE name at its top level (read from the source).
    """
    import ast

    mod = importlib.import_module(module)
    out: list[tuple[str, str]] = []
    source = inspect.getsourcefile(mod)
    tree = ast.parse(Path(source).read_text()) if source else ast.Module(body=[], type_ignores=[])
    constants = []
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) \
            else []
        constants += [t.id for t in targets if isinstance(t, ast.Name) and t.id.isupper() and not t.id.startswith("_")]
    for name, obj in vars(mod).items():
        if name.startswith("_"):
            continue
        if inspect.isclass(obj) and obj.__module__ == module:
            out.append(("exception" if issubclass(obj, BaseException) else "class", name))
        elif inspect.isfunction(obj) and obj.__module__ == module:
            out.append(("function", name))
    out += [("data", name) for name in dict.fromkeys(constants) if hasattr(mod, name)]
    return out


def module_page(module: str, exported: dict[int, str]) -> list[str]:
    """The page of ``module``: its docstring, its own names (or links to their pages at a package root)."""
    mod = importlib.import_module(module)
    title = f"``{module}``"
    lines = [title, "=" * len(title), "", f".. automodule:: {module}", "   :no-members:", "",
             f".. currentmodule:: {module}", ""]
    linked = []
    for kind, name in module_members(module):
        obj = getattr(mod, name)
        home = exported.get(id(obj)) if not isinstance(obj, (int, float, str)) else None
        if home is not None and home != f"{module}.{name}":
            linked.append(f":py:obj:`{name} <{home}>`")
            continue
        lines += [f".. auto{kind}:: {name}"]
        if kind in ("class", "exception"):
            lines += ["   :members:", "   :show-inheritance:"]
        if kind == "data":
            lines += ["   :no-value:"]
        lines += [""]
    if linked:
        lines += ["Defined here, documented at the package root: " + ", ".join(linked) + ".", ""]
    return lines


# ---------------------------------------------------------------------------------------------- helpers


def _descriptions(obj: Any, section: str) -> dict[str, str]:
    """Name -> one-paragraph description from the numpydoc ``section`` of ``obj``'s docstring."""
    doc = NumpyDocString(inspect.getdoc(obj) or "")
    out: dict[str, str] = {}
    for item in doc[section]:
        text = " ".join(line.strip() for line in item.desc).strip()
        kind = item.type.strip()
        if not text and not kind:  # a name of a group whose description is on its last line
            continue
        for name in item.name.split(","):
            name = name.strip()
            if name:
                out[name] = (f"({kind}) " if kind else "") + text
    return out


def _literal(value: Any) -> str:
    if isinstance(value, float) and math.isinf(value):
        return "``inf``"
    if isinstance(value, str):
        return f'``"{value}"``'
    return f"``{value!r}``"


def _cell(text: str) -> str:
    """Text for a list-table cell on one line (its own lines joined; ``|`` outside literals escaped)."""
    parts = re.split(r"(``.+?``)", " ".join(str(text).split()))
    return "".join(part if part.startswith("``") else part.replace("|", "\\|") for part in parts) or "\\-"


def _list_table(title: str, css: str, headers: list[str], rows: Iterable[list[str]], widths: str) -> list[str]:
    lines = [f".. list-table:: {title}", "   :header-rows: 1", f"   :class: wmr-keys {css}",
             f"   :widths: {widths}", ""]
    for row in [headers, *rows]:
        lines.append(f"   * - {_cell(row[0])}")
        lines += [f"     - {_cell(c)}" for c in row[1:]]
    return lines + [""]


class _Generated(Directive):
    """A directive whose RST is generated (sections allowed: inserted into the input)."""

    has_content = False

    def lines(self) -> list[str]:  # pragma: no cover - overridden
        raise NotImplementedError

    def run(self) -> list[nodes.Node]:
        source = self.state_machine.input_lines.source(self.lineno - self.state_machine.input_offset - 1)
        self.state_machine.insert_input(StringList(self.lines(), source), source)
        return []

    def warn(self, message: str) -> None:
        LOG.warning(message, location=(self.state.document.settings.env.docname, self.lineno))


# ---------------------------------------------------------------------------------------------- solver options


def option_tables() -> dict[str, tuple[str, Any]]:
    """Solver name -> (controller, OptionTable), from the public tables of :mod:`mpc`."""
    import mpc

    tables = {name: ("NonlinearMPC", table) for name, table in mpc.SOLVER_OPTIONS.items()}
    tables["osqp"] = ("LinearMPC", mpc.OSQP_OPTIONS)
    return tables


def _target(option: Any) -> str:
    target = option.target
    if target is None:
        return "(the library itself)"
    if isinstance(target, str):
        return f"``{target}``"
    if isinstance(target, tuple):
        return ", ".join(f"``{t}``" for t in target)
    return "; ".join(f"{plugin}: " + ", ".join(f"``{t}``" for t in ((p,) if isinstance(p, str) else p))
                     for plugin, p in target.items())


def _allowed(option: Any) -> str:
    if option.choices is not None:
        return ", ".join(_literal(c) for c in option.choices)
    if option.type is float:
        return "positive, finite"
    if option.type is int:
        return f">= {option.minimum}"
    if option.type is bool:
        return "``True``, ``False``"
    return "\\-"


class SolverOptions(_Generated):
    """Every solver backend's options, one section and table each (``.. solver-options::``)."""

    def lines(self) -> list[str]:
        out: list[str] = []
        for solver, (controller, table) in option_tables().items():
            how = (f'``NonlinearMPC(..., solver="{solver}", options={{...}})``' if controller == "NonlinearMPC"
                   else "``LinearMPC(..., options={...})``")
            title = f"``{solver}`` options"
            out += [f".. _options-{solver}:", "", title, "-" * len(title), "",
                    f"Set with {how}; {len(table)} options.", ""]
            rows = []
            for key, option in table.items():
                if not option.help.strip():
                    self.warn(f"option {key!r} of {solver!r} has no help text")
                rows.append([f"``{key}``", option.type.__name__, _literal(option.default), _allowed(option),
                             _target(option), option.help])
            out += _list_table(f"Options of ``{solver}``", f"wmr-options-{solver}",
                               ["option", "type", "default", "allowed", "passed to", "what it does"], rows,
                               "14 6 8 14 18 40")
        return out


# ---------------------------------------------------------------------------------------------- scenario keys

#: Keys of a scenario table that are not fields of ``Scenario``.
SCENARIO_EXTRA = {
    "base": "A scenario to start from (built-in, or defined earlier in the file): the keys left out are its.",
    "path": "(str) The scenario's ``route``: a waypoint CSV file (header ``x,y``) relative to the TOML file, or a "
            "built-in path's name.",
}


class ScenarioKeys(_Generated):
    """Every key of a scenario TOML file (``.. scenario-keys::``)."""

    def lines(self) -> list[str]:
        from experiments.scenario_files import MPC_KEYS, PARAMS_KEYS, SCENARIO_KEYS
        from experiments.scenarios import ESTIMATOR_OPTIONS, ROBOTS, Scenario
        from models import REFERENCES
        from mpc import ExtendedKalmanFilter, MovingHorizonEstimator
        from mpc.config import MPCConfig

        out: list[str] = []
        described = {**_descriptions(Scenario, "Attributes"), **SCENARIO_EXTRA}
        defaults = {name: getattr(Scenario, name, None) for name in SCENARIO_KEYS}
        rows = []
        for key in SCENARIO_KEYS:
            if key not in described:
                self.warn(f"scenario key {key!r} has no description in Scenario's docstring")
            default = defaults.get(key)
            shown = "\\-" if key == "base" or default is None or callable(default) else _literal(default)
            rows.append([f"``{key}``", shown, described.get(key, "")])
        out += ["Keys of a scenario table", "------------------------", "", f"{len(SCENARIO_KEYS)} keys "
                "(:data:`experiments.scenario_files.SCENARIO_KEYS`); each is a field of "
                ":class:`experiments.Scenario` but ``base``.", ""]
        out += _list_table("Keys of a scenario table", "wmr-scenario-keys", ["key", "default", "what it sets"], rows,
                           "18 14 68")
        for robot, keys in PARAMS_KEYS.items():
            params = ROBOTS[robot].params
            text = _descriptions(params, "Attributes")
            title = f"``[name.model]`` and ``[name.plant]`` keys for ``robot = \"{robot}\"``"
            out += [title, "-" * len(title), "",
                    f"The fields of :class:`models.{params.__name__}`: ``model`` is what the controllers know, "
                    "``plant`` the simulated robot.", ""]
            rows = []
            for key in keys:
                if key not in text:
                    self.warn(f"{params.__name__}.{key} has no description in its docstring")
                rows.append([f"``{key}``", _literal(getattr(params(), key)), text.get(key, "")])
            out += _list_table(f"Parameters of {robot}", f"wmr-params-{robot}", ["key", "default", "what it is"],
                               rows, "18 14 68")
        text = _descriptions(MPCConfig, "Attributes")
        out += ["``[name.mpc]`` keys", "-------------------", "",
                "The fields of :class:`mpc.MPCConfig` but ``dt`` (the scenario's) and ``constraints`` "
                "(``obstacles`` at the top level).", ""]
        rows = []
        for key in MPC_KEYS:
            if key not in text:
                self.warn(f"MPCConfig.{key} has no description in its docstring")
            rows.append([f"``{key}``", _literal(getattr(MPCConfig(), key)), text.get(key, "")])
        out += _list_table("Keys of [name.mpc]", "wmr-mpc-keys", ["key", "default", "what it sets"], rows, "18 14 68")
        text = {**_descriptions(ExtendedKalmanFilter, "Parameters"),
                **{k: v for k, v in _descriptions(MovingHorizonEstimator, "Parameters").items()
                   if not v.startswith("As ")}}
        out += ["``estimator_options`` keys", "--------------------------", "",
                "Keyword arguments of the estimator (:class:`mpc.ExtendedKalmanFilter`, "
                ":class:`mpc.MovingHorizonEstimator`; ``horizon``, ``disturbance_bound`` and "
                "``gauss_newton_iterations`` are the MHE's).", ""]
        rows = []
        for key in ESTIMATOR_OPTIONS:
            if key not in text:
                self.warn(f"estimator option {key!r} has no description in the estimators' docstrings")
            rows.append([f"``{key}``", text.get(key, "")])
        out += _list_table("Keys of estimator_options", "wmr-estimator-keys", ["key", "what it sets"], rows, "22 78")
        out += ["``reference_options`` keys", "--------------------------", "",
                "Keyword arguments of the reference named by ``reference`` (:data:`models.REFERENCES`).", ""]
        rows = []
        for name, build in REFERENCES.items():
            parameters = inspect.signature(build).parameters
            args = ", ".join(f"``{p}``" + ("" if v.default is inspect.Parameter.empty else f" = {_literal(v.default)}")
                             for p, v in parameters.items())
            rows.append([f"``{name}``", args or "(none)"])
        out += _list_table("Options of each reference", "wmr-reference-keys", ["reference", "keys (defaults)"], rows,
                           "22 78")
        return out


# ---------------------------------------------------------------------------------------------- campaign keys

#: Keys of a campaign file that are not attributes of ``CampaignSpec``.
CAMPAIGN_EXTRA = {
    "scenario": "The base scenario: a name (built-in or of ``scenario_file``) or a table as in a scenario "
                "file (``base = ...`` and the fields to change).",
    "scenario_file": "A scenario TOML file (path relative to the campaign file) whose scenarios ``scenario`` "
                     "may name.",
    "controller": "Tables ``[controller.<name>]`` with the keys below: a controller's solver and options "
                  "(checked against the option tables).",
}
#: Keys of ``[controller.<name>]``.
CONTROLLER_DESCRIPTIONS = {
    "solver": "The NMPC's solver (``ipopt``, ``fatrop``, ``sqp``, ``rti``); the registry's default when omitted.",
    "options": "The solver's options (see :doc:`controllers`): unknown keys are rejected.",
}


class CampaignKeys(_Generated):
    """Every key of a campaign TOML file (``.. campaign-keys::``)."""

    def lines(self) -> list[str]:
        from experiments.campaign.sampling import DISTRIBUTIONS, SCENARIO_SAMPLED
        from experiments.campaign.spec import CAMPAIGN_KEYS, CONTROLLER_KEYS, PLANT_KEYS, CampaignSpec, PlantChoice

        out: list[str] = []
        text = {**_descriptions(CampaignSpec, "Attributes"), **CAMPAIGN_EXTRA}
        for stale in sorted(set(CAMPAIGN_EXTRA) - set(CAMPAIGN_KEYS)):
            self.warn(f"the docs describe campaign key {stale!r}, which the code no longer has")
        rows = []
        for key in CAMPAIGN_KEYS:
            if key not in text:
                self.warn(f"campaign key {key!r} has no description")
            rows.append([f"``{key}``", text.get(key, "")])
        out += ["Keys of a campaign file", "-----------------------", "",
                f"{len(CAMPAIGN_KEYS)} keys (:mod:`experiments.campaign.spec`).", ""]
        out += _list_table("Keys of a campaign file", "wmr-campaign-keys", ["key", "what it sets"], rows, "22 78")
        rows = []
        for key in CONTROLLER_KEYS:
            if key not in CONTROLLER_DESCRIPTIONS:
                self.warn(f"controller key {key!r} has no description")
            rows.append([f"``{key}``", CONTROLLER_DESCRIPTIONS.get(key, "")])
        out += ["``[controller.<name>]`` keys", "----------------------------", ""]
        out += _list_table("Keys of [controller.<name>]", "wmr-controller-keys", ["key", "what it sets"], rows,
                           "22 78")
        plant = _descriptions(PlantChoice, "Attributes")
        rows = []
        for key in PLANT_KEYS:
            if key not in plant:
                self.warn(f"campaign plant key {key!r} has no description in PlantChoice's docstring")
            rows.append([f"``{key}``", plant.get(key, "")])
        out += ["``[plant]`` keys", "----------------", ""]
        out += _list_table("Keys of [plant]", "wmr-plant-keys", ["key", "what it sets"], rows, "22 78")
        out += ["``[parameters]``: distributions", "-------------------------------", "",
                "Each entry is ``key = { dist = \"...\", ... }``; sampled keys: ``plant.<field>`` and "
                "``model.<field>`` (the robot's parameters, above), and "
                + ", ".join(f"``{k}``" for k in SCENARIO_SAMPLED) + ".", ""]
        rows = [[f"``{name}``", ", ".join(f"``{k}``" for k in required), ", ".join(f"``{k}``" for k in optional)]
                for name, (required, optional) in DISTRIBUTIONS.items()]
        out += _list_table("Distributions", "wmr-distributions", ["dist", "required keys", "optional keys"], rows,
                           "20 40 40")
        return out


# ---------------------------------------------------------------------------------------------- docstrings

_SECTION_NOTE = re.compile(r"^(\s*)((?:Instance |Class )?(?:Attributes|Parameters|Returns|Raises|Notes))"
                           r"(?: \((.+)\))?\s*$", re.IGNORECASE)


def plain_docstring(app: Sphinx, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    """Read the project's docstrings as the text they are written as, before numpydoc parses them.

    - ``|x|`` is an absolute value or a norm, never an RST substitution: bars outside inline
      literals and literal blocks are escaped;
    - a section title with a note or a qualifier (``Attributes (besides those of ReducedModel)``,
      ``Instance Attributes``) becomes the plain numpydoc title, the note a sentence before it.
    """
    literal_indent: int | None = None
    for i, line in enumerate(list(lines)):
        indent = len(line) - len(line.lstrip())
        if literal_indent is not None:
            if not line.strip() or indent > literal_indent:
                continue
            literal_indent = None
        if line.rstrip().endswith("::"):
            literal_indent = indent
        parts = re.split(r"(``.+?``)", line)
        lines[i] = "".join(part if part.startswith("``") else part.replace("|", "\\|") for part in parts)
    for i in range(len(lines) - 1):
        match = _SECTION_NOTE.match(lines[i])
        if match and set(lines[i + 1].strip()) == {"-"} and (match.group(3) or " " in match.group(2)):
            indent, title, note = match.groups()
            plain = title.split()[-1].capitalize()
            lines[i:i + 2] = [f"{indent}{title}" + (f" ({note})" if note else "") + ":", "", f"{indent}{plain}",
                              f"{indent}{'-' * len(plain)}"]
            break


# ---------------------------------------------------------------------------------------------- references


def _documented(env: Any) -> dict[int, str]:
    """id(object) -> the documented name of every object of the Python domain in the project."""
    cache = getattr(env, "_wmr_documented", None)
    if cache is not None:
        return cache
    out: dict[int, str] = {}
    for name, *_ in env.get_domain("py").objects.items():
        if name.split(".")[0] not in PROJECT:
            continue
        obj = _import(name)
        if obj is not None:
            out.setdefault(id(obj), name)
    env._wmr_documented = out
    return out


def _import(name: str) -> Any:
    """The object named ``name`` (a dotted path), or None."""
    parts = name.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj: Any = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        try:
            for attr in parts[cut:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return None
        return obj
    return None


#: Names the docstrings still use from before the reorganisation (mpc.controller, mpc.base, mpc.rti,
#: mpc.nlp) -> where they are now. Linked there; each is a docstring to correct in the code.
MOVED = {
    "mpc.controller.MPCController": "mpc.backends.MPCController",
    "mpc.controller.Backend.solve": "mpc.backends.Backend.solve",
    "mpc.base.StepResult": "mpc.StepResult",
    "mpc.base.SolverFailure": "mpc.SolverFailure",
    "mpc.rti": "mpc.backends.rti",
    "mpc.nlp": "mpc.backends.nlp",
}


def _attribute_owner(target: str, documented: dict[int, str]) -> str | None:
    """The documented class of ``pkg.Class.attr`` when ``attr`` is one of its attributes (a field, a
    name of its docstring's Attributes section, or any attribute): the class page describes it."""
    parent, _, attr = target.rpartition(".")
    owner = _import(parent)
    if not inspect.isclass(owner) or id(owner) not in documented:
        return None
    fields = getattr(owner, "__dataclass_fields__", {})
    if attr in fields or hasattr(owner, attr) or attr in _descriptions(owner, "Attributes"):
        return documented[id(owner)]
    return None


def resolve_reference(app: Sphinx, env: Any, node: Any, contnode: Any) -> Any:
    """Link a project reference written through a submodule or relative to a module to the object's page."""
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "")
    py = env.get_domain("py")
    if target in MOVED:
        kind = "mod" if node.get("reftype") == "mod" else "obj"
        return py.resolve_xref(env, node["refdoc"], app.builder, kind, MOVED[target], node, contnode)
    module = node.get("py:module") or ""
    candidates = [target] + [f"{module.rsplit('.', k)[0]}.{target}" for k in range(module.count(".") + 1)
                             if module] + [f"{p}.{target}" for p in PROJECT]
    documented = _documented(env)
    for candidate in candidates:
        if candidate.split(".")[0] not in PROJECT:
            continue
        obj = _import(candidate)
        if obj is None or inspect.ismodule(obj):
            continue
        name = documented.get(id(obj))
        if name is not None and name != target:
            return py.resolve_xref(env, node["refdoc"], app.builder, "obj", name, node, contnode)
    for candidate in candidates:
        owner = _attribute_owner(candidate, documented) if candidate.split(".")[0] in PROJECT else None
        if owner is not None:
            return py.resolve_xref(env, node["refdoc"], app.builder, "obj", owner, node, contnode)
    return None


def ignore_outside(app: Sphinx, env: Any, node: Any, contnode: Any) -> Any:
    """No warning for a reference outside the project (numpy, casadi, the standard library): plain text.

    Runs after :func:`resolve_reference`: a reference to the project (``mpc.X``, or a bare name that
    is a class or function of the project's module it is written in) that found no page stays a warning.
    """
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "")
    if target.split(".")[0] in PROJECT:
        return None
    module = node.get("py:module") or ""
    if module.split(".")[0] in PROJECT:
        obj = _import(f"{module}.{target}")
        if obj is not None and str(getattr(obj, "__module__", "")).split(".")[0] in PROJECT:
            return None
    return contnode


def setup(app: Sphinx) -> dict[str, Any]:
    app.connect("config-inited", write_api_pages)  # before Sphinx lists the source files
    app.connect("autodoc-process-docstring", plain_docstring, priority=100)  # before numpydoc (500)
    app.add_directive("solver-options", SolverOptions)
    app.add_directive("scenario-keys", ScenarioKeys)
    app.add_directive("campaign-keys", CampaignKeys)
    app.connect("missing-reference", resolve_reference, priority=400)
    app.connect("missing-reference", ignore_outside, priority=900)
    return {"parallel_read_safe": True, "parallel_write_safe": True, "version": "1"}
