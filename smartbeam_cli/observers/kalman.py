r"""Steady-state discrete Kalman filter, optionally with a disturbance model.

The filter is designed on the discrete model, augmented with a model of the
disturbance drive :math:`d` where one is chosen:

- ``none``: :math:`w = x`, :math:`A_w = \Phi_\tau`;
- ``random_walk``: :math:`w = [x; d]`, :math:`d(k+1) = d(k) + \eta(k)`;
- ``sinusoid`` at ``f`` Hz: :math:`w = [x; \zeta]`, :math:`\zeta(k+1) = R_\theta
  \zeta(k) + \eta(k)` with :math:`R_\theta` the rotation by
  :math:`\theta = 2\pi f\tau`, :math:`d = \zeta_1` (an undamped oscillator at f;
  its states are :math:`[A\sin, A\cos]` of the sine).

so that :math:`A_w = [[\Phi_\tau, E_\tau h], [0, A_d]]`, :math:`B_w = [\Gamma_\tau; 0]`,
:math:`H = [C_m, 0]`. The process noise is
:math:`Q_w = \mathrm{blkdiag}(Q, \sigma_d^2 I)` with
:math:`Q = \sigma_p^2 E_\tau E_\tau^T + \sigma_s^2 I` (``process_variance``,
``state_variance``) or a given ``Q``; the measurement noise :math:`R` is the
fused measurement's variance or, for ``measurement: vector``,
:math:`\mathrm{diag}(R_i)` of every sensor (the multi-sensor filter).

With :math:`P` the predicted error covariance (the DARE
:math:`P = A_w P A_w^T - A_w P H^T (H P H^T + R)^{-1} H P A_w^T + Q_w`, solved by
``scipy.linalg.solve_discrete_are`` on the dual pair), the current-form gain is
:math:`M = P H^T (H P H^T + R)^{-1}` and the prediction-form gain
:math:`L = A_w M` (python-control's ``dlqe`` gain). Each sample (see
:mod:`smartbeam_cli.observers.linear`): current form
:math:`\hat w = w + M(\mu - H w)`, :math:`w(k+1) = A_w \hat w + B_w u`; prediction
form :math:`w(k+1) = A_w w + B_w u + L(\mu - H w)`.

The disturbance estimates: :math:`\hat d(k) = h \hat\zeta` (the feed-forward's
estimate of d(k)) and :math:`\hat d(k-1) = h A_d^{-1} \hat\zeta` (recorded as
``dhat``, the estimate of the drive that ``y(k)`` first shows): since
:math:`\zeta(k) = A_d \zeta(k-1) + \eta(k-1)` with :math:`\eta(k-1)` independent
of every measurement up to ``k``, it is the conditional mean of
:math:`\zeta(k-1)` too.

This module may import numpy, :mod:`smartbeam_cli.riccati`, the errors and the
observer modules only.
"""

from __future__ import annotations

import math

import numpy as np

from smartbeam_cli._json import complex_list
from smartbeam_cli.errors import DesignError
from smartbeam_cli.observers.linear import LinearObserver
from smartbeam_cli.plant import DiscretePlant
from smartbeam_cli.riccati import dare, uncontrollable_modes, unit_circle_modes

DISTURBANCE_MODELS = ("none", "random_walk", "sinusoid")


def disturbance_model(kind: str, tau: float, frequency: float | None = None):
    """``(A_d, h)`` of a disturbance model: its transition matrix and output row."""
    if kind == "none":
        return np.zeros((0, 0)), np.zeros(0)
    if kind == "random_walk":
        return np.ones((1, 1)), np.ones(1)
    theta = 2 * math.pi * float(frequency) * tau
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s], [-s, c]]), np.array([1.0, 0.0])


def _sufficient(H: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Measurements of one row merged into one of variance ``1 / sum(1 / R_i)``.

    The Riccati equation sees the measurement only through ``H^T R^-1 H``, which
    sensors of exactly the same row enter as their minimum-variance fusion does:
    solving it on the merged rows gives the vector filter the very covariance of the
    fused one, instead of the same one up to the solver's rounding.
    """
    rows, variances = [], []
    for i in range(H.shape[0]):
        same = [j for j in range(H.shape[0]) if np.array_equal(H[j], H[i])]
        if same[0] == i:
            rows.append(H[i])
            variances.append(float(1.0 / (1.0 / R[same]).sum()) if len(same) > 1 else R[i])
    return np.array(rows), np.array(variances)


class KalmanObserver(LinearObserver):
    """Steady-state Kalman filter (module docstring).

    Parameters
    ----------
    plant : DiscretePlant
        Discrete model.
    rows : ndarray (NV, n)
        Measurement rows: the observer input's one row, or every sensor's.
    R : ndarray (NV,)
        Measurement-noise variances, V^2.
    vector : bool
        The rows are every sensor's (``measurement: vector``).
    form : {"current", "prediction"}
    Q : ndarray (n, n)
        Process-noise covariance of the plant's states.
    disturbance : {"none", "random_walk", "sinusoid"}
    disturbance_variance : float
        Variance of the disturbance model's noise, V^2 per sample.
    frequency : float, optional
        The sinusoid's frequency, Hz.
    """

    kind = "kalman"

    def __init__(self, plant: DiscretePlant, rows, R, vector: bool, form: str, Q,
                 disturbance: str = "none", disturbance_variance: float = 0.0,
                 frequency: float | None = None):
        n = plant.n
        rows = np.atleast_2d(np.asarray(rows, dtype=float))
        R = np.atleast_1d(np.asarray(R, dtype=float))
        Q = np.asarray(Q, dtype=float)
        if form not in ("current", "prediction"):
            raise DesignError("form must be current or prediction", key="observer.form")
        if disturbance not in DISTURBANCE_MODELS:
            raise DesignError(f"disturbance must be one of {DISTURBANCE_MODELS}",
                              key="observer.disturbance")
        if Q.shape != (n, n):
            raise DesignError(f"Q must be {n} x {n}, got {Q.shape}", key="observer.Q")
        if not np.allclose(Q, Q.T, rtol=0, atol=1e-12 * max(np.max(np.abs(Q)), 1e-300)):
            raise DesignError("Q must be symmetric", key="observer.Q")
        # Symmetric to 1e-12 is symmetric as typed; scipy's DARE wants it to ~100 ulps (it
        # refused 5e-13 with "Matrix q should be symmetric"), and a covariance is only its
        # symmetric part.
        Q = 0.5 * (Q + Q.T)
        if np.min(np.linalg.eigvalsh(Q)) < -1e-12 * max(np.max(np.abs(Q)), 1e-300):
            raise DesignError("Q must be positive semi-definite", key="observer.Q")
        if disturbance == "sinusoid" and not (frequency is not None and frequency > 0):
            raise DesignError("a sinusoid model needs frequency > 0 Hz",
                              key="observer.frequency")
        if disturbance == "sinusoid" and not frequency < 0.5 / plant.tau:
            raise DesignError(f"frequency {frequency:g} Hz must lie below the Nyquist "
                              f"frequency {0.5 / plant.tau:g} Hz", key="observer.frequency")
        if disturbance != "none" and not disturbance_variance > 0:
            raise DesignError("a disturbance model needs disturbance_variance > 0 (V^2), or "
                              "its mode on the unit circle has no stabilising filter",
                              key="observer.disturbance_variance")
        Ad, h = disturbance_model(disturbance, plant.tau, frequency)
        q = Ad.shape[0]
        no = n + q
        Aw = np.zeros((no, no))
        Aw[:n, :n] = plant.Phi
        Aw[:n, n:] = plant.E_d @ h[None, :]
        Aw[n:, n:] = Ad
        Bw = np.concatenate([plant.Gamma[:, 0], np.zeros(q)])
        H = np.hstack([rows, np.zeros((rows.shape[0], q))])
        Qw = np.zeros((no, no))
        Qw[:n, :n] = Q
        Qw[n:, n:] = disturbance_variance * np.eye(q)
        Rm = np.diag(R)
        undetectable = uncontrollable_modes(Aw.T, H.T)
        if undetectable.size:
            raise DesignError(
                f"the {'augmented ' if q else ''}model is not detectable from the measurement: "
                f"modes {np.round(undetectable, 6).tolist()} do not show in it", key="observer")
        hidden = unit_circle_modes(Aw, Qw)
        if hidden.size:
            raise DesignError(f"modes {np.round(hidden, 6).tolist()} on the unit circle get no "
                              "process noise: raise process_variance or state_variance",
                              key="observer.process_variance")
        Hs, Rs = _sufficient(H, R)
        P = dare(Aw.T, Hs.T, Qw, np.diag(Rs))
        S = H @ P @ H.T + Rm
        Mc = np.linalg.solve(S, H @ P).T  # P H^T S^-1 (S and P symmetric)
        Lp = Aw @ Mc
        self.P, self.Q_w, self.R = P, Qw, Rm
        self.gain_current, self.gain_prediction = Mc, Lp
        self.error_eigenvalues = np.linalg.eigvals(Aw - Lp @ H)
        if not np.all(np.abs(self.error_eigenvalues) < 1):
            raise DesignError("the filter's error dynamics are not stable (max |z| = "
                              f"{np.max(np.abs(self.error_eigenvalues)):.6g})", key="observer")
        self.disturbance, self.frequency = disturbance, frequency
        self.disturbance_variance = float(disturbance_variance)
        Dprev = Dff = None
        if q:
            Dff = np.concatenate([np.zeros(n), h])
            Dprev = np.concatenate([np.zeros(n), np.linalg.solve(Ad.T, h)])  # h Ad^-1
        current = form == "current"
        super().__init__(n, Aw, Bw, H, Mc if current else np.zeros_like(Mc),
                         np.zeros_like(Lp) if current else Lp, vector, Dprev, Dff)
        self.form = form  # also when a gain is 0

    def design_report(self):
        mags = np.abs(self.error_eigenvalues)
        return {
            "kind": "kalman",
            "form": self.form,
            "measurement": "vector (every sensor)" if self.vector else "the observer input",
            "disturbance": self.disturbance,
            **({} if self.frequency is None else {"disturbance_frequency_hz": self.frequency}),
            "n_observer_states": self.n_state,
            "P": self.P.tolist(),
            "Q": self.Q_w.tolist(),
            "R": self.R.tolist(),
            "gain_current": self.gain_current.tolist(),
            "gain_prediction": self.gain_prediction.tolist(),
            "error_eigenvalues": complex_list(self.error_eigenvalues),
            "checks": [
                {"name": "(A_w, H) detectable (value: undetectable modes)", "passed": True,
                 "value": 0},
                {"name": "every mode on the unit circle gets process noise (value: modes "
                         "without)", "passed": True, "value": 0},
                {"name": "error eigenvalues eig(A_w - L H) inside unit circle",
                 "passed": bool(np.all(mags < 1)), "value": float(mags.max())},
            ],
        }
