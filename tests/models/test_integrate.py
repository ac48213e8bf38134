"""Integrators: measured order of accuracy on the robot model, plant input checks."""

import numpy as np
import pytest

from models import Plant, diff_drive, discrete_map

MODEL = diff_drive()
X0 = np.array([0.2, -0.1, 0.5, 0.3, 2.0])
U = np.array([1.5e-3, -1.0e-3])


@pytest.mark.parametrize("method,order", [("euler", 1), ("rk4", 4)])
def test_measured_order(method, order):
    exact = Plant(MODEL, 1.0, tol=1e-13).step(X0, U)
    errors = []
    for n in (10, 20, 40, 80):
        step = discrete_map(MODEL, 1.0 / n, method)
        x = X0
        for _ in range(n):
            x = np.asarray(step(x, U)).ravel()
        errors.append(np.abs(x - exact).max())
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.abs(rates - order) < 0.15), rates


def test_substeps_equal_smaller_steps():
    one = discrete_map(MODEL, 0.1, "rk4", steps=4)
    quarter = discrete_map(MODEL, 0.025, "rk4")
    x = X0
    for _ in range(4):
        x = np.asarray(quarter(x, U)).ravel()
    np.testing.assert_allclose(np.asarray(one(X0, U)).ravel(), x, atol=1e-15)


def test_bad_inputs():
    plant = Plant(MODEL, 0.033)
    with pytest.raises(ValueError, match="x must have 5 entries"):
        plant.step(np.zeros(4), U)
    with pytest.raises(ValueError, match="u must be finite"):
        plant.step(X0, [np.nan, 0])
    with pytest.raises(ValueError, match=r"method='rk45'"):
        Plant(MODEL, 0.033, method="rk45")
    with pytest.raises(ValueError, match="dt must be a positive"):
        discrete_map(MODEL, -0.1)
    with pytest.raises(ValueError, match="steps must be a positive integer"):
        discrete_map(MODEL, 0.1, steps=0)


def test_bad_tolerance_rejected():
    with pytest.raises(ValueError, match="tol must be a number in"):
        Plant(MODEL, 0.033, tol=-1.0)
    with pytest.raises(ValueError, match="tol must be a number in"):
        Plant(MODEL, 0.033, tol=float("nan"))
