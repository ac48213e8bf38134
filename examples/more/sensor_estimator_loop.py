"""
Sensor, estimator, controller, plant in your own loop
=====================================================

A pose sensor only (2 mm, 0.01 rad), an EKF with the input-disturbance model, the RTI, and a
plant whose mass and inertia are 20 % off the model's: the disturbance estimate absorbs the
mismatch (offset-free tracking). Run: ``python examples/more/sensor_estimator_loop.py``.
"""

from __future__ import annotations

from dataclasses import replace

import matplotlib.pyplot as plt
import numpy as np

from experiments.runner import start_state
from models import Plant, PoseSensor, diff_drive, figure_eight, sample_reference
from mpc import ExtendedKalmanFilter, NonlinearMPC

model, reference = diff_drive(), figure_eight()
plant_model = diff_drive(replace(model.params, m=0.9, J=1.2e-3))  # the robot is heavier than the model
controller = NonlinearMPC(model, reference, solver="rti")
dt = controller.config.dt
sensor = PoseSensor(position_std=2e-3, heading_std=0.01)
measure = sensor.on(plant_model).measure  # the real robot's pose, noisy
estimator = ExtendedKalmanFilter.for_controller(  # the controller's model and discretisation
    controller, sensor, x0=sample_reference(model, reference, [0.0]).state[0])
plant = Plant(plant_model, dt)
x, u, rng = start_state(plant_model, reference, (0.05, -0.05, 0.2)), None, np.random.default_rng(0)
errors, disturbance = [], []
for k in range(300):  # 10 s
    y = measure(x, rng.standard_normal(3))
    est = estimator.update(y, u, k * dt)  # x_hat, d_hat, P; a NaN in y is skipped
    u = controller.step(est.x, k * dt, disturbance=est.d).u  # offset-free: predicts with u + d_hat
    x = plant.step(x, u)
    p = np.asarray(plant_model.axle_from_state(x)).ravel()[:2]
    errors.append(np.hypot(*(p - reference.sample([(k + 1) * dt])[0, :2])))
    disturbance.append(1e3 * np.asarray(est.d))
print(f"RMS axle-midpoint error over the last 5 s: {1e3 * np.sqrt(np.mean(np.square(errors[150:]))):.3f} mm, "
      f"disturbance estimate {1e3 * est.d} mN m")

# %%
# Through pose measurements alone the disturbance estimate is itself driven by the 2 mm noise.
times = dt * np.arange(1, 301)
fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(7, 5), constrained_layout=True)
top.semilogy(times, errors)
top.set_ylabel("position error [m]")
bottom.plot(times, disturbance)
bottom.legend(["right wheel", "left wheel"])
bottom.set_ylabel("disturbance estimate [mN m]")
bottom.set_xlabel("t [s]")
plt.show()
