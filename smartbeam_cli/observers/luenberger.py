"""Conventional (Luenberger) observer by discrete pole placement.

A :class:`~smartbeam_cli.observers.linear.LinearObserver` in prediction form; this
module only designs its gain. It may import numpy, scipy (lazily), the cache and
the observer modules.
"""

from __future__ import annotations

import numpy as np

from smartbeam_cli._json import complex_list
from smartbeam_cli.cache import cached
from smartbeam_cli.errors import DesignError
from smartbeam_cli.observers.linear import LinearObserver
from smartbeam_cli.plant import DiscretePlant


class LuenbergerObserver(LinearObserver):
    r"""Prediction-form Luenberger observer.

    .. math::

        \hat x(k+1|k) = \Phi \hat x(k|k-1) + \Gamma u(k)
                        + K_e \big(y(k) - c\,\hat x(k|k-1)\big)

    with :math:`K_e` placed (``scipy.signal.place_poles`` on the dual pair) so
    that :math:`\Phi - K_e c` has the desired eigenvalues. The controller at
    sample ``k`` uses :math:`\hat x(k|k-1)`; the disturbance is not modelled,
    so it shows up as estimation error. With the paper's poles
    (0.3, 0.8, -0.3, -0.8) this reproduces the printed :math:`K_e` (Section 4).

    Parameters
    ----------
    plant : DiscretePlant
        Discrete model; its ``Phi`` and ``Gamma`` are used.
    row : ndarray, shape (n,)
        Output row of the observer's measurement.
    poles : sequence of complex
        Desired eigenvalues of :math:`\Phi - K_e c`, inside the unit circle.
    """

    def __init__(self, plant: DiscretePlant, row: np.ndarray, poles):
        self.Phi = plant.Phi
        self.Gamma = plant.Gamma[:, 0]
        self.row = np.asarray(row, dtype=float)
        n = plant.n
        poles = np.asarray(poles, dtype=complex)
        if poles.shape != (n,):
            raise DesignError(f"needs {n} poles, got {poles.size}", key="observer.poles")
        if np.any(np.abs(poles) >= 1):
            raise DesignError(f"poles must lie inside the unit circle, got {poles.tolist()}",
                              key="observer.poles")
        if not np.any(poles.imag):
            poles = poles.real
        def place():
            import scipy.signal

            placed = scipy.signal.place_poles(self.Phi.T, self.row[:, None], poles)
            return {"gain": placed.gain_matrix}

        try:
            # Cached (smartbeam_cli.cache): importing scipy.signal dominates a short run.
            gain = cached("place_poles", {"A": self.Phi.T, "B": self.row[:, None],
                                          "poles": np.asarray(poles)}, place)["gain"]
        except ValueError as exc:
            raise DesignError(f"pole placement failed: {exc}", key="observer.poles") from None
        self.poles = poles
        self.Ke = gain[0]  # (n,)
        self.eigenvalues = np.linalg.eigvals(self.Phi - np.outer(self.Ke, self.row))
        super().__init__(n, self.Phi, self.Gamma, self.row, np.zeros(n), self.Ke)

    def design_report(self):
        return {
            "kind": "luenberger",
            "form": self.form,
            "Ke": self.Ke.tolist(),
            "desired_poles": complex_list(self.poles),
            "error_eigenvalues": complex_list(self.eigenvalues),
            "checks": [
                {"name": "observer error eigenvalues inside unit circle",
                 "passed": bool(np.all(np.abs(self.eigenvalues) < 1)),
                 "value": float(np.max(np.abs(self.eigenvalues)))},
            ],
        }

