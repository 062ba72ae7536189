"""Higher-order sliding-mode (HOSM) observer with implicit super-twisting injection.

Its compiled step is the linear observer's (:mod:`smartbeam_cli.observers.linear`)
with the super-twisting injection of :mod:`smartbeam_cli.observers.super_twisting`.
This module may import numpy, scipy (lazily), the cache and the observer modules.
"""

from __future__ import annotations

import numpy as np

from smartbeam_cli._json import complex_list
from smartbeam_cli.cache import cached
from smartbeam_cli.errors import DesignError
from smartbeam_cli.observers.base import STEP_SUPER_TWISTING, Observer
from smartbeam_cli.observers.super_twisting import implicit_super_twisting_step
from smartbeam_cli.plant import DiscretePlant


def invariant_zeros(Phi: np.ndarray, E: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Invariant zeros of the triple ``(Phi, E, C)``: finite eigenvalues of the Rosenbrock pencil.

    The zeros are the finite generalised eigenvalues ``z`` of
    ``[[Phi, E], [C, 0]] - z [[I, 0], [0, 0]]`` (scipy.linalg.eigvals).
    """
    n, q = E.shape
    p = C.shape[0]
    M = np.block([[Phi, E], [C, np.zeros((p, q))]])
    N = np.block([[np.eye(n), np.zeros((n, q))], [np.zeros((p, n + q))]])

    def pencil():
        import scipy.linalg

        return {"z": scipy.linalg.eigvals(M, N)}

    # Cached like the other scipy results (smartbeam_cli.cache): a short run then
    # does not pay for importing scipy.linalg.
    z = cached("eigvals-pencil", {"M": M, "N": N}, pencil)["z"]
    return z[np.isfinite(z)]


def null_space(A: np.ndarray) -> np.ndarray:
    """Orthonormal basis of the null space of ``A`` (``scipy.linalg.null_space``, cached)."""
    def compute():
        import scipy.linalg

        return {"N": scipy.linalg.null_space(A)}

    return cached("null_space", {"A": np.asarray(A, dtype=float)}, compute)["N"]


def supertwisting_rate_bound(lam: float, W: float) -> float:
    r"""Largest perturbation-rate bound :math:`\Phi` for which Eq. 11 holds with unit input gain.

    With :math:`\Gamma_m = \Gamma_M = 1` Eq. 11 reads :math:`W > \Phi` and
    :math:`\lambda^2 \ge 4\Phi (W + \Phi)/(W - \Phi)`; the second is the
    binding one, and its boundary is the positive root of
    :math:`4\Phi^2 + (4W + \lambda^2)\Phi - \lambda^2 W = 0`.
    """
    b = 4.0 * W + lam**2
    return float((-b + np.sqrt(b * b + 16.0 * lam**2 * W)) / 8.0)


class HOSMObserver(Observer):
    r"""Current-form HOSM observer (paper Eqs. 5-8, 12) on the discrete model.

    The construction of Eqs. 5-8 is applied to the discrete triple
    ``(Phi, E_d, c)``. A change of coordinates :math:`x \mapsto Tx` brings it to

    .. math::

        T \Phi T^{-1} = \begin{bmatrix} A_{11} & A_{12} \\ A_{21} & A_{22} \end{bmatrix},
        \quad T E_d = \begin{bmatrix} 0 \\ c E_d \end{bmatrix},
        \quad c T^{-1} = [0 \; 1]

    (Edwards and Spurgeon's canonical form; :math:`A_{11}` has the invariant zeros
    as eigenvalues), and the gains are (Eq. 8)

    .. math::

        G_l = T^{-1} \begin{bmatrix} A_{12} \\ A_{22} - A_{22}^s \end{bmatrix}, \qquad
        G_n = T^{-1} \begin{bmatrix} 0 \\ 1 \end{bmatrix}.

    Each sample ``k``:

    .. math::

        \hat x(k) &= \hat x^-(k) + \tau G_n v(k)
            \quad\text{(implicit super-twisting on } e_y = c\hat x - y(k)) \\
        \hat x^-(k+1) &= \Phi \hat x(k) + \Gamma u(k) - G_l\, e_y(k)
            \quad\text{(Eq. 6, discrete)}

    This is the *current* form: the sample's own measurement corrects the
    estimate before the control of that sample is computed. The error dynamics
    are :math:`e_1(k+1) = A_{11} e_1(k)` and
    :math:`e_y(k+1) = A_{21} e_1 + A_{22}^s e_y + \tau v - c E_d\, d(k)`, so the
    integral term converges to :math:`c E_d\, d(k-1)/\tau`: the equivalent
    injection, from which ``d`` is reconstructed.

    Parameters
    ----------
    plant : DiscretePlant
        Discrete model (``Phi``, ``Gamma``, ``E_d``, ``tau``).
    row : ndarray, shape (n,)
        Output row ``c`` of the observer's measurement.
    A22s : float
        Stable design parameter :math:`A_{22}^s`, ``|A22s| < 1`` (discrete time).
    lam, W, rho : float
        Super-twisting gains of Eq. 12 (paper: 14, 4, 0.5).
    """

    form = "current"
    has_disturbance_estimate = True

    def __init__(self, plant: DiscretePlant, row, A22s: float, lam: float, W: float, rho: float):
        n = plant.n
        self.n = n
        self.n_state = n + 1
        self.tau = float(plant.tau)
        self.Phi = plant.Phi
        self.Gamma = plant.Gamma[:, 0]
        self.E_d = plant.E_d
        self.row = np.asarray(row, dtype=float)
        self.A22s = float(A22s)
        self.lam, self.W, self.rho = float(lam), float(W), float(rho)
        if not self.lam > 0:
            raise DesignError(f"lam must be > 0, got {lam}", key="observer.lam")
        if not self.W > 0:
            raise DesignError(f"W must be > 0, got {W}", key="observer.W")
        if not 0 < self.rho <= 0.5:
            raise DesignError(f"rho must satisfy 0 < rho <= 0.5 (Eq. 11), got {rho}",
                              key="observer.rho")
        if not abs(self.A22s) < 1:
            raise DesignError(f"A22s must lie inside the unit circle, got {A22s}",
                              key="observer.A22s")

        c = self.row[None, :]
        self.CE = float((c @ self.E_d)[0, 0])
        scale = np.linalg.norm(c) * np.linalg.norm(self.E_d)
        self.rank_CE = int(abs(self.CE) > 1e-12 * max(scale, 1e-300))
        self.zeros = invariant_zeros(self.Phi, self.E_d, c)
        if self.rank_CE != 1:
            raise DesignError("existence condition fails: rank(C E_tau) = 0, must equal q = 1",
                              key="observer")
        if np.any(np.abs(self.zeros) >= 1):
            raise DesignError(
                "existence condition fails: invariant zeros of (Phi_tau, E_tau, C) "
                f"outside the unit circle: {np.round(self.zeros, 6).tolist()}", key="observer")

        # Eq. 5: T0 puts the output last, T1 removes the disturbance from x1.
        N = null_space(c)  # (n, n-1), orthonormal, c N = 0
        T0 = np.vstack([N.T, c])
        E0 = T0 @ self.E_d
        T1 = np.eye(n)
        T1[: n - 1, n - 1] = -E0[: n - 1, 0] / E0[n - 1, 0]
        self.T = T1 @ T0
        self.T_inv = np.linalg.inv(self.T)
        At = self.T @ self.Phi @ self.T_inv
        self.A11, self.A12 = At[: n - 1, : n - 1], At[: n - 1, n - 1:]
        self.A21, self.A22 = At[n - 1:, : n - 1], At[n - 1:, n - 1:]
        unit = np.zeros(n)
        unit[-1] = 1.0
        self.Gl = self.T_inv @ np.concatenate([self.A12[:, 0], self.A22[0] - self.A22s])  # Eq. 8
        self.Gn = self.T_inv @ unit  # Eq. 8
        self.error_eigenvalues = np.concatenate([np.linalg.eigvals(self.A11), [self.A22s]])

    def initial_state(self, x_hat0):
        return np.concatenate([np.asarray(x_hat0, dtype=float), [0.0]])

    def correct(self, state, y_meas, use=True):
        x_prior, z = state[: self.n], state[self.n]
        if not use:  # no measurement: no injection, the integral term holds
            return state, x_prior
        e_free = x_prior @ self.row - y_meas
        _, v, z_new = implicit_super_twisting_step(e_free, z, self.tau, self.lam, self.W,
                                                   self.rho)
        x_hat = x_prior + (self.tau * v) * self.Gn
        return np.concatenate([x_prior, [z_new]]), x_hat

    def predict(self, state, x_hat, y_meas, u, use=True):
        e_y = x_hat @ self.row - y_meas if use else 0.0
        x_prior = x_hat @ self.Phi.T + u * self.Gamma - e_y * self.Gl  # Eq. 6
        return np.concatenate([x_prior, state[self.n:]])

    def disturbance_estimate(self, state):
        return float(self.tau * state[self.n] / self.CE)

    def packing(self):
        n = self.n
        return {"step": STEP_SUPER_TWISTING, "H": self.row[None, :], "Aw": self.Phi,
                "Bw": self.Gamma, "M": self.Gn[:, None], "G": self.Gl[:, None],
                "Dprev": np.zeros(n), "Dff": np.zeros(n), "vector": False,
                "has_estimate": True,
                "st": np.array([self.tau, self.lam, self.W, self.rho, self.CE])}

    def design_report(self, disturbance_rate_bound: float | None = None,
                      bound_source: str = "excitation"):
        r"""Gains, eigenvalues and checks.

        Parameters
        ----------
        disturbance_rate_bound : float, optional
            Bound on :math:`|\dot d|` (V/s), for the Eq. 11 check.
        bound_source : str
            Where that bound comes from, for the report.
        """
        checks = [
            {"name": "rank(C E_tau) = q = 1", "passed": self.rank_CE == 1, "value": self.CE},
            {"name": "invariant zeros of (Phi_tau, E_tau, C) inside unit circle",
             "passed": bool(np.all(np.abs(self.zeros) < 1)),
             "value": float(np.max(np.abs(self.zeros))) if self.zeros.size else 0.0},
            {"name": "|A22s| < 1", "passed": abs(self.A22s) < 1, "value": abs(self.A22s)},
        ]
        rate_max = supertwisting_rate_bound(self.lam, self.W)
        report = {
            "kind": "hosm",
            "form": self.form,
            # The design inputs, so that a report shows what an override changed.
            "lam": self.lam, "W": self.W, "rho": self.rho, "A22s": self.A22s,
            "Gl": self.Gl.tolist(),
            "Gn": self.Gn.tolist(),
            "C_E_tau": self.CE,
            "invariant_zeros": complex_list(self.zeros),
            "error_eigenvalues": complex_list(self.error_eigenvalues),
            "eq11_rate_bound_max": rate_max,
        }
        if disturbance_rate_bound is not None:
            # The integral term tracks f = -C E_tau d / tau; Eq. 11 bounds |df/dt|.
            rate = abs(self.CE) / self.tau * disturbance_rate_bound
            report["eq11_perturbation_rate"] = rate
            report["eq11_disturbance_rate_bound"] = disturbance_rate_bound
            report["eq11_bound_source"] = bound_source
            met = bool(rate <= rate_max)
            where = (f"|dd/dt| <= {disturbance_rate_bound:.4g} V/s (from {bound_source}): "
                     f"perturbation rate {rate:.4g}")
            checks.append({
                "name": "super-twisting sufficient conditions (Eq. 11) for the disturbance bound",
                "passed": met, "value": rate, "soft": True,
                "key": "observer",
                "message": (f"lam = {self.lam:g}, W = {self.W:g} satisfy Eq. 11 for {where} "
                            f"<= {rate_max:.4g}") if met else
                           (f"lam = {self.lam:g}, W = {self.W:g} do not satisfy Eq. 11 for "
                            f"{where} > {rate_max:.4g}; sufficient condition only, the "
                            "observer may still converge"),
            })
        report["checks"] = checks
        return report
