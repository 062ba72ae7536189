r"""Measurement fusion: what the observer is given as its one measurement.

Minimum-variance measurement fusion (paper, Section 3.2) of N sensors with
independent noise and the same output row:

.. math::

    \bar z = \bar R \sum_i R_i^{-1} z_i, \qquad
    \bar R = \Big(\sum_i R_i^{-1}\Big)^{-1}

which is Eq. 14's variance. For two sensors it is
:math:`\bar z = z^i + R^i (R^i + R^j)^{-1} (z^j - z^i)`; the paper's printed
Eq. 13 starts from :math:`z^j` instead, which would weight the sensors by more
than one in total and not give Eq. 14 (see ``docs/paper-notes.md``).

:func:`c_fusion` and :meth:`Gating.c_test` are the same steps in C for ``smartbeam
export`` (:mod:`smartbeam_cli.export` composes them). This module may import numpy, the
sensors and :mod:`smartbeam_cli._c`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from smartbeam_cli._c import array, dot, literal
from smartbeam_cli.errors import DesignError
from smartbeam_cli.sensors import SensorArray


class ObserverInput(ABC):
    """Maps the sensors' measurements ``z`` (shape ``(..., m)``) to one measurement."""

    #: Output row of the combined measurement, shape (n,).
    row: np.ndarray
    #: Noise variance of the combined measurement, V^2.
    variance: float
    #: Label used in tables ("fused" or a sensor's name).
    label: str

    #: The observer reads every sensor (:meth:`measurement` is ``z`` itself).
    vector: bool = False

    @abstractmethod
    def combine(self, z: np.ndarray) -> np.ndarray:
        """Return the one measurement recorded as ``y_meas``, shape ``(...)``."""

    def measurement(self, z: np.ndarray) -> np.ndarray:
        """What the observer reads: :meth:`combine`, or every sensor's ``z`` (vector)."""
        return self.combine(z)

    def combine_used(self, z: np.ndarray, use: np.ndarray) -> float:
        """:meth:`combine` of the sensors in ``use`` only, its weights renormalised over them.

        NaN when no sensor this input reads is used (a dropout, or all rejected).
        """
        if use.all():
            return float(self.combine(z))
        w = np.where(use, self.weights, 0.0)
        total = w.sum()
        return float(np.where(use, z, 0.0) @ w / total) if total > 0 else float("nan")


class SingleSensor(ObserverInput):
    """Fusion off: the observer reads one named sensor."""

    def __init__(self, sensors: SensorArray, name: str):
        self.i = sensors.index(name)
        self.row = sensors.rows[self.i]
        self.variance = float(sensors.variances[self.i])
        self.label = name
        self.weights = np.eye(len(sensors))[self.i]

    def combine(self, z: np.ndarray) -> np.ndarray:
        return z[..., self.i]


class MinimumVarianceFusion(ObserverInput):
    """Fusion on: inverse-variance weighting of all sensors (Eqs. 13-14, N sensors).

    Raises
    ------
    DesignError
        If the sensors do not all measure the same output row: fusing different
        quantities has no meaning as one measurement.
    """

    def __init__(self, sensors: SensorArray):
        if not np.allclose(sensors.rows, sensors.rows[0], rtol=1e-12, atol=1e-12):
            raise DesignError("fusion needs every sensor to measure the same output row (a "
                              "Kalman filter with measurement: vector reads sensors of "
                              "different rows)", key="fusion.enabled")
        information = 1.0 / sensors.variances
        self.variance = float(1.0 / information.sum())  # Eq. 14
        self.weights = information * self.variance
        self.row = sensors.rows[0]
        self.label = "fused"

    def combine(self, z: np.ndarray) -> np.ndarray:
        return z @ self.weights


class VectorMeasurement(ObserverInput):
    r"""Every sensor as one vector measurement (``observer.measurement: vector``).

    The observer reads ``z`` itself, with ``R = diag(variances)``; the sensors may
    measure different rows. What is recorded as ``y_meas`` (and enters the
    innovation metrics) is the information-weighted combination
    :math:`\sum_i w_i z_i`, :math:`w_i = R_i^{-1} / \sum_j R_j^{-1}`, of row
    :math:`\sum_i w_i c_i`: the fused measurement when every row is the same.
    """

    vector = True

    def __init__(self, sensors: SensorArray):
        information = 1.0 / sensors.variances
        self.variance = float(1.0 / information.sum())
        self.weights = information * self.variance
        self.row = self.weights @ sensors.rows
        self.rows = sensors.rows
        self.variances = sensors.variances
        self.label = "vector"

    def combine(self, z: np.ndarray) -> np.ndarray:
        return z @ self.weights

    def measurement(self, z: np.ndarray) -> np.ndarray:
        return z


class Gating:
    r"""Fault-tolerant fusion: each sensor's innovation is tested before it is fused.

    Sensor ``i`` is left out of sample k when

    .. math::

        \frac{\big(z_i(k) - c_i \hat x^-(k)\big)^2}{S_i} > \text{threshold},
        \qquad S_i = R_i + c_i P c_i^T,

    a chi-square test with one degree of freedom (threshold 9: 3 sigma; 6.63: 1 % false
    alarms for white Gaussian innovations). ``P`` is the Kalman filter's predicted error
    covariance of x; the HOSM and conventional observers have none, so their ``S_i`` is
    the sensor's noise variance alone and the threshold must leave room for their own
    prediction error. With every sensor left out, the observer predicts only.

    Parameters
    ----------
    threshold : float
        Largest accepted normalised squared innovation.
    variances : ndarray (m,)
        ``S_i`` of each sensor, V^2.
    """

    def __init__(self, threshold: float, variances: np.ndarray):
        self.threshold = float(threshold)
        self.variances = np.asarray(variances, dtype=float)

    def accept(self, innovation: np.ndarray) -> np.ndarray:
        """Which sensors pass the test, for their innovations ``z_i - c_i xhat-`` (V)."""
        return innovation**2 <= self.threshold * self.variances

    def c_test(self, rows: np.ndarray, precision: str = "double") -> tuple[str, str]:
        """The test in C: (constants, code) clearing ``use[i]`` and setting ``accepted[i]``.

        ``rows`` (m, n) are the sensors' rows in the observer's model, applied to the
        prior ``s->w`` (its first n entries).
        """
        consts = "\n".join((array("SB_GATE_ROWS", rows, precision),
                            array("SB_GATE_VAR", self.variances, precision)))
        code = ("    /* Gating (smartbeam_cli.fusion.Gating): a reading whose squared innovation\n"
                "       exceeds the threshold times its variance is not used. */\n"
                "    for (j = 0; j < SB_N_SENSORS; ++j) {\n"
                "    " + dot("SB_GATE_ROWS[j]", "s->w", rows.shape[1], "p") + "\n"
                "        nu = z[j] - p;\n"
                f"        s->accepted[j] = nu * nu <= {literal(self.threshold, precision)}"
                " * SB_GATE_VAR[j];\n"
                "        if (use[j] && !s->accepted[j]) use[j] = 0;\n"
                "    }\n")
        return consts, code


def c_fusion(weights: np.ndarray, masked: bool, precision: str = "double") -> tuple[str, str]:
    """:meth:`ObserverInput.combine_used` in C: (constants, code) setting ``y`` and ``has``.

    ``masked``: a reading may be missing or rejected (``use[i]`` 0), and the weights are
    renormalised over the used ones; else every reading is used as it is.
    """
    consts = array("SB_WEIGHTS", weights, precision)
    zero = literal(0.0, precision)
    if not masked:
        return consts, (f"    /* Fusion (smartbeam_cli.fusion): y = sum_i w_i z_i. */\n"
                        f"    y = {zero};\n"
                        "    for (j = 0; j < SB_N_SENSORS; ++j) y = y + z[j] * SB_WEIGHTS[j];\n"
                        "    has = 1;\n")
    return consts, (
        "    /* Fusion (smartbeam_cli.fusion): the used readings, their weights renormalised;\n"
        "       none used: no measurement (NAN). */\n"
        f"    y = {zero}; ws = {zero}; every = 1;\n"
        "    for (j = 0; j < SB_N_SENSORS; ++j) {\n"
        "        if (use[j]) { y = y + z[j] * SB_WEIGHTS[j]; ws += SB_WEIGHTS[j]; }\n"
        "        else if (SB_WEIGHTS[j] != 0) every = 0;\n"
        "    }\n"
        f"    if (!every) y = ws > 0 ? y / ws : NAN;\n"
        "    has = every || ws > 0;\n")
