"""Discrete sliding-mode controller with Gao's reaching law (paper Eqs. 15-20).

This module may import numpy and the controller base only.
"""

from __future__ import annotations

import math

import numpy as np

from smartbeam_cli._json import complex_list
from smartbeam_cli.controllers.base import STEP_FEEDBACK, Controller
from smartbeam_cli.errors import DesignError
from smartbeam_cli.plant import DiscretePlant

FEEDFORWARD_MODES = ("none", "estimated", "measured")


class ReachingLawDSMC(Controller):
    r"""Discrete sliding-mode control by Gao's reaching law.

    With the switching function :math:`s(k) = c^T x(k)` (Eq. 16), the reaching law

    .. math::

        s(k+1) - s(k) = -q\tau\, s(k) - \varepsilon\tau\, \mathrm{sgn}(s(k))
        \qquad \text{(Eq. 15)}

    gives (Eq. 19, and Eq. 20 with the disturbance term)

    .. math::

        u(k) = F x(k) + \gamma\, \mathrm{sgn}(s(k))
               - (c^T\Gamma_\tau)^{-1} c^T E_\tau\, d(k),

        F = -(c^T\Gamma_\tau)^{-1}\,[c^T\Phi_\tau - c^T + q\tau\, c^T], \qquad
        \gamma = -(c^T\Gamma_\tau)^{-1}\,\varepsilon\tau.

    The controller is given the observer's estimate :math:`\hat x(k)` for
    :math:`x(k)`. ``sgn(0) = 0``.

    Parameters
    ----------
    plant : DiscretePlant
        Discrete model.
    c : array_like, shape (n,)
        Switching vector.
    q_tau : float
        :math:`q\tau`, with :math:`0 < 1 - q\tau` required (and ``q_tau > 0``).
    eps_tau : float
        :math:`\varepsilon\tau \ge 0`, V of switching amplitude per unit of ``c^T Gamma``
        (0: no switching term, the controller is the linear state feedback ``F x``).
    feedforward : {"none", "estimated", "measured"}
        Disturbance term of Eq. 20: none, the observer's estimate, or the
        disturbance actuator's drive signal.
    """

    kind = "dsmc"

    def __init__(self, plant: DiscretePlant, c, q_tau: float, eps_tau: float,
                 feedforward: str = "none"):
        n = plant.n
        c = np.asarray(c, dtype=float).ravel()
        if c.shape != (n,):
            raise DesignError(f"c must have {n} entries, got {c.size}", key="controller.c")
        if not q_tau > 0:
            raise DesignError(f"q_tau must be > 0, got {q_tau}", key="controller.q_tau")
        if not 1 - q_tau > 0:
            raise DesignError(f"1 - q_tau must be > 0 (Eq. 15), got q_tau = {q_tau}",
                              key="controller.q_tau")
        if not (eps_tau >= 0 and math.isfinite(eps_tau)):
            raise DesignError(f"eps_tau must be >= 0, got {eps_tau}", key="controller.eps_tau")
        if feedforward not in FEEDFORWARD_MODES:
            raise DesignError(f"feedforward must be one of {FEEDFORWARD_MODES}",
                              key="controller.feedforward")
        cG = float(c @ plant.Gamma[:, 0])
        if abs(cG) <= 1e-12 * np.linalg.norm(c) * np.linalg.norm(plant.Gamma):
            raise DesignError("c^T Gamma_tau = 0: the reaching law cannot be solved for u",
                              key="controller.c")
        self.c = c
        self.q_tau, self.eps_tau = float(q_tau), float(eps_tau)
        self.feedforward = feedforward
        self.c_Gamma = cG
        self.F = -(c @ plant.Phi - c + q_tau * c) / cG  # Eq. 19
        self.gamma = -eps_tau / cG  # Eq. 19
        self.d_gain = -float(c @ plant.E_d[:, 0]) / cG  # Eq. 20, corrected (paper-notes)
        A_cl = plant.Phi + np.outer(plant.Gamma[:, 0], self.F)
        self.closed_loop_eigenvalues = np.linalg.eigvals(A_cl)
        P = np.eye(n) - np.outer(plant.Gamma[:, 0], c) / cG
        self.sliding_eigenvalues = np.linalg.eigvals(P @ plant.Phi)
        if not np.all(np.abs(self.closed_loop_eigenvalues) < 1):
            raise DesignError(
                "unstable design: eigenvalues of Phi_tau + Gamma_tau F outside the unit circle "
                f"(max |z| = {np.max(np.abs(self.closed_loop_eigenvalues)):.6g})",
                key="controller.c")

    def control(self, x_hat, d_ff):
        s = x_hat @ self.c
        u = x_hat @ self.F + self.gamma * np.sign(s)
        if self.feedforward != "none":
            u = u + self.d_gain * d_ff
        return u, s

    def packing(self, n):
        return {"step": STEP_FEEDBACK, "c": self.c, "F": self.F, "gamma": self.gamma,
                "d_gain": self.d_gain, "sliding": True}

    def design_report(self):
        mags = np.abs(self.closed_loop_eigenvalues)
        return {
            "kind": "dsmc",
            "c": self.c.tolist(),
            "c_Gamma_tau": self.c_Gamma,
            "F": self.F.tolist(),
            "gamma": self.gamma,
            "feedforward": self.feedforward,
            "feedforward_gain": self.d_gain,
            "closed_loop_eigenvalues": complex_list(self.closed_loop_eigenvalues),
            "sliding_mode_eigenvalues": complex_list(self.sliding_eigenvalues),
            "checks": [
                {"name": "1 - q_tau > 0", "passed": 1 - self.q_tau > 0, "value": 1 - self.q_tau},
                {"name": "c^T Gamma_tau != 0", "passed": True, "value": self.c_Gamma},
                {"name": "closed-loop eigenvalues inside unit circle",
                 "passed": bool(np.all(mags < 1)), "value": float(mags.max())},
            ],
        }
