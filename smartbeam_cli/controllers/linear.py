r"""Linear state feedback: a user's own gain, and the discrete LQR.

Both give :math:`u(k) = -K \hat x(k) + g_d\, d_{ff}(k)`. The compiled step is the
feedback step of :mod:`smartbeam_cli.controllers.base` with no switching term.

The LQR minimises :math:`\sum_k x^T Q x + r u^2` on the discrete model with
:math:`Q = q_{out} C^T C + q_{state} I`:
:math:`K = (r + \Gamma^T P \Gamma)^{-1} \Gamma^T P \Phi` with ``P`` the DARE's
stabilising solution. Its disturbance feed-forward is the one-step optimal one, for a
disturbance known at sample k and white afterwards:
:math:`g_d = -(r + \Gamma^T P \Gamma)^{-1} \Gamma^T P E_\tau` (minimising the same
cost with :math:`x(k+1) = \Phi x + \Gamma u + E_\tau d(k)`), which, unlike a
projection of :math:`E_\tau` on :math:`\Gamma`, does not depend on the coordinates.
It ignores that a real drive persists: against a constant one it can amplify (an audit
measured +4.0 dB without and -1.0 dB with it, on the paper's beam).

This module may import numpy, the controller base, :mod:`smartbeam_cli.riccati` and
:mod:`smartbeam_cli.errors` only.
"""

from __future__ import annotations

import math

import numpy as np

from smartbeam_cli._json import complex_list
from smartbeam_cli.controllers.base import STEP_FEEDBACK, Controller
from smartbeam_cli.errors import DesignError
from smartbeam_cli.plant import DiscretePlant
from smartbeam_cli.riccati import dare, uncontrollable_modes, unit_circle_modes

FEEDFORWARD_MODES = ("none", "estimated", "measured")


class StateFeedback(Controller):
    """``u = -K x_hat`` with a given gain ``K`` (in the loop's coordinates).

    Parameters
    ----------
    plant : DiscretePlant
        Discrete model (for the closed-loop check).
    gain : array_like (n,)
        ``K``, V per state unit.
    key : str
        Scenario key named by design errors.

    Raises
    ------
    DesignError
        ``K`` has the wrong length, or ``Phi - Gamma K`` has an eigenvalue on or
        outside the unit circle.
    """

    kind = "state_feedback"

    def __init__(self, plant: DiscretePlant, gain, key: str = "controller.gain"):
        K = np.asarray(gain, dtype=float).ravel()
        if K.shape != (plant.n,):
            raise DesignError(f"must have {plant.n} entries, got {K.size}", key=key)
        self.K = K
        self.F = -K
        self.d_gain = 0.0
        self.closed_loop_eigenvalues = np.linalg.eigvals(plant.Phi - np.outer(plant.Gamma[:, 0],
                                                                              K))
        largest = float(np.max(np.abs(self.closed_loop_eigenvalues)))
        if not largest < 1:
            raise DesignError("unstable design: eigenvalues of Phi_tau - Gamma_tau K outside the "
                              f"unit circle (max |z| = {largest:.6g})", key=key)

    def control(self, x_hat, d_ff):
        u = x_hat @ self.F
        if self.feedforward != "none":
            u = u + self.d_gain * d_ff
        return u, float("nan")

    def packing(self, n):
        return {"step": STEP_FEEDBACK, "c": np.zeros(n), "F": self.F, "gamma": 0.0,
                "d_gain": self.d_gain, "sliding": False}

    def design_report(self):
        mags = np.abs(self.closed_loop_eigenvalues)
        return {
            "kind": self.kind,
            "K": self.K.tolist(),
            "feedforward": self.feedforward,
            "feedforward_gain": self.d_gain,
            "closed_loop_eigenvalues": complex_list(self.closed_loop_eigenvalues),
            "checks": [{"name": "closed-loop eigenvalues inside unit circle",
                        "passed": bool(np.all(mags < 1)), "value": float(mags.max())}],
        }


class LQR(StateFeedback):
    """Discrete LQR by the DARE (module docstring).

    Parameters
    ----------
    plant : DiscretePlant
        Discrete model.
    q_output, q_state : float
        Weights of ``(C x)^2`` and of ``|x|^2`` (>= 0, not both 0).
    r : float
        Weight of ``u^2``, > 0 (1/V^2 relative to the state weights).
    feedforward : {"none", "estimated", "measured"}
        Disturbance feed-forward: none, the observer's estimate, or the drive signal.
    """

    kind = "lqr"

    def __init__(self, plant: DiscretePlant, q_output: float, q_state: float, r: float,
                 feedforward: str = "none"):
        for key, value in (("q_output", q_output), ("q_state", q_state)):
            if not (value >= 0 and math.isfinite(value)):
                raise DesignError(f"must be >= 0, got {value}", key=f"controller.{key}")
        if not (r > 0 and math.isfinite(r)):
            raise DesignError(f"must be > 0, got {r}", key="controller.r")
        if feedforward not in FEEDFORWARD_MODES:
            raise DesignError(f"feedforward must be one of {FEEDFORWARD_MODES}",
                              key="controller.feedforward")
        n = plant.n
        Phi, Gam, C = plant.Phi, plant.Gamma, plant.C
        self.q_output, self.q_state, self.r = float(q_output), float(q_state), float(r)
        self.Q = q_output * (C.T @ C) + q_state * np.eye(n)
        if not np.any(self.Q):
            raise DesignError("q_output and q_state are both 0: nothing to minimise",
                              key="controller.q_output")
        unstabilisable = uncontrollable_modes(Phi, Gam)
        if unstabilisable.size:
            raise DesignError("(Phi_tau, Gamma_tau) is not stabilisable: modes "
                              f"{np.round(unstabilisable, 6).tolist()} cannot be moved",
                              key="controller")
        # A mode on the unit circle that Q does not see has no stabilising DARE solution.
        hidden = unit_circle_modes(Phi.T, self.Q)
        if hidden.size:
            raise DesignError(f"modes {np.round(hidden, 6).tolist()} on the unit circle are "
                              "not weighted by Q: raise q_state above 0", key="controller.q_state")
        self.P = dare(Phi, Gam, self.Q, np.array([[r]]))
        S = r + float(Gam[:, 0] @ self.P @ Gam[:, 0])
        K = (Gam[:, 0] @ self.P @ Phi) / S
        super().__init__(plant, K, key="controller")
        self.feedforward = feedforward
        self.d_gain = -float(Gam[:, 0] @ self.P @ plant.E_d[:, 0]) / S

    def design_report(self):
        report = super().design_report()
        report.update({"q_output": self.q_output, "q_state": self.q_state, "r": self.r,
                       "P": self.P.tolist()})
        report["checks"] = [
            {"name": "(Phi_tau, Gamma_tau) stabilisable (value: unstabilisable modes)",
             "passed": True, "value": 0},
            *report["checks"],
        ]
        return report
