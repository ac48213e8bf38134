"""Meta-test of every backend's option table: documented, checked, and reaching its solver.

For each declared option: it has a help text and a default of its type; an
unknown key is refused (with a hint for a near miss); a value of the wrong type
raises TypeError; a non-default value arrives in the solver's own option
dictionary at the option's declared target, for every solver plugin the
backend drives, or (for the options the library acts on itself) changes what
the backend does.
"""

import numpy as np
import pytest

from models import diff_drive, figure_eight
from mpc import MPCConfig, NonlinearMPC, Status, TrackingProblem
from mpc.backends.osqp import OSQPBackend
from mpc.backends.rti import RTI_QP_SOLVERS, RTIBackend
from mpc.errors import OptionTypeError
from mpc.nonlinear import BACKENDS
from mpc.options import nested_get

MODEL, REF = diff_drive(), figure_eight()
PROBLEM = TrackingProblem(MODEL, REF, MPCConfig(horizon=5))
ALL = {**BACKENDS, "lmpc": OSQPBackend}
#: Options the library acts on itself (no solver key), with the test that shows their effect.
LIBRARY_OPTIONS = {
    ("ipopt", "warm_start"): "test_warm_start_reaches_ipopt_and_fatrop",
    ("fatrop", "warm_start"): "test_warm_start_reaches_ipopt_and_fatrop",
    ("rti", "qp_solver"): "test_qp_solver_is_the_conic_plugin",
    ("rti", "bounded_qp"): "test_the_qp_iteration_cap_acts_on_every_qp_solver",
    ("rti", "codegen"): "tests/mpc/test_nonlinear.py::test_codegen_matches_interpreted",
    ("rti", "active_set_iter"): "tests/mpc/test_rti_active_set.py::test_an_active_set_that_does_not_settle_goes_to_the_"
                                "bounded_qp",
    ("fatrop", "max_wall_time"): "tests/mpc/test_faults.py::test_fatrop_cannot_hang_a_step",
    ("fatrop", "deadline"): "tests/mpc/test_faults.py::test_fatrop_cannot_hang_a_step",
    ("rti", "reinit_distance"): "tests/mpc/test_faults.py::test_the_rti_comes_back_from_seven_metres",
    ("rti", "reuse_jacobians"): "tests/mpc/test_rti_shifted_step.py::test_the_shifted_steps_track_as_the_fresh_ones",
    ("rti", "reuse_drift"): "tests/mpc/test_rti_shifted_step.py::test_a_plan_that_moved_more_than_reuse_drift_"
                            "evaluates_everything",
    ("lmpc", "max_linearisation_error"): "tests/mpc/test_faults.py::test_the_lmpc_flags_a_state_that_has_left_"
                                         "its_linearisation",
    ("lmpc", "max_state_error"): "tests/mpc/test_faults.py::test_the_lmpc_flags_a_state_that_has_left_"
                                 "its_linearisation",
    ("lmpc", "far_linearisation"): "tests/mpc/test_linear_rollout.py::test_the_lmpc_comes_back_from_seven_metres",
}


def plugins(name, backend):
    """The solver plugins a backend drives (their names as in the option targets)."""
    if backend is RTIBackend:
        return (*RTI_QP_SOLVERS, "condensed")
    return (getattr(backend, "plugin", "osqp"),)


def other_value(opt):
    """A valid value different from the default."""
    if opt.type is bool:
        return not opt.default
    if opt.type is str:
        return next(c for c in opt.choices if c != opt.default)
    if opt.type is int:
        return opt.default + 3
    return opt.default * 2.5


def wrong_type(opt):
    return 1 if opt.type in (bool, str) else "three"


@pytest.mark.parametrize("name", list(ALL))
def test_every_option_is_documented_with_a_default_of_its_type(name):
    table = ALL[name].options
    assert len(table) > 0
    for key, opt in table.items():
        assert opt.help and len(opt.help) > 10, (name, key)
        assert isinstance(opt.default, opt.type) and not (opt.type is int and isinstance(opt.default, bool))
        if opt.choices is not None:
            assert opt.default in opt.choices


@pytest.mark.parametrize("name", list(ALL))
def test_unknown_keys_and_wrong_types_are_refused(name):
    table = ALL[name].options
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['no_such_option'\]"):
        table.validate({"no_such_option": 1}, name)
    first = next(iter(table))
    with pytest.raises(ValueError, match=f"did you mean '{first}'"):
        table.validate({first + "x": table[first].default}, name)
    for key, opt in table.items():
        with pytest.raises(TypeError, match=key):
            table.validate({key: wrong_type(opt)}, name)
        with pytest.raises(OptionTypeError):  # also a ValueError for callers that catch those
            table.validate({key: wrong_type(opt)}, name)


@pytest.mark.parametrize("name", list(ALL))
def test_every_option_reaches_its_solver_or_is_acted_on_by_the_library(name):
    backend = ALL[name]
    for key, opt in backend.options.items():
        targeted = [p for p in plugins(name, backend) if opt.targets_for(p)]
        if not targeted:
            assert (name, key) in LIBRARY_OPTIONS, f"{name}.{key} reaches no solver and no test shows its effect"
            continue
        # an option meant for the solver reaches every plugin the backend drives (the daqp gap would fail)
        assert targeted == list(plugins(name, backend)), (name, key, targeted)
        value = other_value(opt)
        for plugin in targeted:
            chosen = {"qp_solver": plugin} if plugin in RTI_QP_SOLVERS else {}
            values = {key: value, **(chosen if backend is RTIBackend else {})}
            built = backend(PROBLEM, backend.options.validate(values, name))
            for path in opt.targets_for(plugin):
                assert nested_get(built.solver_options, path) == value, (name, key, plugin, path)


def test_qp_solver_is_the_conic_plugin():
    for plugin in RTI_QP_SOLVERS:
        built = RTIBackend(PROBLEM, RTIBackend.options.validate({"qp_solver": plugin}, "rti"))
        assert built.solver.class_name().lower().startswith(plugin) and built.qp_solver == plugin
    auto = RTIBackend(PROBLEM, RTIBackend.options.validate({}, "rti"))
    assert auto.qp_solver == "hpipm" and auto.solver.class_name().lower().startswith("hpipm")
    soft = TrackingProblem(MODEL, REF, MPCConfig(horizon=5, state_upper=[1.5, np.inf, np.inf, np.inf, np.inf]))
    assert RTIBackend(soft, RTIBackend.options.validate({}, "rti")).qp_solver == "daqp"


def test_warm_start_reaches_ipopt_and_fatrop():
    on = BACKENDS["ipopt"](PROBLEM, BACKENDS["ipopt"].options.validate({"warm_start": True}, "ipopt"))
    off = BACKENDS["ipopt"](PROBLEM, BACKENDS["ipopt"].options.validate({"warm_start": False}, "ipopt"))
    assert on.solver_options["ipopt"]["warm_start_init_point"] == "yes"
    assert "warm_start_init_point" not in off.solver_options["ipopt"]
    # fatrop: the previous multipliers are passed only with warm_start (fewer iterations on the second step)
    x = np.asarray(MODEL.state_from_axle(REF.sample([0.0])[0, :5])).ravel() + [0.02, 0, 0.05, 0, 0]
    iterations = {}
    for warm in (True, False):
        ctrl = NonlinearMPC(MODEL, REF, MPCConfig(horizon=5), solver="fatrop", options={"warm_start": warm})
        ctrl.step(x, 0.0)
        iterations[warm] = ctrl.step(x, 0.033).iterations
    assert iterations[True] <= iterations[False]


@pytest.mark.parametrize("plugin", [*RTI_QP_SOLVERS, "condensed"])
def test_the_qp_iteration_cap_acts_on_every_qp_solver(plugin):
    """With an active torque bound the RTI solves its QP: a cap of one iteration fails it, the default does not."""
    cfg = MPCConfig(horizon=10, torque_limit=1e-3)
    x = np.asarray(MODEL.state_from_axle(REF.sample([0.0])[0, :5])).ravel() + [0.05, -0.05, 0.2, 0, 0]
    which = ({"bounded_qp": "condensed"} if plugin == "condensed" else {"bounded_qp": "sparse", "qp_solver": plugin})
    which["active_set_iter"] = 0  # straight to the QP solver
    capped = NonlinearMPC(MODEL, REF, cfg, solver="rti", options={**which, "max_qp_iter": 1})
    # (osqp at its 1e-9 tolerances needs about 2000 ADMM iterations here, beyond the default cap of 1000)
    free = NonlinearMPC(MODEL, REF, cfg, solver="rti", options={**which, "max_qp_iter": 10000})
    solved = free.step(x, 0.0)
    assert solved.status is Status.SOLVED
    assert ("condensed QP" in solved.message) == (plugin == "condensed")
    assert capped.step(x, 0.0).status is Status.FAILED_FALLBACK
