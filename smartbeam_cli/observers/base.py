r"""The observer interface shared by every observer kind.

Each sample ``k`` the engine calls, in this order:

1. ``state, x_hat = correct(state, y_meas)`` -- the estimate of ``x(k)`` that
   the controller uses at sample ``k``. A *prediction-form* observer returns
   its prediction :math:`\hat x(k|k-1)` unchanged; a *current-form* observer
   first corrects it with ``y_meas(k)``.
2. ``state = predict(state, x_hat, y_meas, u)`` -- the prediction of ``x(k+1)``.

State is a flat float array of length ``n_state`` so that a leading batch axis
can be added later without changing the interface.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class Observer(ABC):
    """A discrete state observer for a single-output plant.

    Attributes
    ----------
    form : {"prediction", "current"}
        Which estimate :meth:`correct` returns (see module docstring).
    n : int
        Number of plant states.
    n_state : int
        Length of the observer's internal state array.
    has_disturbance_estimate : bool
        Whether :meth:`disturbance_estimate` returns a number.
    """

    form: str
    n: int
    n_state: int
    has_disturbance_estimate: bool = False

    @abstractmethod
    def initial_state(self, x_hat0: np.ndarray) -> np.ndarray:
        """Observer state before the first sample, from the initial estimate ``x_hat0``."""

    @abstractmethod
    def correct(self, state: np.ndarray, y_meas: float) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(state, x_hat(k))`` after the measurement ``y_meas(k)`` (V)."""

    @abstractmethod
    def predict(self, state: np.ndarray, x_hat: np.ndarray, y_meas: float, u: float) -> np.ndarray:
        """Return the state holding the prediction of ``x(k+1)`` given ``u(k)`` (V)."""

    def prior(self, state: np.ndarray) -> np.ndarray:
        r"""The prediction :math:`\hat x(k|k-1)` held in ``state`` before :meth:`correct`."""
        return state[: self.n]

    def disturbance_estimate(self, state: np.ndarray) -> float:
        """Estimate of ``d(k-1)`` (V) available after :meth:`correct` at sample ``k``.

        ``d(k-1)`` first shows in ``y(k)``: no observer can know ``d(k)`` before
        ``y(k+1)`` is measured. Observers without an unknown-input estimate
        return NaN.
        """
        return float("nan")

    def design_report(self) -> dict:
        """Gains, eigenvalues and checks of the design, for ``smartbeam design``."""
        return {}
