"""Issue 13 item 12, the models/ part: overflowing plant steps, plant parameters, the state and input
validator, and heading unwrapping on references whose speed vanishes (one test per item)."""

import math
import re
import warnings
from fractions import Fraction

import casadi as ca
import numpy as np
import pytest

import models.reference as reference_module
from models import Plant, diff_drive, discrete_map, figure_eight, reference_from_expression, simulate_continuous
from models.validation import check_vector

MODEL = diff_drive()
X0 = np.array([0.2, -0.1, 0.5, 0.3, 2.0])
U = np.array([1.5e-3, -1.0e-3])
DT = 0.033


# ---------------------------------------------------------------- 1. a step that overflows raises


def test_plant_step_that_overflows_raises_instead_of_returning_nan():
    huge = np.array([1e200, 1e200])
    raw = np.asarray(discrete_map(MODEL, DT, "rk4")(X0, huge)).ravel()  # what the plant used to return
    assert not np.isfinite(raw).all()
    with pytest.raises(ValueError, match=r"rk4, dt=0.033 s.*u=\[1e\+200, 1e\+200\].*non-finite") as info:
        Plant(MODEL, DT, method="rk4").step(X0, huge)
    listed = {int(i) for i in re.findall(r"x_next\[(\d)\]", str(info.value))}
    assert listed == set(np.flatnonzero(~np.isfinite(raw)).tolist())  # exactly the entries that overflowed
    assert "x_next[1] (y) = nan" in str(info.value)

    with pytest.raises(ValueError, match=r"cvodes, dt=0.033 s.*u=\[1e\+200, 1e\+200\].*CVODES failed \(CV_"):
        Plant(MODEL, DT).step(X0, huge)
    with pytest.raises(ValueError, match="non-finite"):  # the closed loop stops at the first bad sample
        Plant(MODEL, DT, method="rk4").simulate(X0, np.array([U, huge, U]))

    # A finite step is returned as before: the Euler step under the same torque is huge but finite,
    # and equals x + dt f(x, u) by hand.
    euler = Plant(MODEL, DT, method="euler").step(X0, huge)
    np.testing.assert_array_equal(euler, X0 + DT * np.asarray(MODEL.forward(X0, huge)).ravel())
    np.testing.assert_array_equal(Plant(MODEL, DT, method="rk4").step(X0, U),
                                  np.asarray(discrete_map(MODEL, DT, "rk4")(X0, U)).ravel())


# ---------------------------------------------------------------- 2. plant parameters at construction


@pytest.mark.parametrize(
    "kwargs,error,pattern",
    [
        ({"tol": 1e-300}, ValueError, r"tol must be a number in \[1e-14, 0.01\].*got 1e-300"),
        ({"tol": 1e-15}, ValueError, r"tol must be a number in \[1e-14, 0.01\]"),
        ({"tol": 0.5}, ValueError, r"tol must be a number in \[1e-14, 0.01\]"),
        ({"tol": float("nan")}, ValueError, "tol must be a number"),
        ({"tol": True}, ValueError, "tol must be a number"),
        ({"tol": "1e-12"}, ValueError, "tol must be a number"),
        ({"method": "RK4"}, ValueError, r"method='RK4': expected one of \('cvodes', 'rk4', 'euler'\)"),
        ({"method": None}, ValueError, "method=None: expected one of"),
        ({"method": "rk4", "steps": 0}, ValueError, "steps must be a positive integer; got 0"),
        ({"method": "rk4", "steps": 2.5}, ValueError, "steps must be a positive integer; got 2.5"),
        ({"method": "rk4", "steps": True}, ValueError, "steps must be a positive integer; got True"),
        ({"steps": 4}, ValueError, r"steps=4: substeps are for the explicit methods.*CVODES"),
        ({"steps": 0}, ValueError, "steps must be a positive integer"),  # checked for CVODES too
        ({"method": "rk4", "tol": 1e-8}, ValueError, r"tol=1e-08 is CVODES's tolerance; method 'rk4' takes steps"),
        ({"dt": True}, ValueError, "dt must be a positive finite number of seconds; got True"),
        ({"dt": 0.0}, ValueError, "dt must be a positive finite number"),
        ({"model": None}, TypeError, "model must be a models.ReducedModel.*got NoneType"),
    ],
)
def test_plant_parameters_are_checked_at_construction(kwargs, error, pattern):
    args = {"model": MODEL, "dt": DT, **kwargs}
    with pytest.raises(error, match=pattern):
        Plant(**args)


def test_plant_tolerance_range_ends_work():
    """Both ends of the accepted range integrate; the tight end agrees with a fine RK4 (an independent
    integrator) to 1e-11, from a state of size 1e3 where too tight a tolerance fails in CVODES."""
    x = np.array([1e3, -1e3, 0.5, 0.3, 2.0])
    fine = Plant(MODEL, DT, method="rk4", steps=200).step(x, U)
    assert np.abs(Plant(MODEL, DT, tol=1e-14).step(x, U) - fine).max() < 1e-11
    assert np.abs(Plant(MODEL, DT, tol=1e-2).step(x, U) - fine).max() < 1e-3
    u_of_t = ca.Function("u", [ca.SX.sym("t")], [ca.DM(U)])
    with pytest.raises(ValueError, match=r"tol must be a number in \[1e-14, 0.01\]"):
        simulate_continuous(MODEL, X0, u_of_t, [0.0, DT], tol=1e-300)
    np.testing.assert_allclose(simulate_continuous(MODEL, X0, u_of_t, [0.0, DT], tol=1e-14)[-1],
                               Plant(MODEL, DT, tol=1e-14).step(X0, U), atol=1e-12)


# ---------------------------------------------------------------- 3. the shared state and input validator


@pytest.mark.parametrize(
    "value,pattern",
    [
        (np.full(5, 1 + 1j), r"x must be real numbers \(int or float\); got complex numbers"),
        ([1 + 0j, 2, 3, 4, 5], "got complex numbers"),  # even a zero imaginary part: nothing is truncated
        (["a", "b", "c", "d", "e"], "got strings"),
        (["1", "2", "3", "4", "5"], "got strings"),  # numeric strings too
        ([1, 2, 3, 4, "5"], "got strings"),
        ("12345", "got strings"),
        ([object()] * 5, "got object objects"),
        ([None] * 5, "got NoneType objects"),
        (None, "got NoneType objects"),
        (np.ones(5, dtype=bool), "got booleans"),
        ([True, False, True, False, True], "got booleans"),
        ([True, 1.0, 2.0, 3.0, 4.0], "got booleans"),  # numpy would make it a float array
        ([10**400] * 5, "real numbers representable as floats"),
        ([1.0, 2.0, np.nan, 4.0, 5.0], "x must be finite"),
        (np.zeros(4), "x must have 5 entries"),
    ],
)
def test_check_vector_refuses_what_is_not_real_numbers(value, pattern):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no ComplexWarning on the way to the error
        with pytest.raises(ValueError, match=pattern):
            check_vector("x", value, 5)


def test_check_vector_accepts_real_numbers_and_plant_names_the_argument():
    expected = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    for value in ([1, 2, 3, 4, 5], np.arange(1, 6, dtype=np.int8), np.arange(1, 6, dtype=np.float32),
                  expected.reshape(5, 1), ca.DM(expected), [Fraction(2, 2), 2, 3.0, np.float64(4), np.int64(5)]):
        out = check_vector("x", value, 5)
        assert out.dtype == np.float64 and out.shape == (5,)
        np.testing.assert_array_equal(out, expected)
    plant = Plant(MODEL, DT, method="rk4")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=r"^x must be real numbers.*complex"):
            plant.step(X0 + 0j, U)
        with pytest.raises(ValueError, match=r"^u must be real numbers.*strings"):
            plant.step(X0, ["0.1", "0.2"])
        with pytest.raises(ValueError, match=r"^x0 must be real numbers.*booleans"):
            plant.simulate([True] * 5, np.zeros((1, 2)))


# ---------------------------------------------------------------- 4. heading unwrapping where the speed vanishes


@pytest.fixture
def evaluations(monkeypatch):
    """Number of instants at which the reference's flat Function is evaluated."""
    count = [0]
    original = reference_module._eval_rows

    def counting(f, times):
        count[0] += np.size(times)
        return original(f, times)

    monkeypatch.setattr(reference_module, "_eval_rows", counting)
    return count


def _coarse_grid(t_end: float) -> int:
    return np.append(np.arange(0.0, t_end, 0.01), t_end).size


def test_zero_speed_instant_costs_a_few_evaluations_and_keeps_the_heading(evaluations):
    """A vanishing speed used to refine the unwrapping grid over all of [0, t] to 1e-5 s (about 3e5
    evaluations for t = 3.3, 1e6 for t = 10); now only around the instant. The headings are the
    closed-form ones (timing belongs in benchmarks: the evaluation count is the assertion here)."""
    # The reference: speed zero at t = 3.3 only, tangent direction constant (1, 2).
    cusp = reference_from_expression(
        lambda t: ca.vertcat(1.1 + 0.05 * (t - 3.3) ** 3, 0.9 + 0.1 * (t - 3.3) ** 3), name="cusp")
    for t in (3.3, 10.0, 30.0):
        evaluations[0] = 0
        flat = cusp.sample([t])
        assert evaluations[0] <= _coarse_grid(t) + 1 + 60, (t, evaluations[0])
        if t == 3.3:  # documented: atan2(0, 0) = 0 at the instant itself, no turn rate
            assert flat[0, 2] == 0.0 and flat[0, 3] == 0.0 and np.isnan(flat[0, 4])
        else:
            assert flat[0, 2] == pytest.approx(math.atan(2.0), abs=1e-15)
    times = np.array([0.0, 3.29, 3.31, 10.0])
    np.testing.assert_allclose(cusp.sample(times)[:, 2], math.atan(2.0), atol=1e-15)

    # A true cusp at t = 2.5 (a point of the 0.01 s grid): the tangent flips, from pi - atan(3|s|) to
    # atan(3 s) with s = t - 2.5; the flip is a turn of less than pi clockwise, so no 2 pi is added.
    flip = reference_from_expression(lambda t: ca.vertcat(1.1 + 0.05 * (t - 2.5) ** 2, 0.9 + 0.1 * (t - 2.5) ** 3))
    times = np.array([0.0, 1.0, 2.49, 2.51, 10.0, 30.0])
    evaluations[0] = 0
    heading = flip.sample(times)[:, 2]
    assert evaluations[0] <= _coarse_grid(30.0) + times.size + 60, evaluations[0]
    s = times - 2.5
    np.testing.assert_allclose(heading, np.where(s < 0, np.pi - np.arctan(3 * np.abs(s)), np.arctan(3 * s)),
                               atol=1e-12)

    # A circle run at angle (t - 1)^3: stopped at t = 1, heading (t - 1)^3 + pi/2, many turns by t = 10
    # (refined where it turns fast, not everywhere to 1e-5 s).
    ring = reference_from_expression(lambda t: ca.vertcat(ca.cos((t - 1) ** 3), ca.sin((t - 1) ** 3)))
    times = np.array([0.0, 0.5, 0.99, 1.01, 3.0, 10.0])
    evaluations[0] = 0
    heading = ring.sample(times)[:, 2]
    assert evaluations[0] <= 4 * _coarse_grid(10.0), evaluations[0]
    np.testing.assert_allclose(heading, (times - 1) ** 3 + np.pi / 2, rtol=1e-13, atol=1e-12)


def test_figure_eight_heading_is_not_refined_and_matches_the_closed_form(evaluations):
    """On a path whose speed never vanishes the unwrapping grid stays the 0.01 s grid over one period,
    the same computation as before the local refinement (so the samples are unchanged); the heading is
    the wrapped one plus the turns of the closed-form continuous heading."""
    times = np.concatenate([np.arange(910) * DT, [150 * DT, 600.5, -12.0]])
    ref = figure_eight()
    flat = ref.sample(times)
    assert evaluations[0] == _coarse_grid(30.0) + times.size  # no interval was split
    w = 2 * np.pi / 30
    grid = np.linspace(-30.0, 630.0, 660001)
    continuous = np.unwrap(np.arctan2(2 * 0.7 * w * np.cos(2 * w * grid), 0.7 * w * np.cos(w * grid)))
    continuous -= continuous[np.searchsorted(grid, 0.0)] - np.arctan2(2.0, 1.0)  # in (-pi, pi] at t = 0
    expected = np.interp(times, grid, continuous)
    wrapped = np.asarray(ref.flat.map(times.size)(times.reshape(1, -1)))[2]
    np.testing.assert_array_equal(flat[:, 2], wrapped + 2 * np.pi * np.round((expected - wrapped) / (2 * np.pi)))
    np.testing.assert_allclose(flat[:, 2], expected, atol=1e-6)


def test_zoh_feedforward_takes_a_numpy_time_step_and_refuses_a_boolean_one():
    from models import diff_drive, figure_eight, zoh_feedforward

    model, reference = diff_drive(), figure_eight()
    np.testing.assert_allclose(np.asarray(zoh_feedforward(model, reference, np.float32(0.033))(1.0)),
                               np.asarray(zoh_feedforward(model, reference, float(np.float32(0.033)))(1.0)), rtol=0)
    for bad in (True, 0.0, float("nan"), "0.033"):
        with pytest.raises(ValueError, match="dt .*must be a positive finite number"):
            zoh_feedforward(model, reference, bad)
