r"""The loop's digital part: what runs on the real-time target each sample.

Of the loop's blocks, the gating test, the measurement fusion, the observer, the control
law and the actuator limits are computed by the controller; the plant, the sensors, their
converters and faults, and the computation delay are the world it is connected to.
:class:`DigitalController` is that part alone, as the reference loop
(:func:`smartbeam_cli.engine.simulate`) runs it and as ``smartbeam export`` writes it in C
(:mod:`smartbeam_cli.export`): each sample it takes the readings as they reach it and
returns its command.

The limits are applied to the command in the controller, before the delay:
:math:`v(k) = \mathrm{clip}(\mathrm{clip}(u_{cmd}(k), v(k-1) \pm \tau\dot u_{max}),
\pm u_{max})`, and the plant receives :math:`u(k) = v(k - \delta)`. Limits commute with a
pure delay that starts from rest, so this is :mod:`smartbeam_cli.actuator`'s
:math:`u(k)` exactly; the observer predicts with that :math:`u(k)`, which the controller
knows from its own past commands (no measurement of the applied drive is needed).

This module may import numpy, math and the block modules (observers, controllers, fusion,
actuator).
"""

from __future__ import annotations

import math
from collections import deque
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from smartbeam_cli.engine import Loop


class DigitalController:
    """Gating, fusion, observer, control law and limits of a loop, one sample per call.

    Parameters
    ----------
    loop : Loop
        The loop whose digital part this is (its plant and sensors are not used).
    x_hat0 : ndarray (n_model,)
        Initial estimate, in the design model's coordinates.

    Attributes
    ----------
    x_hat : ndarray (n_model,)
        The estimate the last :meth:`step` used, V-state units.
    u_command : float
        The control law's command of the last step before the limits, V.
    s : float
        Sliding variable ``c x_hat`` (NaN without one).
    y_meas : float
        The observer input's one measurement (fused or single; NaN: no sensor used).
    innovation : float
        ``c x_hat_prior - y_meas`` before the correction.
    d_hat : float
        The observer's estimate of the disturbance of the sample before the last step
        (NaN before the second step, or without an estimate).
    used : ndarray of bool (m,)
        Which readings the last step used (present and accepted by the gating).
    accepted : ndarray of bool (m,)
        Which readings passed the gating test (all, without gating).
    """

    def __init__(self, loop: Loop, x_hat0: np.ndarray):
        self.loop = loop
        self.observer, self.control_law = loop.observer, loop.controller
        self.source, self.gate = loop.observer_input, loop.gating
        self.actuation, self.delay = loop.actuation, loop.actuation.delay
        self.feedforward = loop.controller.feedforward
        self._state = self.observer.initial_state(np.asarray(x_hat0, dtype=float))
        self._k = 0
        self._d_estimate = 0.0  # feed-forward estimate of d(k) before any is known
        self._last = 0.0  # v(k-1)
        self._queue = deque([0.0] * self.delay)  # v(k-delay) .. v(k-1)
        m = len(loop.sensors)
        self.x_hat = np.zeros(loop.model.n)
        self.u_command = 0.0
        self.s = math.nan
        self.y_meas = math.nan
        self.innovation = math.nan
        self.d_hat = math.nan
        self.used = np.ones(m, dtype=bool)
        self.accepted = np.ones(m, dtype=bool)

    def _read(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The readings with 0 where none exists, and which of them the observer uses."""
        present = np.isfinite(z)
        use = present
        if self.gate is not None:
            prior = self.observer.prior(self._state)
            self.accepted = self.gate.accept(z - self.loop.model_rows @ prior)
            use = present & self.accepted
        self.used = use
        return z, use

    def _correct(self, z: np.ndarray) -> tuple[object, object]:
        """Fuse the readings and correct the estimate; the measurement and its mask."""
        z, use = self._read(z)
        source, obs = self.source, self.observer
        self.y_meas = source.combine_used(z, use)
        # A missing channel corrects nothing: every sensor of a vector measurement has its
        # own, the one measurement of a fused or single input exists if any of its own do.
        mu = source.measurement(np.where(use, z, 0.0)) if source.vector else self.y_meas
        mask = use if source.vector else math.isfinite(self.y_meas)
        self.innovation = float(obs.prior(self._state) @ source.row - self.y_meas)
        self._state, self.x_hat = obs.correct(self._state, mu, mask)
        if obs.has_disturbance_estimate:
            if self._k > 0:
                self.d_hat = obs.disturbance_estimate(self._state)
            self._d_estimate = obs.disturbance_feedforward(self._state, self._k)
        return mu, mask

    def step(self, z: np.ndarray, d_measured: float = math.nan) -> float:
        """One sample: the readings ``z`` (m,) in, the limited command ``v(k)`` out, V.

        ``z`` holds each sensor's reading as it reaches the controller (after its
        converter and faults; NaN where there is none). ``d_measured`` is the
        disturbance drive, read only by ``feedforward: measured``.
        """
        mu, mask = self._correct(np.asarray(z, dtype=float))
        d_ff = d_measured if self.feedforward == "measured" else self._d_estimate
        self.u_command, self.s = self.control_law.control(self.x_hat, d_ff)
        v = self.actuation.limit(self.u_command, self._last)
        self._last = v
        if self.delay:
            self._queue.append(v)
            u = self._queue.popleft()  # v(k - delay): what the plant receives now
        else:
            u = v
        self._state = self.observer.predict(self._state, self.x_hat, mu, u, mask)
        self._k += 1
        return v

    def finish(self, z: np.ndarray) -> float:
        """Read and correct once more (no command): the estimate of the last step's d."""
        self._correct(np.asarray(z, dtype=float))
        return self.d_hat
