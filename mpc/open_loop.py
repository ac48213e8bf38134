"""Open-loop control: the inverse-dynamics feedforward only (the seed's Example 2.11)."""

from __future__ import annotations

import time

import numpy as np

from models.feedforward import zoh_feedforward
from models.reference import Reference
from models.robot import Robot, check_controlled
from models.validation import check_vector

from .config import MPCConfig
from .contract import Status, StepResult, check_state


class OpenLoop:
    """Feedforward torques along the reference, ignoring the measured state.

    Parameters
    ----------
    model : Robot
    reference : Reference
    config : MPCConfig, optional
        Only ``dt``, ``reference_mode`` and ``feedforward_rule`` are used
        (the held-sample torque over [t, t + dt)). The torque is not bounded
        here: a plant with a torque limit saturates it and says so.
    """

    name = "open_loop"
    #: The measured state is not used (a closed loop may give it no state measurement).
    needs_state = False

    def __init__(self, model: Robot, reference: Reference, config: MPCConfig | None = None) -> None:
        self.model = check_controlled(model)
        self.config = MPCConfig() if config is None else config
        self._ff = zoh_feedforward(model, reference, self.config.dt, self.config.reference_mode,
                                   self.config.feedforward_rule)

    def reset(self) -> None:
        """Nothing to forget."""

    def step(self, x: np.ndarray, t: float, disturbance: np.ndarray | None = None) -> StepResult:
        """Feedforward torque for [t, t + dt); ``x`` is checked but not used.

        ``disturbance``: an estimate of the input disturbance d (the plant feels u + d);
        the torque is then u_ff - d, the MPCs' feedforward target.
        """
        start = time.perf_counter()
        x, t = check_state(x, t, self.model.nx)
        u = np.asarray(self._ff(t)).ravel()
        if disturbance is not None:
            u = u - check_vector("disturbance", disturbance, self.model.nu)
        return StepResult(u=u, status=Status.OPEN_LOOP, solve_time=time.perf_counter() - start, iterations=0,
                          x_pred=x.reshape(1, -1), u_pred=u.reshape(1, -1), cost=float("nan"), t=t)
