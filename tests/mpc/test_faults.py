"""Faults that must not poison a controller: a reference with a cusp (speed exactly zero at t = 3.3 s)."""

import math

import casadi as ca
import numpy as np
import pytest

from models import diff_drive, reference_from_expression, sample_reference
from mpc import LinearMPC, MPCConfig, NonlinearMPC, Status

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

    from experiments.runner import start_state
    from models import figure_eight

    ref = figure_eight()
    ctrl = NonlinearMPC(MODEL, ref, MPCConfig(dt=5.0), solver="fatrop", options={"max_wall_time": 1.0})
    x = start_state(MODEL, ref)
    results = []
    worker = threading.Thread(target=lambda: results.extend(ctrl.step(x, 0.0) for _ in range(2)), daemon=True)
    worker.start()
    worker.join(90.0)  # (the hang was 360 s; two 1 s solves and a rebuild take 2-10 s, more on a loaded machine)
    assert not worker.is_alive(), "the step did not return"
    first = results[0]
    assert not first.status.ok and "max_wall_time" in first.message and "rebuilt" in first.message
    assert results[1].t == 0.0 and not results[1].status.ok  # the rebuilt solver answers the next call too
    assert ctrl.backend._deadline is not None
    direct = NonlinearMPC(MODEL, ref, solver="fatrop", options={"deadline": False})
    assert direct.backend._deadline is None and direct.step(x, 0.0).status.ok  # the opt-out calls it directly
    # IPOPT bounds itself (its max_wall_time) and fails cleanly on the same problem
    assert not NonlinearMPC(MODEL, ref, MPCConfig(dt=5.0), solver="ipopt").step(x, 0.0).status.ok


def test_the_lmpc_flags_a_state_that_has_left_its_linearisation():
    """A reference five times faster than the robot can follow: the LMPC said SOLVED on 300 of 300 steps while
    the robot ended 12 m off, and called a torque excess of 600 times the bound round-off. (Linearised along the
    reference there, as here; by default such steps are linearised along the plan's rollout:
    tests/mpc/test_linear_rollout.py.)
    """
    from experiments.runner import run_closed_loop
    from models import figure_eight

    fast = figure_eight().time_scaled(5)
    along_reference = {"far_linearisation": "reference"}
    record = run_closed_loop(LinearMPC(MODEL, fast, options=along_reference), MODEL, fast, 300, DT,
                             plant_method="rk4", plant_steps=4)
    error = np.hypot(*(record.output[:-1, :2] - record.reference_output[:-1, :2]).T)
    far = error > 0.5  # m, on a path 1.4 m wide
    assert far.sum() > 100
    assert not any(record.status[k] is Status.SOLVED for k in np.flatnonzero(far))  # flagged, every one
    ctrl = LinearMPC(MODEL, fast, options=along_reference)  # the two checks, by their messages
    ahead = sample_reference(MODEL, fast, [0.0]).state[0]
    ahead[2] += 1.5  # heading 1.5 rad off: the LTV model's first step is far from the model's
    assert "linearisation's region" in ctrl.step(ahead, 0.0).message
    ctrl.reset()
    ahead = sample_reference(MODEL, fast, [0.0]).state[0]
    ahead[:2] += 1.0
    assert "from the reference (max_state_error" in ctrl.step(ahead, 0.0).message
    assert np.abs(record.u_command).max() <= 5e-3 * (1 + 1e-9)  # never beyond the bound, fallback or not
    # on the figure-eight at its own speed, from the usual offset, nothing is flagged
    ref = figure_eight()
    from experiments.runner import start_state
    normal = run_closed_loop(LinearMPC(MODEL, ref), MODEL, ref, 300, DT, x0=start_state(MODEL, ref, (0.05, -0.05, 0.2)))
    assert normal.failures == 0


def test_an_lmpc_torque_excess_beyond_five_percent_of_the_bound_is_a_failure():
    """With the divergence check off, steps whose torques OSQP leaves far beyond the bound fail (not 'round-off')."""
    from models import figure_eight

    fast = figure_eight().time_scaled(5)
    ctrl = LinearMPC(MODEL, fast, options={"max_linearisation_error": 1e12})
    x = sample_reference(MODEL, fast, [0.0]).state[0]
    x[:2] += 3.0  # metres off: OSQP's relative tolerance grows with the state error
    result = ctrl.step(x, 0.0)
    assert "put on it" not in result.message or float(result.message.split("within ")[1].split(" N m")[0]) <= 2.5e-4
    assert np.abs(result.u).max() <= 5e-3


def test_rti_with_an_active_soft_state_bound_does_not_fail():
    """state_upper x <= 1.5 on the figure-eight: the RTI's qrqp QP failed 232 of 300 steps (primal 5e-1)."""
    from experiments.runner import run_closed_loop
    from models import figure_eight

    ref = figure_eight()
    config = MPCConfig(state_upper=[1.5, np.inf, np.inf, np.inf, np.inf])
    ctrl = NonlinearMPC(MODEL, ref, config, solver="rti")
    record = run_closed_loop(ctrl, MODEL, ref, 300, DT, plant_method="rk4", plant_steps=4)
    assert record.failures == 0
    assert record.state[:, 0].max() <= 1.5 + 1e-5  # the bound is active and held (soft, exact penalty)
    assert record.state[:, 0].max() > 1.5 - 1e-3


def test_a_failed_rti_step_at_an_absurd_state_says_why():
    """x = 1e300 reported 'primal 0.00e+00, dual 0.00e+00'; the failure now names the QP's verdict."""
    from experiments.runner import start_state
    from models import figure_eight

    ref = figure_eight()
    x = start_state(MODEL, ref)
    x[0] = 1e300
    result = NonlinearMPC(MODEL, ref, solver="rti").step(x, 0.0)
    assert not result.status.ok
    assert "infeasible" in result.message or "non-finite" in result.message
    assert "primal 0.00e+00, dual 0.00e+00" not in result.message


@pytest.mark.parametrize("make", [
    lambda ref: NonlinearMPC(MODEL, ref, solver="ipopt"),
    lambda ref: NonlinearMPC(MODEL, ref, solver="rti"),
    lambda ref: LinearMPC(MODEL, ref),
], ids=["ipopt", "rti", "lmpc"])
def test_a_robot_kidnapped_by_half_a_metre_and_two_radians_comes_back(make):
    """Moved mid-run (t = 9.9 s) by 0.5 m and 2 rad: back within 1 mm in under 10 s, no failed step.

    (Moved at t = 3 s instead, IPOPT's first four solves after the jump stop at max_iter = 100: fallbacks.)
    """
    from experiments.runner import start_state
    from models import Plant, figure_eight

    ref = figure_eight()
    ctrl, plant = make(ref), Plant(MODEL, DT, method="rk4", steps=4)
    x, jump, errors, failures = start_state(MODEL, ref), 300, [], 0
    for k in range(jump + int(10.0 / DT)):
        if k == jump:
            axle = np.asarray(MODEL.axle_from_state(x)).ravel()
            axle[:3] += [0.5, 0.0, 2.0]
            x = np.asarray(MODEL.state_from_axle(axle)).ravel()
        result = ctrl.step(x, k * DT)
        failures += not result.status.ok
        x = plant.step(x, result.u)
        errors.append(np.hypot(*(np.asarray(MODEL.axle_from_state(x)).ravel()[:2] - ref.sample([(k + 1) * DT])[0, :2])))
    assert failures == 0
    assert max(errors[jump:jump + 5]) > 0.4 and max(errors[-30:]) < 1e-3


def test_a_ctrl_c_taken_by_osqp_is_handed_back_as_keyboard_interrupt(monkeypatch):
    """OSQP installs its own SIGINT handler during a solve; a Ctrl-C it takes became an ordinary failure."""
    import osqp

    from experiments.runner import start_state
    from models import figure_eight

    ref = figure_eight()
    ctrl = LinearMPC(MODEL, ref)
    calls = ctrl.backend._qp
    real = calls.solve

    def interrupted():
        w, y, info = real()
        fake = type("Info", (), {"status_val": int(osqp.SolverStatus.OSQP_SIGINT), "status": "interrupted",
                                 "iter": info.iter, "obj_val": info.obj_val})
        return w, y, fake

    monkeypatch.setattr(calls, "solve", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ctrl.step(start_state(MODEL, ref), 0.0)


def test_the_rti_comes_back_from_seven_metres():
    """Moved 7 m mid-run: the full Gauss-Newton steps from the old plan alternated between the torque bounds
    (1425 failed steps, 29 m off after 60 s); the plan rebuilt from the measurement brings it back.

    Interpreted Functions only: the compiled ones give the same steps (tests/mpc/test_nonlinear.py,
    ``test_codegen_matches_interpreted``), and compiling them here took 7 minutes of CI."""
    from experiments.runner import start_state
    from models import Plant, figure_eight

    ref = figure_eight()
    ctrl = NonlinearMPC(MODEL, ref, solver="rti")
    plant = Plant(MODEL, DT, method="rk4", steps=2)
    x, jump, failures, rebuilt, error = start_state(MODEL, ref), 300, 0, 0, math.inf
    for k in range(jump + int(40.0 / DT)):
        if k == jump:
            axle = np.asarray(MODEL.axle_from_state(x)).ravel()
            axle[0] += 7.0
            x = np.asarray(MODEL.state_from_axle(axle)).ravel()
        result = ctrl.step(x, k * DT)
        failures += not result.status.ok
        rebuilt += "plan rebuilt" in result.message
        x = plant.step(x, result.u)
    error = np.hypot(*(np.asarray(MODEL.axle_from_state(x)).ravel()[:2] - ref.sample([(k + 1) * DT])[0, :2]))
    assert failures == 0 and rebuilt >= 1
    assert error < 1e-3
    # a reinit distance beyond the jump keeps the old behaviour: it does not come back
    stubborn = NonlinearMPC(MODEL, ref, solver="rti", options={"reinit_distance": 100.0})
    x = start_state(MODEL, ref)
    for k in range(jump + 30):
        if k == jump:
            x = x + np.array([7.0, 0, 0, 0, 0])
        result = stubborn.step(x, k * DT)
        x = plant.step(x, result.u)
    assert "plan rebuilt" not in result.message


@pytest.mark.parametrize("make", [
    lambda ref: NonlinearMPC(MODEL, ref, solver="ipopt"),
    lambda ref: NonlinearMPC(MODEL, ref, solver="fatrop"),
    lambda ref: NonlinearMPC(MODEL, ref, solver="sqp"),
    lambda ref: NonlinearMPC(MODEL, ref, solver="rti"),
    lambda ref: NonlinearMPC(MODEL, ref, MPCConfig(torque_limit=1e-3), solver="rti"),  # the DAQP working set
    lambda ref: LinearMPC(MODEL, ref),
], ids=["ipopt", "fatrop", "sqp", "rti", "rti-bounded", "lmpc"])
def test_reset_gives_the_freshly_built_controller_bit_for_bit(make):
    """After 60 steps from an offset, reset() and the same 30 steps again: identical to a new controller's."""
    from experiments.runner import start_state
    from models import Plant, figure_eight

    ref = figure_eight()
    plant = Plant(MODEL, DT, method="rk4", steps=2)

    def run(ctrl, steps):
        x, out = start_state(MODEL, ref, (0.05, -0.05, 0.2)), []
        for k in range(steps):
            r = ctrl.step(x, k * DT)
            out.append((r.u.copy(), r.iterations, r.status))
            x = plant.step(x, r.u)
        return out

    used = make(ref)
    run(used, 60)
    used.reset()
    again, fresh = run(used, 30), run(make(ref), 30)
    for (ua, ia, sa), (ub, ib, sb) in zip(again, fresh):
        assert np.array_equal(ua, ub) and ia == ib and sa is sb


FROM_REST = reference_from_expression(lambda t: ca.vertcat(0.05 * (1 - ca.cos(t)), 0.05 * (t - ca.sin(t))),
                                      name="from_rest")  # speed 0 at t = 0: no heading there


@pytest.mark.parametrize("make", [lambda: LinearMPC(MODEL, FROM_REST), lambda: NonlinearMPC(MODEL, FROM_REST,
                                                                                            solver="rti")],
                         ids=["lmpc", "rti"])
def test_a_reference_from_rest_builds_and_runs(make):
    """At t = 0 the reference has no heading (the flatness map divides by the speed): the LMPC's QP scaling and
    both terminal weights are taken one sample later (LinearMPC raised OSQPException 4 at construction);
    the first step reports the non-finite reference, the next ones track it."""
    from models import Plant

    ctrl = make()
    assert np.all(np.isnan(FROM_REST.sample([0.0])[0, 4:]))  # the premise: no finite state at t = 0
    assert ctrl.problem.first_finite_time(DT) == pytest.approx(DT)
    plant = Plant(MODEL, DT, method="rk4", steps=2)
    x = np.asarray(MODEL.state_from_axle(np.array([0.0, 0.0, math.pi / 2, 0.0, 0.0]))).ravel()
    results = []
    for k in range(60):
        results.append(ctrl.step(x, k * DT))
        x = plant.step(x, results[-1].u)
    assert not results[0].status.ok and "non-finite" in results[0].message
    assert all(r.status.ok for r in results[1:])
    error = np.asarray(MODEL.axle_from_state(x)).ravel()[:2] - FROM_REST.sample([60 * DT])[0, :2]
    assert np.hypot(*error) < 1e-3  # 2 s in, at speeds of 5 cm/s (the LMPC: 0.31 mm)
