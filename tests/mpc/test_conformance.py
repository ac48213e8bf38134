"""One contract, every registered controller (and every estimator with it): the same checks for all.

Each controller of :data:`mpc.VARIANTS` plus the open loop, built on the differential drive and the
figure-eight at a short horizon, must: return inputs and plans of the model's sizes; take its time
from the caller (no hidden clock: the same (x, t) after a reset gives the same input, and a time that
is not a number is refused); give after ``reset()`` what a freshly built controller gives; refuse
wrong sizes, NaN and non-numbers naming the argument; and serialise calls from two threads (each
step whole: the inputs equal those of the same steps made one after another).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from models import PoseSensor, diff_drive, figure_eight, sample_reference
from mpc import (
    VARIANTS,
    Controller,
    ControllerSpec,
    Estimator,
    ExtendedKalmanFilter,
    MovingHorizonEstimator,
    MPCConfig,
    Status,
)

MODEL = diff_drive()
REFERENCE = figure_eight()
CONFIG = MPCConfig(horizon=8)
# every variant but the compiled ones (the RTI's Functions in C, the exported RTI: their own tests compile them)
SPECS = {name: spec for name, spec in VARIANTS.items() if not spec.options.get("codegen") and not spec.compiled}
SPECS["open_loop"] = ControllerSpec("open_loop")
DT = CONFIG.dt


def _start(offset=(0.02, -0.02, 0.1)) -> np.ndarray:
    x = sample_reference(MODEL, REFERENCE, np.array([0.0])).state[0].copy()
    x[:3] += offset
    return x


def _run(ctrl: Controller, steps: int, x0: np.ndarray) -> np.ndarray:
    """Inputs of ``steps`` steps along the model's own RK4 prediction from x0 (a repeatable loop)."""
    from models import discrete_map

    F = discrete_map(MODEL, DT, "rk4", 2)
    x, out = x0, []
    for k in range(steps):
        u = ctrl.step(x, k * DT).u
        out.append(u)
        x = np.asarray(F(x, u)).ravel()
    return np.array(out)


@pytest.fixture(scope="module", params=sorted(SPECS))
def built(request):
    spec = SPECS[request.param]
    return spec, spec.build(MODEL, REFERENCE, CONFIG)


def test_it_keeps_the_controller_protocol_and_the_sizes(built):
    spec, ctrl = built
    assert isinstance(ctrl, Controller)
    ctrl.reset()
    res = ctrl.step(_start(), 0.0)
    assert res.u.shape == (MODEL.nu,) and np.isfinite(res.u).all()
    assert isinstance(res.status, Status) and res.status.ok
    assert res.t == 0.0 and res.solve_time >= 0 and res.failures == 0
    if spec.needs_state:
        assert res.x_pred.shape == (CONFIG.horizon + 1, MODEL.nx)
        assert res.u_pred.shape == (CONFIG.horizon, MODEL.nu)
        np.testing.assert_array_equal(res.u_pred[0], res.u)


def test_reset_gives_the_freshly_built_controller(built):
    spec, ctrl = built
    x0 = _start()
    ctrl.reset()
    first = _run(ctrl, 6, x0)
    ctrl.reset()
    again = _run(ctrl, 6, x0)
    fresh = _run(spec.build(MODEL, REFERENCE, CONFIG), 6, x0)
    np.testing.assert_array_equal(again, first)
    np.testing.assert_array_equal(fresh, first)


def test_time_comes_from_the_caller(built):
    spec, ctrl = built
    x0 = _start()
    ctrl.reset()
    late = ctrl.step(x0, 3.0).u  # no hidden clock: a cold step at t = 3 s
    ctrl.reset()
    np.testing.assert_array_equal(ctrl.step(x0, 3.0).u, late)
    for bad in (float("nan"), float("inf"), "1.0", None, True):
        with pytest.raises(ValueError, match="t must be"):
            ctrl.step(x0, bad)


@pytest.mark.parametrize("bad, match", [(np.zeros(4), "entries"), (np.full(5, np.nan), "finite"),
                                        ([0, 0, 0, 0, "a"], "real numbers"), ([True] * 5, "real numbers")])
def test_bad_states_are_refused_naming_x(built, bad, match):
    _, ctrl = built
    with pytest.raises(ValueError, match=match) as err:
        ctrl.step(bad, 0.0)
    assert str(err.value).startswith("x ")


def test_a_bad_disturbance_is_refused(built):
    _, ctrl = built
    with pytest.raises(ValueError, match="disturbance"):
        ctrl.step(_start(), 0.0, disturbance=np.zeros(3))


def test_two_threads_get_whole_steps(built):
    """Two threads stepping one controller at the same times: every call is a whole step (serialised)."""
    spec, ctrl = built
    x0 = _start()
    times = [0.0, 0.5, 1.0, 1.5]  # not consecutive samples: each step is cold, so the order does not matter
    ctrl.reset()
    alone = {t: ctrl.step(x0, t).u for t in times}
    results: dict[tuple[int, float], np.ndarray] = {}
    errors: list[BaseException] = []

    def worker(i: int) -> None:
        try:
            for t in times:
                results[(i, t)] = ctrl.step(x0, t).u
        except BaseException as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(2)]
    ctrl.reset()
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=120)
    assert not errors and len(results) == 2 * len(times)
    # OSQP warm starts from its last iterate whatever the clock says: interleaved calls start it elsewhere, so
    # the LMPC's inputs agree to its tolerances only (2 % of the limit); the others' to round-off
    tol = 2e-2 * float(np.max(MODEL.default_torque_limit)) if spec.name == "lmpc" else 1e-9
    for (_, t), u in results.items():
        np.testing.assert_allclose(u, alone[t], atol=tol, rtol=0)


@pytest.mark.parametrize("estimator", [ExtendedKalmanFilter, MovingHorizonEstimator])
def test_every_estimator_keeps_its_protocol_with_every_feedback_controller(estimator):
    """The estimators' contract: sizes, the clock from the caller, reset to the start, bad input refused."""
    x0 = _start()
    est = estimator(MODEL, PoseSensor(2e-3, 0.01), DT, x0=x0)
    assert isinstance(est, Estimator) and est.t is None
    y = x0[:3]
    first = est.update(y, None, 0.0)
    assert first.x.shape == (MODEL.nx,) and first.d.shape == (MODEL.nu,) and est.t == 0.0
    second = est.update(y, np.zeros(MODEL.nu), DT)
    assert np.isfinite(second.x).all() and est.t == pytest.approx(DT)
    with pytest.raises(ValueError):
        est.update(y, np.zeros(MODEL.nu), 5 * DT)  # not one sample after the last update
    with pytest.raises(ValueError):
        est.update(y[:2], np.zeros(MODEL.nu), 2 * DT)
    est.reset(x0)
    assert est.t is None
    again = est.update(y, None, 0.0)
    np.testing.assert_array_equal(again.x, first.x)
    for spec in SPECS.values():
        if spec.needs_state:
            ctrl = spec.build(MODEL, REFERENCE, CONFIG)
            res = ctrl.step(again.x, 0.0, disturbance=again.d)
            assert res.status.ok and np.isfinite(res.u).all()
