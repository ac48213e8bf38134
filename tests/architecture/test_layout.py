"""The layout's rules, checked on the source: no import cycle, small modules, no branching on controller names,
one way of dependencies (models <- mpc <- experiments), the public API where a user looks for it."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("models", "mpc", "experiments")
MAX_LINES = 600


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """Modules of the three packages that ``name`` imports anywhere (module level, functions, TYPE_CHECKING)."""
    is_package = path.name == "__init__.py"
    package = name.split(".") if is_package else name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            # `from pkg import sub` imports the submodule pkg.sub when there is one
            targets = [f"{module}.{a.name}" if f"{module}.{a.name}" in MODULES else module for a in node.names]
        else:
            continue
        found.update(t for t in targets if t in MODULES and t != name)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def test_the_graph_is_read_from_every_module():
    assert len(MODULES) > 60
    assert "mpc.backends.base" in GRAPH["mpc.backends.skeleton"]
    assert "experiments.errors" in GRAPH["experiments.cli.commands"]


def test_no_import_cycle_between_modules():
    """A package's __init__ that presents its own submodules is not a cycle with them; any other loop is."""

    def edges(name: str) -> set[str]:
        return {t for t in GRAPH[name] if not (MODULES[name].name == "__init__.py" and t.startswith(name + "."))}

    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(name: str, stack: list[str]) -> None:
        state[name] = 1
        for target in sorted(edges(name)):
            if state.get(target) == 1:
                cycles.append(stack[stack.index(target):] + [target])
            elif target not in state:
                visit(target, stack + [target])
        state[name] = 2

    for name in sorted(GRAPH):
        if name not in state:
            visit(name, [name])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


@pytest.mark.parametrize("lower, upper", [("models", "mpc"), ("models", "experiments"), ("mpc", "experiments")])
def test_dependencies_point_one_way(lower, upper):
    wrong = {name: sorted(t for t in targets if t.split(".")[0] == upper)
             for name, targets in GRAPH.items() if name.split(".")[0] == lower}
    assert not {k: v for k, v in wrong.items() if v}


def test_models_import_no_solver():
    solvers = re.compile(r"^\s*(import|from)\s+(osqp|daqp|scipy\.optimize)\b", re.M)
    assert not [n for n, p in MODULES.items() if n.startswith("models") and solvers.search(p.read_text())]


def test_no_source_file_over_the_limit():
    long = {n: len(p.read_text().splitlines()) for n, p in MODULES.items()}
    assert not {n: c for n, c in long.items() if c > MAX_LINES}


def test_no_code_branches_on_a_controller_name_outside_the_registry():
    names = r"\"(nmpc|lmpc|open_loop)\""
    pattern = re.compile(rf"(==|!=)\s*{names}|{names}\s*(==|!=)|\bin\s*\([^)]*{names}")
    hits = [f"{n}: {line.strip()}" for n, p in MODULES.items() if n != "mpc.registry"
            for line in p.read_text().splitlines() if pattern.search(line)]
    assert not hits


def test_no_private_name_is_imported_across_modules():
    hits = []
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in PACKAGES + ("",):
                hits += [f"{name}: {a.name}" for a in node.names if a.name.startswith("_") and a.name != "__doc__"]
    assert not hits


def test_every_package_declares_its_public_names():
    packages = [n for n, p in MODULES.items() if p.name == "__init__.py"]
    assert not [n for n in packages if "__all__" not in MODULES[n].read_text()]


def test_the_first_names_a_user_reaches_for_are_at_the_package_roots():
    import experiments
    import mpc
    from experiments import ClosedLoopRecord, compute_metrics, run_closed_loop, start_state  # noqa: F401
    from models import PoseSensor, diff_drive
    from mpc import ExtendedKalmanFilter, MovingHorizonEstimator

    for name in experiments.__all__:
        assert getattr(experiments, name) is not None
    for name in mpc.__all__:
        assert getattr(mpc, name) is not None
    model, x0 = diff_drive(), [0.0, 0.0, 0.0, 0.0, 0.0]
    for estimator in (ExtendedKalmanFilter, MovingHorizonEstimator):
        assert isinstance(estimator(model, PoseSensor(2e-3, 0.01), 0.033, x0=x0), mpc.Estimator)
    assert not isinstance(object(), mpc.Estimator)


def test_every_public_exception_is_importable_from_its_package_root():
    import experiments
    import mpc

    for package in (mpc, experiments):
        errors = __import__(f"{package.__name__}.errors", fromlist=["*"])
        classes = [v for k, v in vars(errors).items() if isinstance(v, type) and issubclass(v, BaseException)
                   and v.__module__ == errors.__name__]
        assert classes
        assert all(getattr(package, c.__name__) is c for c in classes)
