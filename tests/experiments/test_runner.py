"""The closed-loop runner: book reproduction, measurement, actuator, disturbance, seeds, errors."""

from dataclasses import replace

import numpy as np
import pytest

from experiments.runner import MeasurementNoise, TorqueDisturbance, run_closed_loop, sample_count, start_state
from experiments.scenarios import SCENARIOS, run_scenario
from experiments.textbook import run_openloop
from models import DiffDriveParams, Plant, diff_drive, figure_eight, sample_reference
from mpc.config import MPCConfig
from mpc.contract import Status, StepResult
from mpc.open_loop import OpenLoop

NX, NU = 5, 2  # the differential drive's sizes
DT = 0.033


class Scripted:
    """A controller that plays given torques (indexed by t / dt) and records what it was given."""

    name = "scripted"

    def __init__(self, torques, dt=DT):
        self.torques, self.dt = np.atleast_2d(torques), dt
        self.seen_x, self.seen_t, self.resets = [], [], 0

    def reset(self):
        self.resets += 1

    def step(self, x, t):
        self.seen_x.append(np.array(x))
        self.seen_t.append(t)
        k = min(int(round(t / self.dt)), self.torques.shape[0] - 1)
        u = np.array(self.torques[k], dtype=float)
        return StepResult(u=u, status=Status.OPEN_LOOP, solve_time=0.0, iterations=0, x_pred=np.array(x)[None],
                          u_pred=u[None], cost=float("nan"), t=t)


@pytest.fixture(scope="module")
def model():
    return diff_drive(DiffDriveParams(), "mass")


def test_reproduces_the_book_open_loop_experiment(model):
    """The open-loop controller with the book's settings: book reference, torques sampled at t_k, Euler."""
    book = run_openloop("book")
    samples = sample_reference(model, figure_eight(), book.t, mode="book")
    q0 = np.r_[samples.state[0, :3], samples.axle[0, 3], samples.axle[1, 4]]  # Listing 2.3, line 16 (wRef(2))
    ctrl = OpenLoop(model, figure_eight(), MPCConfig(dt=DT, reference_mode="book", feedforward_rule="start"))
    record = run_closed_loop(ctrl, model, figure_eight(), book.t.size - 1, DT, x0=q0, plant_method="euler")
    np.testing.assert_allclose(record.u_command, book.torque[:-1], rtol=0, atol=1e-18)
    np.testing.assert_array_equal(record.t, book.t)
    np.testing.assert_allclose(record.state[:, :2], book.state[:, :2], rtol=0, atol=1e-12)
    heading_gap = np.angle(np.exp(1j * (record.state[:, 2] - book.state[:, 2])))  # the book wraps every step
    np.testing.assert_allclose(heading_gap, 0.0, atol=1e-12)
    np.testing.assert_allclose(record.state[:, 3:], book.state[:, 3:], rtol=0, atol=1e-12)


def test_open_loop_feedforward_on_the_accurate_plant_tracks_to_the_hold_error(model):
    reference = figure_eight()
    record = run_closed_loop(OpenLoop(model, reference), model, reference, 909, DT)
    error = np.hypot(*(record.axle[:, :2] - record.reference_axle[:, :2]).T)
    assert error[0] < 1e-12  # starts on the reference
    assert error.max() < 1e-4  # README: 7.5e-5 m with the midpoint hold rule
    assert record.failures == 0 and set(record.status) == {Status.OPEN_LOOP}


def test_time_goes_in_with_each_call_and_the_controller_is_reset(model):
    ctrl = Scripted([[0.0, 0.0]])
    record = run_closed_loop(ctrl, model, figure_eight(), 7, DT)
    assert ctrl.seen_t == [k * DT for k in range(7)]
    assert ctrl.resets == 1
    assert record.steps == 7 and record.t.shape == (8,) and record.state.shape == (8, NX)
    assert record.u_command.shape == (7, NU) and record.measured.shape == (7, NX)


def test_a_plant_with_another_d_is_measured_through_its_axle_midpoint():
    ctrl_model = diff_drive(DiffDriveParams(d=0.01), "mass")
    plant_model = diff_drive(DiffDriveParams(d=0.015, m=0.9), "mass")
    ctrl = Scripted([[4e-4, 1e-4]])
    record = run_closed_loop(ctrl, plant_model, figure_eight(), 20, DT, controller_model=ctrl_model)
    x = record.state[:-1]
    heading = np.c_[np.cos(x[:, 2]), np.sin(x[:, 2])]
    axle = x[:, :2] - 0.015 * heading  # plant mass centre -> its axle midpoint
    seen = np.array(ctrl.seen_x)
    np.testing.assert_allclose(seen[:, :2], axle + 0.01 * heading, atol=1e-14)  # -> controller's mass centre
    np.testing.assert_allclose(seen[:, 2:], x[:, 2:], atol=0)
    np.testing.assert_allclose(record.axle[:-1, :2], axle, atol=1e-14)


def test_start_state_puts_the_axle_midpoint_at_the_offset_pose():
    plant_model = diff_drive(DiffDriveParams(d=0.015), "mass")
    reference = figure_eight()
    x0 = start_state(plant_model, reference, (0.05, -0.05, 0.2))
    axle = reference.sample([0.0])[0]
    phi = axle[2] + 0.2
    np.testing.assert_allclose(x0[:2], axle[:2] + [0.05, -0.05] + 0.015 * np.array([np.cos(phi), np.sin(phi)]),
                               atol=1e-15)
    np.testing.assert_allclose(x0[2:], [phi, axle[3], axle[4]], atol=1e-15)


def test_the_actuator_clips_and_counts(model):
    command = np.array([2e-3, -0.5e-3])
    record = run_closed_loop(Scripted([command]), model, figure_eight(), 10, DT, torque_limit=1e-3)
    np.testing.assert_array_equal(record.u_command, np.tile(command, (10, 1)))
    np.testing.assert_array_equal(record.u_applied, np.tile([1e-3, -0.5e-3], (10, 1)))
    assert record.clipped_samples == 10 and np.all(record.torque_bound == 1e-3)
    expected = Plant(model, DT).simulate(record.state[0], record.u_applied)
    np.testing.assert_allclose(record.state, expected, rtol=0, atol=1e-13)


def test_disturbance_step_is_added_at_the_wheels(model):
    disturbance = TorqueDisturbance(step=(3e-4, 0.0), start=0.099, stop=0.19)  # samples k = 3, 4, 5
    record = run_closed_loop(Scripted([[1e-4, 1e-4]]), model, figure_eight(), 8, DT, disturbance=disturbance)
    on = np.flatnonzero(record.disturbance[:, 0])
    assert list(on) == [3, 4, 5] and not record.disturbance[:, 1].any()
    expected = Plant(model, DT).simulate(record.state[0], record.u_applied + record.disturbance)
    np.testing.assert_allclose(record.state, expected, rtol=0, atol=1e-13)
    base = run_closed_loop(Scripted([[1e-4, 1e-4]]), model, figure_eight(), 8, DT)
    np.testing.assert_array_equal(base.state[:4], record.state[:4])  # nothing before the step
    assert not np.allclose(base.state[4:, 4], record.state[4:, 4])  # yaw rate reacts to one-sided torque


def test_measurement_noise_has_the_configured_size(model):
    noise = MeasurementNoise(position_std=2e-3, heading_std=0.01, speed_relative_std=0.01)
    record = run_closed_loop(Scripted([[0.0, 0.0]]), model, figure_eight(), 600, DT, noise=noise, seed=3)
    true = np.asarray(model.axle_from_state.map(600)(record.state[:-1].T)).T
    seen = np.asarray(model.axle_from_state.map(600)(record.measured.T)).T
    err = seen - true
    assert np.std(err[:, 0]) == pytest.approx(2e-3, rel=0.15)
    assert np.std(err[:, 2]) == pytest.approx(0.01, rel=0.15)
    assert np.std(err[:, 3] / true[:, 3]) == pytest.approx(0.01, rel=0.15)
    assert abs(np.corrcoef(err[:, 0], err[:, 1])[0, 1]) < 0.2


def test_same_seed_repeats_exactly_and_another_seed_does_not():
    scenario = SCENARIOS["noise"]
    first, second = (run_scenario(scenario, "nmpc", duration=0.5) for _ in range(2))
    for name, value in vars(first).items():
        if name == "solve_time":  # wall clock
            continue
        other = getattr(second, name)
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(value, other, err_msg=name)
        else:
            assert value == other, name
    third = run_scenario(replace(scenario, seed=1), "open_loop", duration=0.5)
    base = run_scenario(scenario, "open_loop", duration=0.5)
    assert not np.array_equal(third.measured, base.measured)
    np.testing.assert_array_equal(third.state, base.state)  # open loop ignores what it measures


def test_controller_errors_propagate(model):
    class Broken(Scripted):
        def step(self, x, t):
            if t > 2 * DT:
                raise ValueError("broken controller")
            return super().step(x, t)

    with pytest.raises(ValueError, match="broken controller"):
        run_closed_loop(Broken([[0.0, 0.0]]), model, figure_eight(), 10, DT)
    with pytest.raises(ValueError, match="u must be finite"):
        run_closed_loop(Scripted([[np.nan, 0.0]]), model, figure_eight(), 3, DT)


def test_bad_arguments_are_named(model):
    with pytest.raises(ValueError, match="steps"):
        run_closed_loop(Scripted([[0.0, 0.0]]), model, figure_eight(), 0, DT)
    with pytest.raises(ValueError, match="torque_limit"):
        run_closed_loop(Scripted([[0.0, 0.0]]), model, figure_eight(), 3, DT, torque_limit=-1.0)
    with pytest.raises(ValueError, match="noise_std"):
        TorqueDisturbance(noise_std=-1.0)
    assert sample_count(30.0, 0.033) == 909
    with pytest.raises(ValueError, match="shorter than one sample"):
        sample_count(0.01, 0.033)
