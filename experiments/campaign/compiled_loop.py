"""Campaign runs whose whole closed loop runs in C: the compiled controller against an RK4 plant in C.

A campaign controller set to run as exported C (``[controller.nmpc] options = {compiled = true}``:
the registry's ``rti-c`` / ``lmpc-c``, a :class:`mpc.CompiledController`) runs its closed loop in C
when everything in the loop can be C (:func:`loop_refusal` says why not otherwise): the plant
``method = "rk4"`` (with the scenario's drive, if any: dead time, whole or fractional, slew, lag, as
:class:`models.actuation.Drive` steps it, in ``loop.c``), a full-state sensor
(noise allowed: the normal draws come from Python), no estimator, and no ``model.*`` draws (those
rebuild the controller). Drawn ``plant.*`` parameters run in C where the robot has a parametric model
(:data:`PARAMETRIC_ROBOTS`: the differential drive, :func:`models.diff_drive_parametric`, the same
equations with the parameters an input): its plant is compiled once and given each sample's values;
a robot without one (the car) compiles its plant with its parameters as constants, so its drawn plant
is refused. Elsewhere the compiled controller runs in the Python loop
(:func:`experiments.runner.run_closed_loop`), as any controller.

The loop (``loop.c``, :data:`LOOP_SOURCE`, built next to the controller's export, one library per
controller export and plant structure) does what :func:`experiments.runner.run_closed_loop` does for such a
run, in the same order: measure (the sensor's ``h``, then its noise), convert to the controller's
state (``state_from_output``), step the controller, clip to the torque limit, add the disturbance,
step the plant (CasADi's code of the plant's RK4 map, ``models.integrate.discrete_map``, with the
sample's parameters ``p``; with a drive, its pieces of the sample, ``models.integrate.drive_segment_map``,
the disturbance added after the drive). The record is built from the returned arrays as the runner
builds it (:func:`run_loop_in_c`), so the metrics are the Python loop's (to round-off; the controller's
times are the C step's).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import pickle
import subprocess
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from models.actuation import Drive
from models.diffdrive import COORDINATES, diff_drive_parametric
from models.feedforward import sample_reference
from models.integrate import discrete_map, drive_segment_map
from models.robot import ParametricRobot, torque_limits
from models.validation import check_vector
from mpc import CompiledController, Status
from mpc.export import C_STATUSES
from mpc.export.example import DRIVE_SOURCE, drive_defines
from mpc.export.rti_c import C_FLAGS, generate_c

from ..runner import ClosedLoopRecord, finished_record

__all__ = ["LOOP_SOURCE", "PARAMETRIC_ROBOTS", "loop_refusal", "run_loop_in_c"]

#: The robots whose plant the loop in C takes with its parameters an input (``coordinates -> model``).
PARAMETRIC_ROBOTS = {"diff_drive": lambda coordinates: diff_drive_parametric(coordinates or COORDINATES[0])}

_STATUS = tuple(Status[name] for name in C_STATUSES)
_libraries: dict[str, Any] = {}
_lock = threading.Lock()

LOOP_SOURCE = r"""/* loop.c: the closed loop of @name@ against an RK4 plant (by experiments.campaign.compiled_loop).
   loop_simulate runs what experiments.runner.run_closed_loop runs for a campaign task (full-state sensor,
   no estimator; the plant's drive as models.actuation.Drive steps it) and fills the caller's arrays. */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <string.h>
#include <time.h>

#include "@name@.h"
#include "loop_fn.h"

#define NX @NAME@_NX
#define NU @NAME@_NU
#define NQ @nq@
/* the drive (models.actuation.Drive): DRIVE 0 ideal, 1 a whole-sample delay only (each sample one hold of a
   past command), 2 pieces of a sample integrated by loop_segment (a fractional delay, a rate limit, a lag) */
@drive_defines@#define DRIVE_HOLD_STEP(x, v, out) eval1(loop_plant, x, v, params, out, iw, w)
#define DRIVE_SEGMENT_STEP(x, p, out) eval1(loop_segment, x, p, NULL, out, iw, w)
static const int POSITIONS[2] = {@ix@, @iy@};

typedef int (*eval_fn)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);

static void eval1(eval_fn f, const double *a, const double *b, const double *c, double *out, casadi_int *iw,
                  double *w)
{
    const casadi_real *arg[3];
    casadi_real *res[1];
    arg[0] = a; arg[1] = b; arg[2] = c; res[0] = out;
    f(arg, res, iw, w, 0);
}

@drive_source@
static double now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

int loop_simulate(const double *x0, const double *params, int steps, double dt, const double *normals,
                  const double *noise_std, const double *disturbance, const double *limit, double *states,
                  double *measurement, double *measured, double *u_command, double *u_applied, double *u_drive,
                  int *status, int *iterations, double *cost, double *solve_time, int *failures, char *message);

/* params: the plant's parameters (its robot's parametric model's p; none for a plant compiled with them) */
int loop_simulate(const double *x0, const double *params, int steps, double dt, const double *normals,
                  const double *noise_std, const double *disturbance, const double *limit, double *states,
                  double *measurement, double *measured, double *u_command, double *u_applied, double *u_drive,
                  int *status, int *iterations, double *cost, double *solve_time, int *failures, char *message)
{
    static casadi_int iw[LOOP_IW];
    static double w[LOOP_W];
    double x[NX], y[NX], xc[NX], u[NU], v[NU], scale[NX];
    @name@_info info;
    @name@_mem *m = @name@_create();
    int i, k;
    if (!m) { snprintf(message, 256, "out of memory"); return -100; }
    for (i = 0; i < NX; ++i) states[i] = x[i] = x0[i];
    *failures = 0;
#if DRIVE
    queued = 0;
#endif
    for (k = 0; k < steps; ++k) {
        double t = (double)k * dt, t0;
        int err;
        eval1(loop_h, x, params, NULL, y, iw, w);
        for (i = 0; i < NX; ++i) scale[i] = noise_std[1];
        scale[POSITIONS[0]] = scale[POSITIONS[1]] = noise_std[0];
        for (i = NQ; i < NX; ++i) scale[i] = noise_std[2] * fabs(y[i]);
        for (i = 0; i < NX; ++i) y[i] = y[i] + scale[i] * normals[k * NX + i];
        memcpy(measurement + k * NX, y, sizeof y);
        eval1(loop_from_output, y, NULL, NULL, xc, iw, w);
        memcpy(measured + k * NX, xc, sizeof xc);
        t0 = now();
        err = @name@_step(m, xc, t, u, &info);
        solve_time[k] = now() - t0;
        if (err) {
            snprintf(message, 256, "step %d: %.200s", k, info.message);
            @name@_free(m);
            return err;
        }
        for (i = 0; i < NU; ++i) {
            u_command[k * NU + i] = u[i];
            u_applied[k * NU + i] = u[i] < -limit[i] ? -limit[i] : (u[i] > limit[i] ? limit[i] : u[i]);
            v[i] = u_applied[k * NU + i] + disturbance[k * NU + i];
        }
        status[k] = info.status;
        iterations[k] = info.iterations;
        cost[k] = info.cost;
        *failures = info.failures;
#if DRIVE
        drive_step(x, u_applied + k * NU, disturbance + k * NU, params, dt, u_drive + k * NU, iw, w);
        (void)v;
#else  /* the ideal drive: the held u_applied + d */
        eval1(loop_plant, x, v, params, x, iw, w);
        memcpy(u_drive + k * NU, u_applied + k * NU, sizeof u);
#endif
        for (i = 0; i < NX; ++i)
            if (!isfinite(x[i])) {
                snprintf(message, 256, "the plant's state became non-finite in sample %d (x[%d] = %g)", k, i, x[i]);
                @name@_free(m);
                return -101;
            }
        memcpy(states + (k + 1) * NX, x, sizeof x);
    }
    @name@_free(m);
    return 0;
}
"""


def loop_refusal(spec: Any, scenario: Any, controller: Any) -> str | None:
    """Why the closed loop of this campaign task cannot run in C (None: it can; module docstring)."""
    if not isinstance(controller, CompiledController):
        return "the controller is not compiled"
    if spec.plant.method != "rk4":
        return f"the plant is {spec.plant.label}: only an RK4 plant runs in C"
    drawn = [p.key for p in spec.parameters if p.key.startswith("model.")]
    if drawn:
        return f"the campaign draws {drawn[0]}: every sample has its own controller model"
    drawn = [p.key for p in spec.parameters if p.key.startswith("plant.")]
    if drawn and scenario.robot not in PARAMETRIC_ROBOTS:
        return (f"the campaign draws {drawn[0]} and the {scenario.robot} has no parametric model (models."
                f"{'/'.join(PARAMETRIC_ROBOTS)}_parametric): its plant would need compiling for every sample")
    if scenario.estimator != "none":
        return f"the scenario's estimator {scenario.estimator!r} runs in Python"
    if scenario.sensor != "full":
        return f"the scenario's sensor {scenario.sensor!r}: only the full-state sensor is in the C loop"
    if getattr(scenario.sensor_spec(), "delay", 0.0):
        return "a delayed sensor is not in the C loop"
    return None


def _plant_parameters(scenario: Any) -> Any:
    """The plant's parameter dataclass (the scenario's plant, else its model)."""
    return scenario.model if scenario.plant is None else scenario.plant


def _parametric_plant(scenario: Any) -> ParametricRobot:
    """The plant with its parameters an input: its robot's parametric model, or (a robot without one) the
    plant built on the scenario's numbers, with no parameters."""
    if scenario.robot in PARAMETRIC_ROBOTS:
        return PARAMETRIC_ROBOTS[scenario.robot](scenario.coordinates)
    model = scenario.plant_model()
    x, u, none = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu), ca.SX.sym("p", 0)
    return ParametricRobot(
        name=model.name, nq=model.nq, nx=model.nx, nu=model.nu, parameter_labels=(),
        forward=ca.Function("forward", [x, u, none], [model.forward(x, u)], ["x", "u", "p"], ["xdot"]),
        output_from_state=ca.Function("output_from_state", [x, none], [model.output_from_state(x)], ["x", "p"],
                                      ["x_out"]),
        state_from_output=ca.Function("state_from_output", [x, none], [model.state_from_output(x)], ["x_out", "p"],
                                      ["x"]))


def _library(controller: CompiledController, plant: ParametricRobot, position_indices: tuple[int, int],
             controller_model: Any, dt: float, plant_steps: int, drive: Drive) -> Any:
    """The loop's library for this controller export, plant and drive (built once into the export's folder)."""
    name = controller.manifest["name"]
    x, u = ca.SX.sym("x", plant.nx), ca.SX.sym("u", plant.nu)
    p = ca.SX.sym("p", plant.forward.size1_in(2))
    rk4 = discrete_map(plant, dt, "rk4", plant_steps)
    # loop_h: the full-state sensor's h (models.FullStateSensor: y = output_from_state(x)) with the plant's p
    functions = [ca.Function("loop_plant", [x, u, p], [rk4(x, u, p)], ["x", "u", "p"], ["x_next"]),
                 ca.Function("loop_h", [x, p], [plant.output_from_state(x, p)], ["x", "p"], ["y"]),
                 ca.Function("loop_from_output", [x], [controller_model.state_from_output(x)], ["y"], ["x"])]
    if not drive.holds:  # pieces of a sample: Plant's map over one (models.integrate.drive_segment_map)
        segment = drive_segment_map(plant, drive.actuator_time_constant, "rk4", plant_steps)
        piece = ca.SX.sym("p", segment.size1_in(1))
        functions.append(ca.Function("loop_segment", [x, piece], [segment(x, piece)], ["x0", "p"], ["xf"]))
    i, j = position_indices
    sizes = [max(int(getattr(f, k)()) for f in functions) for k in ("sz_iw", "sz_w")]
    text = (LOOP_SOURCE.replace("@name@", name).replace("@NAME@", name.upper()).replace("@nq@", str(plant.nq))
            .replace("@ix@", str(int(i))).replace("@iy@", str(int(j)))
            .replace("@drive_defines@", drive_defines(drive, plant.forward.size1_in(2)))
            .replace("@drive_source@", DRIVE_SOURCE)
            .replace('#include "loop_fn.h"', f'#include "loop_fn.h"\n#define LOOP_IW {max(sizes[0], 1)}'
                                             f'\n#define LOOP_W {max(sizes[1], 1)}'))
    digest = hashlib.sha256((controller.manifest["version"] + text).encode())
    for f in functions:
        digest.update(f.serialize().encode())
    folder = controller.folder / f"loop_{digest.hexdigest()[:16]}"
    lib_path = folder / "libloop.so"
    key = str(lib_path)
    with _lock:
        if key in _libraries:
            return _libraries[key]
        if not lib_path.exists():  # built in a folder of its own, then moved: workers may build it at once
            folder.mkdir(exist_ok=True)
            with tempfile.TemporaryDirectory(dir=folder) as tmp:
                build = Path(tmp)
                generate_c(build, "loop_fn", functions)
                (build / "loop.c").write_text(text)
                objects = [str(controller.folder / f"{s[:-2]}.o") for s in controller.manifest["sources"]]
                includes = [f"-I{controller.folder}"] + [f"-I{controller.folder / d}"
                                                         for d in controller.manifest.get("includes", [])]
                proc = subprocess.run(["cc", *C_FLAGS, *includes, "-fPIC", "-shared", "-Wl,-Bsymbolic", "-o",
                                       "libloop.so", "loop.c", "loop_fn.c", *objects, "-lm"], cwd=build,
                                      capture_output=True, text=True)
                if proc.returncode:
                    raise RuntimeError(f"cc failed on the loop of {controller.folder}:\n{proc.stderr[-3000:]}")
                for source in ("loop.c", "loop_fn.c", "loop_fn.h"):  # (kept beside the library, to read)
                    os.replace(build / source, folder / source)
                os.replace(build / "libloop.so", lib_path)
        lib = ctypes.CDLL(str(lib_path))
        fn = lib.loop_simulate
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_double, *([ctypes.c_void_p] * 16)]
        _libraries[key] = fn
        return fn


def _full_state(plant_model: Any) -> Any:
    from models.sensors import FullStateSensor

    return FullStateSensor().on(plant_model)


@dataclass
class _Fixed:
    """What every run of one controller setting and plant structure shares: built on its first run.

    ``labels_model``: the first run's plant, for the record's labels and bounds and the reference's output
    at t = 0 (neither depends on the parameters a parametric plant takes).
    """

    labels_model: Any
    plant: ParametricRobot
    simulate: Any
    outputs: Any
    start_output: np.ndarray
    refs: dict[tuple[int, str], Any] = field(default_factory=dict)


_fixed: dict[tuple, _Fixed] = {}


def _shared(controller: CompiledController, scenario: Any, controller_model: Any, reference: Any,
            plant_steps: int, setting: bytes, steps: int) -> _Fixed:
    numbers = None if scenario.robot in PARAMETRIC_ROBOTS else _plant_parameters(scenario)
    drive = scenario.plant_drive()
    key = (setting, pickle.dumps((scenario.robot, scenario.coordinates, numbers, drive)), plant_steps, steps)
    with _lock:
        fixed = _fixed.get(key)
    if fixed is None:
        labels_model = scenario.plant_model()
        plant = _parametric_plant(scenario)
        simulate = _library(controller, plant, labels_model.position_indices, controller_model, float(scenario.dt),
                            plant_steps, Drive(plant.nu, float(scenario.dt), input_delay=drive["input_delay"],
                                               actuator_time_constant=drive["actuator_time_constant"],
                                               torque_rate_limit=drive["torque_rate_limit"]))
        fixed = _Fixed(labels_model, plant, simulate, plant.output_from_state.map(steps + 1),
                       sample_reference(labels_model, reference, [0.0]).output[0].copy())
        with _lock:
            if len(_fixed) >= 16:
                _fixed.pop(next(iter(_fixed)))
            _fixed[key] = fixed
    return fixed


def run_loop_in_c(controller: CompiledController, scenario: Any, controller_model: Any, reference: Any, steps: int,
                  plant_steps: int, torque_bound: Any, disturbance: Any, reference_mode: str, controller_label: str,
                  setting: bytes) -> ClosedLoopRecord:
    """The closed-loop record of one campaign task run in C (see the module docstring; what
    :func:`experiments.runner.run_closed_loop` returns for the same arguments, the controller's times aside).

    ``setting``: the worker's cache key of the controller (its settings, model, reference and config):
    the plant, the loop's library and the reference samples are built once per setting and plant.

    Raises
    ------
    ValueError
        When a controller step refuses its input or the plant's state becomes non-finite (the C loop's message).
    """
    fixed = _shared(controller, scenario, controller_model, reference, plant_steps, setting, steps)
    plant_model, simulate = fixed.labels_model, fixed.simulate
    params = np.ascontiguousarray(fixed.plant.values(_plant_parameters(scenario)), dtype=float)
    # start_state(plant_model, reference, scenario.initial_offset), with the reference's output at 0 kept
    output = fixed.start_output.copy()
    output[[*plant_model.position_indices, plant_model.heading_index]] += check_vector(
        "offset", scenario.initial_offset, 3)
    x0 = np.asarray(fixed.plant.state_from_output(output, params)).ravel()
    dt = float(scenario.dt)
    nx, nu = plant_model.nx, plant_model.nu
    sensor = scenario.sensor_spec()
    meas = sensor.on(plant_model)
    limit = torque_limits("torque_limit", scenario.torque_limit, nu)
    bound = limit if torque_bound is None else torque_limits("torque_bound", torque_bound, nu)
    times = np.arange(steps + 1) * dt
    disturbance_rng, noise_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(scenario.seed).spawn(2))
    disturbances = (np.zeros((steps, nu)) if disturbance is None
                    else disturbance.sample(times[:-1], disturbance_rng, nu))
    noise_draws = noise_rng.standard_normal((steps, meas.ny))
    ref = fixed.refs.get((steps, reference_mode))
    if ref is None:
        ref = fixed.refs[(steps, reference_mode)] = sample_reference(controller_model, reference, times,
                                                                     mode=reference_mode, zoh_dt=dt)
    noise_std = np.array([sensor.position_std, sensor.heading_std, sensor.speed_relative_std], dtype=float)
    states, measurement, measured = np.empty((steps + 1, nx)), np.empty((steps, nx)), np.empty((steps, nx))
    u_command, u_applied, u_drive = np.empty((steps, nu)), np.empty((steps, nu)), np.empty((steps, nu))
    status, iterations = np.empty(steps, dtype=np.intc), np.empty(steps, dtype=np.intc)
    cost, solve_time = np.empty(steps), np.empty(steps)
    failures = ctypes.c_int(0)
    message = ctypes.create_string_buffer(256)
    x0 = np.ascontiguousarray(x0, dtype=float)
    disturbances = np.ascontiguousarray(disturbances, dtype=float)
    noise_draws = np.ascontiguousarray(noise_draws, dtype=float)
    with _lock:  # (the loop's library holds its own controller and work arrays: one call at a time)
        err = simulate(x0.ctypes.data, params.ctypes.data, steps, dt, noise_draws.ctypes.data, noise_std.ctypes.data,
                       disturbances.ctypes.data, np.ascontiguousarray(limit).ctypes.data, states.ctypes.data,
                       measurement.ctypes.data, measured.ctypes.data, u_command.ctypes.data, u_applied.ctypes.data,
                       u_drive.ctypes.data, status.ctypes.data, iterations.ctypes.data, cost.ctypes.data,
                       solve_time.ctypes.data, ctypes.byref(failures), message)
    if err:
        raise ValueError(f"the closed loop in C stopped: {message.value.decode()}")
    outputs = np.asarray(fixed.outputs(states.T, params)).T
    drive = scenario.plant_drive()
    rate_bound = drive["torque_rate_bound"]
    rate_bound = None if rate_bound is None else torque_limits("torque_rate_bound", rate_bound, nu)
    record = finished_record(
        plant_model, reference, meas, limit,
        controller=controller_label, scenario=scenario.name, dt=dt, t=times, state=states, output=outputs,
        reference_output=ref.output, reference_state=ref.state, measured=measured, measurement=measurement,
        u_command=u_command, u_applied=u_applied, disturbance=disturbances, u_feedforward=ref.torque[:-1],
        status=tuple(_STATUS[s] for s in status), solve_time=solve_time,
        iterations=iterations.astype(int), cost=cost, torque_bound=np.array(bound),
        predictions=None, seed=int(scenario.seed), u_drive=u_drive, torque_rate_bound=rate_bound,
        obstacles=(),
    )
    controller.failures = int(failures.value)
    return record
