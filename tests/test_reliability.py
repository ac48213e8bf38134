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
