"""One registry of controllers, and :class:`ControllerSpec`, the one description of a controller setting.

- :data:`CONTROLLERS`: ``open_loop``, ``nmpc`` (any solver of :data:`mpc.nonlinear.SOLVERS`),
  ``lmpc``, ``mpcc`` (path following, ``rti``, ``rti-c`` or ``ipopt``), each with what it can do (its solvers,
  its option tables, whether it uses the state);
- :class:`ControllerSpec`: (name, solver, options), validated when made, built by
  :meth:`ControllerSpec.build`: the scenarios, ``compare``, the benchmark and the campaigns all
  describe their controllers with it, so no code outside this module branches on a name;
- :data:`VARIANTS`: named specs (the benchmark's variants, e.g. ``rti-codegen``, ``rti-c``);
- :data:`LMPC_COMPILED_SOLVER` (``lmpc-c``): the LMPC as exported C (variant ``lmpc-c``);
- :data:`COMPILED_SOLVERS`: the NMPC's and the MPCC's solvers that run as exported C (``rti-c``: the RTI, or
  the MPCC's RTI with its path-following step, through :class:`mpc.export.CompiledController`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable, Mapping

from models.reference import Reference
from models.robot import Robot
from models.timing import PathReference

from .backends import NLP_BACKENDS, Backend, OSQPBackend
from .config import MPCConfig
from .contract import Controller
from .linear import LinearMPC
from .nonlinear import SOLVERS, NonlinearMPC
from .open_loop import OpenLoop
from .options import OptionTable
from .path_following import PATH_BACKENDS, PathFollowingMPC


@dataclass(frozen=True)
class ControllerEntry:
    """A controller the registry can build.

    Attributes
    ----------
    description : str
    factory : callable
        ``factory(model, reference, config, solver, options, on_failure) -> Controller``.
    backends : mapping
        Solver name -> backend class (its options and capabilities); the key None for a
        controller without a solver choice; empty for a controller without a backend.
    default_solver : str or None
        The solver used when none is given.
    needs_state : bool
        False for a controller that ignores the measured state (open loop: no estimator, it is
        the baseline the feedback controllers are compared against).
    compensates_drive : bool
        True when the controller models the drive of ``MPCConfig`` (input delay, actuator lag,
        torque-rate limit: every MPC); the comparisons run it with and without.
    follows_path : bool
        True for a path-following controller: its reference must be a path's
        (a ``models.PathReference``), and the comparisons run it only on the scenarios made for it.
    """

    description: str
    factory: Callable[..., Controller]
    backends: Mapping[str | None, type[Backend]] = field(default_factory=dict)
    default_solver: str | None = None
    needs_state: bool = True
    compensates_drive: bool = True
    follows_path: bool = False

    @property
    def solvers(self) -> tuple[str, ...]:
        """Solver names it accepts (empty: none)."""
        return tuple(name for name in self.backends if name is not None)

    def backend(self, solver: str | None) -> type[Backend] | None:
        """The backend class that ``solver`` (None: the default) selects, None without a backend."""
        return self.backends.get(self.default_solver if solver is None else solver)

    def options(self, solver: str | None) -> OptionTable | None:
        """The option table of ``solver`` (None: the controller takes no options)."""
        backend = self.backend(solver)
        return None if backend is None else backend.options


def _open_loop(model, reference, config, solver, options, on_failure):
    return OpenLoop(model, reference, config)


#: NMPC and MPCC solvers run as exported C: name -> the Python solver that is exported (its options and
#: capabilities).
COMPILED_SOLVERS: dict[str, str] = {"rti-c": "rti"}
#: The LMPC's solver that runs as exported C (:meth:`mpc.LinearMPC.export_c`, OSQP's embedded code).
LMPC_COMPILED_SOLVER = "lmpc-c"


def _nmpc(model, reference, config, solver, options, on_failure):
    if solver in COMPILED_SOLVERS:
        from .export import compile_controller  # (the export imports the backends, not the registry)

        source = NonlinearMPC(model, reference, config, solver=COMPILED_SOLVERS[solver], options=options)
        return compile_controller(source, on_failure=on_failure)
    return NonlinearMPC(model, reference, config, solver=solver, options=options, on_failure=on_failure)


def _mpcc(model, reference, config, solver, options, on_failure):
    if not isinstance(reference, PathReference):
        raise ValueError(f"mpcc follows a path: its reference must be a models.PathReference (a scenario with a "
                         f"route); got {type(reference).__name__} {getattr(reference, 'name', '')!r}")
    if solver in COMPILED_SOLVERS:
        from .export import compile_controller  # (export_path, for a path-following controller)

        source = PathFollowingMPC(model, reference, config, solver=COMPILED_SOLVERS[solver], options=options)
        return compile_controller(source, on_failure=on_failure)
    return PathFollowingMPC(model, reference, config, solver=solver, options=options, on_failure=on_failure)


def _lmpc(model, reference, config, solver, options, on_failure):
    if solver == LMPC_COMPILED_SOLVER:
        from .export import compile_controller

        return compile_controller(LinearMPC(model, reference, config, options=options), on_failure=on_failure)
    return LinearMPC(model, reference, config, options=options, on_failure=on_failure)


_NMPC_BACKENDS: dict[str | None, type[Backend]] = {name: cls for name, cls in NLP_BACKENDS.items()}
_MPCC_BACKENDS: dict[str | None, type[Backend]] = {name: cls for name, cls in PATH_BACKENDS.items()}
_NMPC_BACKENDS.update({name: NLP_BACKENDS[source] for name, source in COMPILED_SOLVERS.items()})
_MPCC_BACKENDS.update({name: PATH_BACKENDS[source] for name, source in COMPILED_SOLVERS.items()})

CONTROLLERS: dict[str, ControllerEntry] = {
    "open_loop": ControllerEntry("inverse-dynamics feedforward only (the textbook's experiment)", _open_loop,
                                 needs_state=False, compensates_drive=False),
    "nmpc": ControllerEntry("nonlinear MPC, multiple shooting in CasADi", _nmpc, _NMPC_BACKENDS, "ipopt"),
    "lmpc": ControllerEntry("linearised (LTV) MPC solved by OSQP", _lmpc,
                            {None: OSQPBackend, LMPC_COMPILED_SOLVER: OSQPBackend}),
    "mpcc": ControllerEntry("path following (MPCC): progress as a virtual state, contouring and lag errors",
                            _mpcc, _MPCC_BACKENDS, "rti", follows_path=True),
}
#: The solvers of ``nmpc`` (the Python ones of :data:`mpc.nonlinear.SOLVERS` and the compiled ones).
NMPC_SOLVERS: tuple[str, ...] = CONTROLLERS["nmpc"].solvers


@dataclass(frozen=True, eq=False)
class ControllerSpec:
    """A controller setting: a registry name, its solver and options; checked when made.

    Parameters
    ----------
    name : str
        A key of :data:`CONTROLLERS`.
    solver : str, optional
        One of the controller's solvers (None: its default); refused by a controller without solvers.
    options : mapping, optional
        The backend's options (its :class:`mpc.backends.OptionTable`: unknown keys raise ValueError,
        wrong types :class:`mpc.OptionTypeError`); refused by a controller without options.
    """

    name: str
    solver: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.name not in CONTROLLERS:
            raise ValueError(f"controller={self.name!r}: expected one of {tuple(CONTROLLERS)}")
        entry = CONTROLLERS[self.name]
        if self.solver is not None and self.solver not in entry.solvers:
            raise ValueError(f"solver = {self.solver!r}: " + (f"expected one of {entry.solvers}" if entry.solvers
                                                               else f"controller {self.name!r} takes no solver"))
        if not isinstance(self.options, Mapping):
            raise TypeError(f"options must be a mapping; got {self.options!r}")
        table = entry.options(self.solver)
        if table is None:
            if self.options:
                raise ValueError(f"{self.name} takes no options; got {sorted(self.options)}")
        else:
            table.validate(self.options, self.label)
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))

    @property
    def entry(self) -> ControllerEntry:
        """The registry entry of :attr:`name`."""
        return CONTROLLERS[self.name]

    @property
    def backend(self) -> type[Backend] | None:
        """The backend class this setting builds (its options and capabilities), None without one."""
        return self.entry.backend(self.solver)

    @property
    def needs_state(self) -> bool:
        """False for a controller that ignores the measured state (open loop)."""
        return self.entry.needs_state

    @property
    def compensates_drive(self) -> bool:
        """True for a controller that models the drive of ``MPCConfig`` (every MPC)."""
        return self.entry.compensates_drive

    @property
    def follows_path(self) -> bool:
        """True for a path-following controller (its reference a path's)."""
        return self.entry.follows_path

    @property
    def compiled(self) -> bool:
        """True for a setting that runs as exported C (a solver of :data:`COMPILED_SOLVERS`, or the LMPC's
        :data:`LMPC_COMPILED_SOLVER`)."""
        return self.solver in COMPILED_SOLVERS or (self.name == "lmpc" and self.solver == LMPC_COMPILED_SOLVER)

    @property
    def label(self) -> str:
        """``name`` with the solver in parentheses when one is chosen or defaulted."""
        solver = self.solver if self.solver is not None else self.entry.default_solver
        return self.name if solver is None else f"{self.name} ({solver})"

    def with_solver(self, solver: str | None) -> ControllerSpec:
        """This setting with ``solver`` where the controller takes that solver (the others unchanged)."""
        if solver is None or solver not in self.entry.solvers or solver == self.solver:
            return self
        return ControllerSpec(self.name, solver, self.options)

    def build(self, model: Robot, reference: Reference, config: MPCConfig | None = None, *,
              on_failure: str = "fallback") -> Controller:
        """The controller of this setting for ``model`` tracking ``reference``."""
        solver = self.solver if self.solver is not None else self.entry.default_solver
        return self.entry.factory(model, reference, MPCConfig() if config is None else config, solver,
                                  dict(self.options), on_failure)

    def plain(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"name": self.name, "solver": self.solver, "options": dict(self.options)}

    def _key(self) -> tuple:
        return self.name, self.solver, tuple(sorted((k, repr(v)) for k, v in self.options.items()))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ControllerSpec) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())


def make_controller(name: str, model: Robot, reference: Reference, config: MPCConfig | None = None, *,
                    solver: str | None = None, options: Mapping[str, Any] | None = None,
                    on_failure: str = "fallback") -> Controller:
    """Build the controller called ``name`` (a key of :data:`CONTROLLERS`): ``ControllerSpec(...).build(...)``.

    ``solver`` picks the NMPC's solver (default ipopt) and is refused by
    controllers without solvers; ``options`` are the controller's options.
    """
    return ControllerSpec(name, solver, options or {}).build(model, reference, config, on_failure=on_failure)


VARIANTS: dict[str, ControllerSpec] = {
    **{solver: ControllerSpec("nmpc", solver) for solver in SOLVERS},
    "rti-codegen": ControllerSpec("nmpc", "rti", {"codegen": True}),
    "rti-c": ControllerSpec("nmpc", "rti-c"),
    "lmpc": ControllerSpec("lmpc"),
    "lmpc-c": ControllerSpec("lmpc", LMPC_COMPILED_SOLVER),
}


def make_variant(name: str, model: Robot, reference: Reference, config: MPCConfig) -> Controller:
    """Build the controller of variant ``name`` (a key of :data:`VARIANTS`)."""
    if name not in VARIANTS:
        raise ValueError(f"variant={name!r}: expected one of {tuple(VARIANTS)}")
    return VARIANTS[name].build(model, reference, config)
