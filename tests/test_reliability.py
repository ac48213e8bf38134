"""Faults that must not poison a controller: a reference with a cusp (speed exactly zero at t = 3.3 s)."""

import casadi as ca
import numpy as np
import pytest

from models import diff_drive, reference_from_expression, sample_reference
from mpc import LinearMPC, MPCConfig, NonlinearMPC

MODEL = diff_drive()
CUSP = reference_from_expression(lambda t: ca.vertcat(1.1 + 0.05 * (t - 3.3) ** 3, 0.9 + 0.1 * (t - 3.3) ** 3),
                                 name="cusp")
CFG = MPCConfig(Q_terminal=np.eye(5))  # the Riccati terminal weight needs a heading everywhere
DT = CFG.dt


def run(ctrl, steps=300):
    """The robot on the reference (its last finite state where the reference has none); per-step results."""
    x, out = sample_reference(MODEL, CUSP, [0.0]).state[0], []
    for k in range(steps):
        try:
            x = sample_reference(MODEL, CUSP, [k * DT]).state[0]
        except ValueError:  # no heading at the cusp: keep the last state
            pass
        out.append(ctrl.step(x, k * DT))
    return out


@pytest.mark.parametrize("make", [
    lambda: NonlinearMPC(MODEL, CUSP, CFG, solver="fatrop"),
    lambda: NonlinearMPC(MODEL, CUSP, CFG, solver="ipopt"),
    lambda: NonlinearMPC(MODEL, CUSP, CFG, solver="rti"),
    lambda: LinearMPC(MODEL, CUSP, CFG),
], ids=["fatrop", "ipopt", "rti", "lmpc"])
def test_a_nan_in_the_horizon_fails_only_those_steps(make):
    results = run(make())
    failed = [k for k, r in enumerate(results) if not r.status.ok]
    # only steps whose horizon (N dt = 0.66 s) reaches the cusp may fail: before, fatrop and the LMPC
    # failed on 219 of 300 steps, down to the end
    assert all(3.3 - 0.7 <= k * DT <= 3.3 + DT for k in failed), failed
    assert len(failed) <= 25
    assert all(np.all(np.isfinite(r.u)) for r in results)
    assert all(r.status.ok for r in results[-60:])


def test_reset_after_the_cusp_restores_a_fresh_fatrop():
    poisoned = NonlinearMPC(MODEL, CUSP, CFG, solver="fatrop")
    run(poisoned, steps=110)  # through the cusp
    poisoned.reset()
    fresh = NonlinearMPC(MODEL, CUSP, CFG, solver="fatrop")
    x = sample_reference(MODEL, CUSP, [6.0]).state[0] + [0.01, 0.0, 0.05, 0.0, 0.0]
    a, b = poisoned.step(x, 6.0), fresh.step(x, 6.0)
    np.testing.assert_array_equal(a.u, b.u)
    assert a.iterations == b.iterations and a.status.ok


def test_fatrop_cannot_hang_a_step():
    """dt = 5 s: fatrop loops inside its 12th iteration and never returned (360 s); now max_wall_time bounds it."""
    import threading
    import time

    from experiments.runner import start_state
    from models import figure_eight

    ref = figure_eight()
    ctrl = NonlinearMPC(MODEL, ref, MPCConfig(dt=5.0), solver="fatrop", options={"max_wall_time": 1.0})
    x = start_state(MODEL, ref)
    results = []
    worker = threading.Thread(target=lambda: results.extend(ctrl.step(x, 0.0) for _ in range(2)), daemon=True)
    start = time.perf_counter()
    worker.start()
    worker.join(30.0)
    assert not worker.is_alive(), "the step did not return"
    assert time.perf_counter() - start < 10.0
    first = results[0]
    assert not first.status.ok and "max_wall_time" in first.message and "rebuilt" in first.message
    assert results[1].t == 0.0 and not results[1].status.ok  # the rebuilt solver answers the next call too
    # IPOPT bounds itself (its max_wall_time) and fails cleanly on the same problem
    assert not NonlinearMPC(MODEL, ref, MPCConfig(dt=5.0), solver="ipopt").step(x, 0.0).status.ok
