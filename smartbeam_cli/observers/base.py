r"""The observer interface shared by every observer kind.

Each sample ``k`` the engine calls, in this order:

1. ``state, x_hat = correct(state, y_meas)`` -- the estimate of ``x(k)`` that
   the controller uses at sample ``k``. A *prediction-form* observer returns
   its prediction :math:`\hat x(k|k-1)` unchanged; a *current-form* observer
   first corrects it with ``y_meas(k)``.
2. ``state = predict(state, x_hat, y_meas, u)`` -- the prediction of ``x(k+1)``.

State is a flat float array of length ``n_state`` so that a leading batch axis
can be added later without changing the interface. ``y_meas`` is what the
observer input gives the observer (:meth:`ObserverInput.measurement`): one
number for a fused or single sensor, every sensor's reading for a
vector-measurement observer.

The compiled loop (:mod:`smartbeam_cli._kernel`) runs every observer as one of
three steps, the same for every kind that maps onto it (:meth:`Observer.packing`):
an observer state ``w`` (``n_observer`` entries, the first ``n`` the estimate of x)
corrected by ``w_hat = w + M v`` and predicted by
``w(k+1) = Aw w_hat + Bw u - G (H w_hat - mu)``, where ``mu`` is the measurement
(``NV`` channels) and ``v`` the injection: none (:data:`STEP_PREDICTION`), the
innovation ``mu - H w`` (:data:`STEP_LINEAR_CURRENT`) or tau times the
super-twisting injection (:data:`STEP_SUPER_TWISTING`).

This module may import numpy only.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

#: The compiled loop's observer steps (see the module docstring).
STEP_PREDICTION, STEP_SUPER_TWISTING, STEP_LINEAR_CURRENT = 0, 1, 2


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
    def correct(self, state: np.ndarray, y_meas, use=True) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(state, x_hat(k))`` after the measurement ``y_meas(k)`` (V).

        ``use`` says which of the measurement's channels exist this sample (a bool, or
        one per channel of a vector measurement): a missing one corrects nothing.
        """

    @abstractmethod
    def predict(self, state: np.ndarray, x_hat: np.ndarray, y_meas, u: float,
                use=True) -> np.ndarray:
        """Return the state holding the prediction of ``x(k+1)`` given ``u(k)`` (V)."""

    def prior(self, state: np.ndarray) -> np.ndarray:
        r"""The prediction :math:`\hat x(k|k-1)` held in ``state`` before :meth:`correct`."""
        return state[: self.n]

    def disturbance_feedforward(self, state: np.ndarray, k: int) -> float:
        """Estimate of ``d(k)`` (V) for ``feedforward: estimated`` after :meth:`correct` at ``k``.

        By default the estimate of ``d(k-1)`` (nothing better is known of ``d(k)``),
        and 0 at ``k = 0``, before any estimate exists.
        """
        return self.disturbance_estimate(state) if k > 0 else 0.0

    def packing(self) -> dict:
        """The observer as the compiled loop's step (see the module docstring).

        Returns
        -------
        dict
            ``step`` (a ``STEP_*`` code), ``H`` (NV, n_observer), ``Aw``
            (n_observer, n_observer), ``Bw`` (n_observer,), ``M`` and ``G``
            (n_observer, NV), ``Dprev`` and ``Dff`` (n_observer,: the rows giving the
            estimates of d(k-1) and d(k) from ``w_hat``), ``vector`` (the channels
            are the sensors, not the observer input's one measurement) and ``st``
            (tau, lam, W, rho, C E_tau of a super-twisting step, else zeros).
        """
        raise NotImplementedError(f"{type(self).__name__} has no compiled step")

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
