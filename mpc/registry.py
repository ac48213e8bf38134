"""One registry of controllers (name -> factory), used by the CLI, the scenarios and the benchmark.

- :data:`CONTROLLERS`: ``open_loop``, ``nmpc`` (any solver of :data:`mpc.nonlinear.SOLVERS`),
  ``lmpc``; :func:`make_controller` builds one by name.
- :data:`VARIANTS`: named (controller, solver, options) settings, e.g. ``rti-codegen``;
  :func:`make_variant` builds one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from models.reference import Reference
from models.robot import Robot

from .config import MPCConfig
from .contract import Controller
from .linear import LinearMPC
from .nonlinear import SOLVERS, NonlinearMPC
from .open_loop import OpenLoop


@dataclass(frozen=True)
class ControllerEntry:
    """A controller the registry can build.

    Attributes
    ----------
    description : str
    factory : callable
        ``factory(model, reference, config, solver, options, on_failure) -> Controller``.
    solvers : tuple of str
        Solver names it accepts (empty: none).
    """

    description: str
    factory: Callable[..., Controller]
    solvers: tuple[str, ...] = ()


def _open_loop(model, reference, config, solver, options, on_failure):
    if options:
        raise ValueError(f"open_loop takes no options; got {sorted(options)}")
    return OpenLoop(model, reference, config)


def _nmpc(model, reference, config, solver, options, on_failure):
    return NonlinearMPC(model, reference, config, solver=solver or "ipopt", options=options, on_failure=on_failure)


def _lmpc(model, reference, config, solver, options, on_failure):
    return LinearMPC(model, reference, config, options=options, on_failure=on_failure)


CONTROLLERS: dict[str, ControllerEntry] = {
    "open_loop": ControllerEntry("inverse-dynamics feedforward only (the textbook's experiment)", _open_loop),
    "nmpc": ControllerEntry("nonlinear MPC, multiple shooting in CasADi", _nmpc, SOLVERS),
    "lmpc": ControllerEntry("linearised (LTV) MPC solved by OSQP", _lmpc),
}


def make_controller(name: str, model: Robot, reference: Reference, config: MPCConfig | None = None, *,
                    solver: str | None = None, options: Mapping[str, Any] | None = None,
                    on_failure: str = "fallback") -> Controller:
    """Build the controller called ``name`` (a key of :data:`CONTROLLERS`).

    ``solver`` picks the NMPC's solver (default ipopt) and is refused by
    controllers without solvers; ``options`` are the controller's options.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"controller={name!r}: expected one of {tuple(CONTROLLERS)}")
    entry = CONTROLLERS[name]
    if solver is not None and solver not in entry.solvers:
        raise ValueError(f"controller {name!r} takes no solver {solver!r}"
                         + (f"; expected one of {entry.solvers}" if entry.solvers else ""))
    return entry.factory(model, reference, MPCConfig() if config is None else config, solver, options, on_failure)


@dataclass(frozen=True)
class Variant:
    """A named controller setting (benchmark variants)."""

    controller: str
    solver: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)

    def build(self, model: Robot, reference: Reference, config: MPCConfig) -> Controller:
        """The controller of this setting."""
        return make_controller(self.controller, model, reference, config, solver=self.solver,
                               options=dict(self.options))


VARIANTS: dict[str, Variant] = {
    **{solver: Variant("nmpc", solver) for solver in SOLVERS},
    "rti-codegen": Variant("nmpc", "rti", {"codegen": True}),
    "lmpc": Variant("lmpc"),
}


def make_variant(name: str, model: Robot, reference: Reference, config: MPCConfig) -> Controller:
    """Build the controller of variant ``name`` (a key of :data:`VARIANTS`)."""
    if name not in VARIANTS:
        raise ValueError(f"variant={name!r}: expected one of {tuple(VARIANTS)}")
    return VARIANTS[name].build(model, reference, config)
