r"""The discrete algebraic Riccati equation and the PBH tests, for the LQR and the Kalman filter.

:func:`dare` solves

.. math::

    P = A^T P A - A^T P B (R + B^T P B)^{-1} B^T P A + Q

with ``scipy.linalg.solve_discrete_are`` (cached like the other scipy results, so that
a short run does not import scipy.linalg). :func:`uncontrollable_modes` is the
Popov-Belevitch-Hautus test: the eigenvalues ``z`` of ``A`` in a region with
``rank [A - zI, B] < n``, the modes that ``B`` cannot move (for an observability
test pass ``A^T, C^T``).

This module may import numpy, scipy (lazily) and :mod:`smartbeam_cli.cache` only.
"""

from __future__ import annotations

import numpy as np

from smartbeam_cli.cache import cached


def dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The stabilising solution ``P`` of the DARE (scipy.linalg.solve_discrete_are).

    Raises
    ------
    numpy.linalg.LinAlgError or ValueError
        No stabilising solution (scipy's message).
    """
    inputs = {"A": np.asarray(A, float), "B": np.asarray(B, float),
              "Q": np.asarray(Q, float), "R": np.atleast_2d(np.asarray(R, float))}

    def solve():
        import scipy.linalg

        return {"P": scipy.linalg.solve_discrete_are(inputs["A"], inputs["B"], inputs["Q"],
                                                     inputs["R"])}

    return cached("solve_discrete_are", inputs, solve)["P"]


def uncontrollable_modes(A: np.ndarray, B: np.ndarray, outside: float = 1.0,
                         tol: float = 1e-11) -> np.ndarray:
    """Eigenvalues ``z`` of ``A`` with ``|z| >= outside`` that ``B`` cannot control (PBH).

    ``outside = 1`` gives the unstabilisable modes; a mode counts as uncontrollable
    when the smallest singular value of ``[A - zI, B]`` is below ``tol`` times the
    larger of 1 and ``A``'s largest entry, ``B`` being scaled to that size first.
    """
    A, B = np.asarray(A, float), np.atleast_2d(np.asarray(B, float))
    if B.shape[0] != A.shape[0]:
        B = B.T
    n = A.shape[0]
    # B scaled to A's size: the test must not depend on the units of B (a process-noise
    # covariance of 1e9 V^2 made every mode look uncontrollable against 1e-9 max|B|).
    scale = max(np.max(np.abs(A)), 1.0)
    b_max = np.max(np.abs(B)) if B.size else 0.0
    B = B * (scale / b_max) if b_max > 0 else B
    bad = []
    for z in np.linalg.eigvals(A):
        if abs(z) < outside * (1 - 1e-12):
            continue
        smallest = np.linalg.svd(np.hstack([A - z * np.eye(n), B]), compute_uv=False)[-1]
        if smallest < tol * scale:
            bad.append(z)
    return np.array(bad, dtype=complex)


def unit_circle_modes(A: np.ndarray, B: np.ndarray, tol: float = 1e-13) -> np.ndarray:
    """Eigenvalues of ``A`` on the unit circle that ``B`` cannot control (PBH).

    Used with a covariance for ``B``, whose entries may span many decades (1e12 V^2 on
    the plant's states, 1e-4 on a disturbance model): the tolerance is close to the
    singular values' rounding.
    """
    bad = uncontrollable_modes(A, B, outside=1.0, tol=tol)
    return bad[np.abs(np.abs(bad) - 1) < 1e-9]
