r"""Plant: the continuous model, its zero-order-hold discretisation and canonical form.

Symbols (paper, Section 2, Eqs. 1-2):

- ``A, B, E, C``: continuous state, control-input, disturbance-input and output
  matrices, :math:`\dot x = Ax + Bu + Ed`, :math:`y = Cx`.
- ``tau``: sampling interval, s.
- ``Phi`` (:math:`\Phi_\tau`), ``Gamma`` (:math:`\Gamma_\tau`), ``E_d``
  (:math:`E_\tau`): the zero-order-hold discrete model
  :math:`x(k+1) = \Phi_\tau x(k) + \Gamma_\tau u(k) + E_\tau d(k)`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from smartbeam_cli.cache import cached
from smartbeam_cli.errors import DesignError


def paper_beam() -> ContinuousPlant:
    """Return the fourth-order beam model printed in the paper's Section 2, Eq. 1.

    This is the *input* of the whole design (identified model of the cantilever
    with two piezo sensors, control and disturbance actuators; Arunshankar and
    Umapathy 2012). Every discrete matrix and gain is derived from it.
    Inputs u and d are actuator voltages (V), output y is sensor voltage (V).
    """
    A = [
        [92.1084, 64.5070, -39.8911, 65.1749],
        [-159.5286, 14.3813, 112.5734, -118.4229],
        [116.4182, -111.6173, -15.247, 160.9807],
        [-63.1027, 39.0227, -63.7560, -93.4438],
    ]
    B = [[-0.5220], [0.2457], [-0.3766], [0.7240]]
    E = [[-0.0141], [-0.0387], [0.0421], [0.0058]]
    C = [[1.0, 0.0, 0.0, 0.0]]
    return ContinuousPlant(A, B, E, C)


@dataclass(frozen=True)
class ContinuousPlant:
    """Continuous LTI plant with one control input and one disturbance input.

    Parameters
    ----------
    A : array_like, shape (n, n)
        System matrix, 1/s.
    B : array_like, shape (n, 1)
        Control-input matrix (control actuator voltage, V).
    E : array_like, shape (n, 1)
        Disturbance-input matrix (disturbance actuator voltage, V).
    C : array_like, shape (1, n)
        Controlled-output row (sensor voltage, V).
    """

    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    C: np.ndarray

    def __post_init__(self) -> None:
        A = np.atleast_2d(np.asarray(self.A, dtype=float))
        n = A.shape[0]
        B = np.asarray(self.B, dtype=float).reshape(n, 1) if np.size(self.B) == n else None
        E = np.asarray(self.E, dtype=float).reshape(n, 1) if np.size(self.E) == n else None
        C = np.asarray(self.C, dtype=float).reshape(1, n) if np.size(self.C) == n else None
        if A.shape != (n, n):
            raise DesignError(f"A must be square, got shape {A.shape}", key="plant.A")
        for name, M in (("B", B), ("E", E), ("C", C)):
            if M is None:
                raise DesignError(f"{name} must have {n} entries to match A", key=f"plant.{name}")
        for name, M in (("A", A), ("B", B), ("E", E), ("C", C)):
            if not np.all(np.isfinite(M)):
                raise DesignError("entries must be finite numbers", key=f"plant.{name}")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "E", E)
        object.__setattr__(self, "C", C)

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    def discretize(self, tau: float, cache: bool = True) -> DiscretePlant:
        """Zero-order-hold discretisation at sampling interval ``tau`` (s).

        Both inputs are held over the interval (the disturbance actuator is
        driven by the same sampled hardware), so ``scipy.signal.cont2discrete``
        is applied to ``[B E]`` at once (its result is cached, see
        :mod:`smartbeam_cli.cache`, unless ``cache`` is false: a plant drawn once per
        realisation would fill the cache with entries never read again).
        """
        if not tau > 0:
            raise DesignError(f"sampling interval must be > 0 s, got {tau}", key="plant.tau")
        BE = np.hstack([self.B, self.E])

        def zoh():
            import scipy.signal

            Phi, Gd, Cd, _, _ = scipy.signal.cont2discrete(
                (self.A, BE, self.C, np.zeros((1, 2))), tau, method="zoh")
            return {"Phi": Phi, "Gd": Gd, "Cd": Cd}

        d = cached("cont2discrete-zoh", {"A": self.A, "BE": BE, "C": self.C, "tau": float(tau)},
                   zoh) if cache else zoh()
        return DiscretePlant(Phi=d["Phi"], Gamma=d["Gd"][:, :1], E_d=d["Gd"][:, 1:], C=d["Cd"],
                             tau=tau)


@dataclass(frozen=True)
class DiscretePlant:
    r"""Discrete LTI plant :math:`x(k+1) = \Phi x(k) + \Gamma u(k) + E_d d(k)`, :math:`y = Cx`.

    Attributes
    ----------
    Phi : ndarray, shape (n, n)
        State-transition matrix :math:`\Phi_\tau` (Eq. 2).
    Gamma : ndarray, shape (n, 1)
        Control-input matrix :math:`\Gamma_\tau`, per V of u.
    E_d : ndarray, shape (n, 1)
        Disturbance-input matrix :math:`E_\tau`, per V of d.
    C : ndarray, shape (1, n)
        Controlled-output row.
    tau : float
        Sampling interval, s.
    T : ndarray, shape (n, n)
        Coordinate change from the original continuous model's coordinates,
        ``x_here = T @ x_original`` (identity unless :meth:`to_observable_canonical`).
    """

    Phi: np.ndarray
    Gamma: np.ndarray
    E_d: np.ndarray
    C: np.ndarray
    tau: float
    T: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Number of states."""
        return self.Phi.shape[0]

    @property
    def transform(self) -> np.ndarray:
        """``T`` with ``x_here = T @ x_original`` (identity if never transformed)."""
        return np.eye(self.n) if self.T is None else self.T

    def observability_matrix(self) -> np.ndarray:
        """Return ``[C; C Phi; ...; C Phi^(n-1)]``."""
        rows = [self.C]
        for _ in range(self.n - 1):
            rows.append(rows[-1] @ self.Phi)
        return np.vstack(rows)

    def to_observable_canonical(self) -> DiscretePlant:
        r"""Return the same plant in observable canonical form (the paper's Eq. 2 layout).

        In that form the first column of ``Phi`` holds the negated coefficients of
        the characteristic polynomial :math:`z^n + a_1 z^{n-1} + \dots + a_n`, the
        super-diagonal is ones and ``C = [1, 0, ..., 0]``.

        Raises
        ------
        DesignError
            If ``(Phi, C)`` is not observable.
        """
        n = self.n
        obs = self.observability_matrix()
        if np.linalg.matrix_rank(obs) < n:
            raise DesignError("(Phi, C) is not observable: no observable canonical form",
                              key="plant.C")
        coeffs = np.real(np.poly(self.Phi))
        Phi_o = np.zeros((n, n))
        Phi_o[:, 0] = -coeffs[1:]
        Phi_o[: n - 1, 1:] = np.eye(n - 1)
        C_o = np.zeros((1, n))
        C_o[0, 0] = 1.0
        obs_o = DiscretePlant(Phi_o, self.Gamma, self.E_d, C_o, self.tau).observability_matrix()
        # x_o = T x maps observability matrices: O = O_o T.
        T = np.linalg.solve(obs_o, obs)
        return DiscretePlant(
            Phi=Phi_o,
            Gamma=T @ self.Gamma,
            E_d=T @ self.E_d,
            C=C_o,
            tau=self.tau,
            T=T @ self.transform,
        )

    def step(self, x: np.ndarray, u: np.ndarray | float, d: np.ndarray | float) -> np.ndarray:
        """Advance one sample; ``x`` is ``(..., n)``, ``u`` and ``d`` broadcast over ``...``."""
        u = np.asarray(u)[..., None]
        d = np.asarray(d)[..., None]
        return x @ self.Phi.T + u * self.Gamma[:, 0] + d * self.E_d[:, 0]
