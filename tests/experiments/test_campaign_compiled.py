"""Campaigns on compiled loops: ``options = {compiled = true}`` runs a controller as exported C, and where the
whole closed loop can be C (experiments.campaign.compiled_loop) the task runs it in C with the metrics of the
Python loop (the same compiled controller stepped by experiments.runner.run_closed_loop) to 1e-9 relative: with
noise, a disturbance, a fixed or a drawn plant (its parameters an input of the compiled plant), and the plant's
drive (dead time, whole or fractional, slew, lag).

One LMPC at N = 3 is compiled (through the registry's lmpc-c, into the private cache) for the module.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import experiments.campaign.run as campaign_run
from experiments import start_state
from experiments.campaign import EXAMPLES, load_campaign, run_sample
from experiments.campaign.compiled_loop import loop_refusal, run_loop_in_c
from experiments.campaign.spec import campaign_from_table
from experiments.errors import ConfigError
from experiments.metrics import compute_metrics
from experiments.runner import run_closed_loop
from mpc import CompiledController

TIME_METRICS = ("solve_time", "run_time", "build_time")


def _table(base: str = "noise", **changes) -> dict:
    table = {"scenario": {"base": base, "mpc": {"horizon": 3}, "duration": 6.0}, "samples": 3, "seed": 5,
             "controllers": ["lmpc"], "controller": {"lmpc": {"options": {"compiled": True}}},
             "plant": {"method": "rk4", "steps": 2},
             "parameters": {"initial_offset": {"dist": "uniform", "low": [-0.1, -0.1, -0.4],
                                               "high": [0.1, 0.1, 0.4]},
                            "seed": {"dist": "integers", "low": 0, "high": 1000}}}
    table.update(changes)
    return table


def test_compiled_true_selects_the_exported_controllers_and_is_refused_where_there_is_none():
    spec = campaign_from_table(_table(controllers=["nmpc", "lmpc", "open_loop"], controller={
        "nmpc": {"solver": "rti", "options": {"compiled": True, "codegen": True}},
        "lmpc": {"options": {"compiled": True}}}))
    nmpc, lmpc, _ = spec.controllers
    assert (nmpc.solver, dict(nmpc.options), lmpc.solver) == ("rti-c", {"codegen": True}, "lmpc-c")
    assert nmpc.compiled and lmpc.compiled
    for controller in ({"nmpc": {"options": {"compiled": True}}},  # (ipopt: no export)
                       {"open_loop": {"options": {"compiled": True}}}):
        with pytest.raises(ConfigError, match="compiled = true"):
            campaign_from_table(_table(controllers=list(controller), controller=controller))
    with pytest.raises(ConfigError, match="true or false"):
        campaign_from_table(_table(controller={"lmpc": {"options": {"compiled": "yes"}}}))
    starts = load_campaign(EXAMPLES["starts"])
    assert all(c.compiled for c in starts.controllers) and starts.plant.method == "rk4"


def _compiled(spec):
    scenario = spec.scenario
    return spec.controllers[0].build(scenario.controller_model(), scenario.path(), scenario.mpc_config())


DRAWN_PLANT = {"plant": {"m": {"dist": "uniform", "low": 0.7, "high": 1.3, "relative": True},
                         "J": {"dist": "uniform", "low": 0.7, "high": 1.3, "relative": True},
                         "d": {"dist": "uniform", "low": 0.0, "high": 0.03}},
               "seed": {"dist": "integers", "low": 0, "high": 1000}}


@pytest.mark.parametrize("base", ["noise", "disturbance", "mismatch", "drawn"])
def test_the_loop_in_c_gives_the_python_loops_metrics(monkeypatch, base):
    """noise: the sensor's noise; disturbance: a torque step and noise at the wheels; mismatch: a plant with
    other parameters than the controller's model (fixed, not drawn); drawn: the plant's m, J and d drawn per
    sample (the example campaign mismatch's draws), the plant compiled once with its parameters an input."""
    spec = campaign_from_table(_table("noise", parameters=DRAWN_PLANT) if base == "drawn" else _table(base))
    controller = _compiled(spec)
    assert isinstance(controller, CompiledController)
    for sample in (1, 2) if base == "drawn" else (1,):
        assert loop_refusal(spec, spec.scenario_for(spec.draw(sample)), controller) is None
        row_c, rec_c = run_sample(spec, sample, "lmpc")
        with monkeypatch.context() as patch:  # the same task in the Python loop, with the same compiled controller
            patch.setattr(campaign_run, "loop_refusal", lambda *args: "the Python loop, for the comparison")
            row_p, rec_p = run_sample(spec, sample, "lmpc")
        assert np.abs(rec_c.u_command - rec_p.u_command).max() <= 1e-12
        assert np.abs(rec_c.state - rec_p.state).max() <= 1e-12
        assert rec_c.status == rec_p.status and row_c["failures"] == row_p["failures"]
        if base == "noise":
            assert np.ptp(rec_c.measurement - rec_c.output[:-1]) > 0  # the noise is there
        if base == "disturbance":
            assert np.ptp(rec_c.disturbance) > 0
        if base == "drawn":  # each sample's own plant: its mass centre (d) moves the measured axle point
            plant = spec.scenario_for(spec.draw(sample)).plant
            assert plant.d != spec.scenario.model.d and plant.m != spec.scenario.model.m
            assert np.abs(rec_c.output[:, :2] - rec_c.state[:, :2]).max() > 0.9 * plant.d
        compared = 0
        for key, value in row_p.items():
            if isinstance(value, float) and not any(key.startswith(t) for t in TIME_METRICS) and math.isfinite(value):
                assert row_c[key] == pytest.approx(value, rel=1e-9, abs=1e-300), key
                compared += 1
        assert compared > 10


def test_where_the_loop_cannot_run_in_c_the_python_loop_runs_and_says_why():
    spec = campaign_from_table(_table(parameters={"model": {"m": {"dist": "uniform", "low": 0.9, "high": 1.1,
                                                                  "relative": True}}}))
    row, record = run_sample(spec, 0, "lmpc")
    controller = _compiled(spec)
    assert "model.m" in str(loop_refusal(spec, spec.scenario_for(spec.draw(0)), controller))
    assert row["status"] == "ok" and record.steps > 0
    car = campaign_from_table(_table("car_offset", parameters={"plant": {"m": {"dist": "uniform", "low": 0.9,
                                                                               "high": 1.1, "relative": True}}}))
    assert "car has no parametric model" in str(loop_refusal(car, car.scenario_for(car.draw(0)), controller))
    python = campaign_from_table(_table(controller={}))
    assert loop_refusal(python, python.scenario, object()) == "the controller is not compiled"
    cvodes = campaign_from_table(_table(plant={"method": "cvodes"}))
    assert "cvodes" in str(loop_refusal(cvodes, cvodes.scenario, controller))


#: Plant drives the loop in C carries out (the controller ignores them: the compiled LMPC exports none).
DRIVES = {"whole_delay": {"input_delay": 2 * 0.033},
          "slew": {"torque_rate_limit": 0.02, "drive_slews": True},
          "fractional_delay_lag_slew": {"input_delay": 1.5 * 0.033, "actuator_time_constant": (0.066, 0.05),
                                        "torque_rate_limit": 0.02, "drive_slews": True}}


@pytest.mark.parametrize("drive", list(DRIVES))
def test_the_plants_drive_in_c_is_the_python_plants(drive):
    """The loop in C with the plant's drive (models.actuation.Drive's equations in loop.c) against
    run_closed_loop with the same compiled controller and drive: the same torques, states and applied torques
    to round-off (the compiled plant's and CasADi's evaluation differ by 1e-15 in a state; a slewing drive's
    kinks grow that to about 1e-11 over the run, well inside the 1e-9 relative asked of the metrics)."""
    spec = campaign_from_table(_table("noise", parameters=DRAWN_PLANT))
    scenario = dataclasses.replace(spec.scenario_for(spec.draw(1)), **DRIVES[drive])
    model, reference = scenario.controller_model(), scenario.path()
    config = scenario.mpc_config(compensated=False)
    controller = spec.controllers[0].build(model, reference, config)
    assert loop_refusal(spec, scenario, controller) is None
    steps, bound = scenario.steps(), config.resolved(model).torque_limit
    controller.reset()
    rec_c = run_loop_in_c(controller, scenario, model, reference, steps, spec.plant.steps, bound, None,
                          config.reference_mode, "lmpc", f"drive {drive}".encode())
    controller.reset()
    plant_model = scenario.plant_model()
    rec_p = run_closed_loop(
        controller, plant_model, reference, steps, scenario.dt, controller_model=model,
        x0=start_state(plant_model, reference, scenario.initial_offset), plant_method="rk4",
        torque_limit=scenario.torque_limit, torque_bound=bound, sensor=scenario.sensor_spec(), seed=scenario.seed,
        reference_mode=config.reference_mode, **spec.plant.runner_options(), **scenario.plant_drive())
    for field in ("u_command", "u_applied", "u_drive", "state", "measurement"):
        ours, theirs = getattr(rec_c, field), getattr(rec_p, field)
        assert np.abs(ours - theirs).max() <= 1e-9 * np.abs(theirs).max(), field
    assert rec_c.status == rec_p.status
    metrics_c, metrics_p = compute_metrics(rec_c).as_dict(), compute_metrics(rec_p).as_dict()
    for key, value in metrics_p.items():
        if isinstance(value, float) and math.isfinite(value) and not key.startswith(TIME_METRICS):
            assert metrics_c[key] == pytest.approx(value, rel=1e-9, abs=1e-300), key
    # the drive acts: the applied torque is not the command, and a slewing drive moves at its rate at most
    assert np.abs(rec_c.u_drive - rec_c.u_applied).max() > 1e-5
    if "torque_rate_limit" in DRIVES[drive]:
        assert np.abs(np.diff(rec_c.u_drive, axis=0)).max() <= 0.02 * scenario.dt * (1 + 1e-9)
