r"""Sensors: noisy measurements of output rows of the plant state.

Each sensor ``i`` gives :math:`z_i(k) = c_i x(k) + n_i(k)` with
:math:`n_i(k) \sim \mathcal N(0, R_i)` white and independent of the other
sensors (paper, Section 4: sensor I has R = 0.01 V^2, sensor II R = 0.05 V^2),
then, where given, its faults (:mod:`smartbeam_cli.faults`) and its converter
(:mod:`smartbeam_cli.adc`). This module may import numpy and those two modules.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from smartbeam_cli.adc import adc_step, quantise
from smartbeam_cli.errors import DesignError
from smartbeam_cli.faults import Fault


@dataclass(frozen=True)
class Sensor:
    """One sensor.

    Parameters
    ----------
    name : str
        Identifier, used for the ``z_<name>`` time-series column.
    row : ndarray, shape (n,)
        Output row in the plant's (canonical) coordinates, V per state unit.
    variance : float
        Measurement-noise variance :math:`R_i`, V^2.
    adc : tuple of (int, float), optional
        ``(bits, range)`` of its converter (None: exact readings).
    faults : tuple of Fault
        Its faults.
    """

    name: str
    row: np.ndarray
    variance: float
    adc: tuple | None = None
    faults: tuple[Fault, ...] = ()


class SensorArray:
    """A set of sensors read at the same instants.

    Parameters
    ----------
    sensors : sequence of Sensor
        At least one sensor; names must be unique.
    """

    def __init__(self, sensors: list[Sensor]):
        if not sensors:
            raise DesignError("at least one sensor is needed", key="sensors")
        names = [s.name for s in sensors]
        if len(set(names)) != len(names):
            raise DesignError(f"sensor names must be unique, got {names}", key="sensors")
        for i, s in enumerate(sensors):
            if not (np.isfinite(s.variance) and s.variance > 0):
                raise DesignError(f"variance must be > 0 V^2, got {s.variance}",
                                  key=f"sensors.{i}.variance")
        self.sensors = list(sensors)
        self.names = names
        self.rows = np.vstack([np.asarray(s.row, dtype=float) for s in sensors])  # (m, n)
        self.variances = np.array([s.variance for s in sensors])  # (m,)
        #: Each converter's step and full scale, V (0 and inf: none).
        self.adc_step = np.array([0.0 if s.adc is None else adc_step(*s.adc) for s in sensors])
        self.adc_range = np.array([np.inf if s.adc is None else float(s.adc[1])
                                   for s in sensors])
        #: Each sensor's faults.
        self.faults = [list(s.faults) for s in sensors]

    def __len__(self) -> int:
        return len(self.sensors)

    def without_noise(self) -> SensorArray:
        """The same sensors with zero noise variance (noise-free frequency responses).

        Designs already built on this array (fusion weights, observer gains) are kept
        by their owners; only the noise the engines add becomes zero.
        """
        quiet = object.__new__(SensorArray)
        quiet.sensors = [dataclasses.replace(s, variance=0.0) for s in self.sensors]
        quiet.names = list(self.names)
        quiet.rows = self.rows.copy()
        quiet.variances = np.zeros(len(self.sensors))
        quiet.adc_step, quiet.adc_range = self.adc_step.copy(), self.adc_range.copy()
        quiet.faults = [list(f) for f in self.faults]
        return quiet

    def index(self, name: str) -> int:
        """Position of the sensor called ``name``."""
        try:
            return self.names.index(name)
        except ValueError:
            raise DesignError(f"no sensor named {name!r}; sensors are {self.names}") from None

    def draw_noise(self, rng: np.random.Generator, n_samples: int) -> np.ndarray:
        """Draw the measurement noise of ``n_samples`` samples, shape ``(n_samples, m)``, V."""
        return rng.standard_normal((n_samples, len(self))) * np.sqrt(self.variances)

    def measure(self, x: np.ndarray, noise: np.ndarray, scale=1.0, offset=0.0) -> np.ndarray:
        """Return ``z = ADC(rows @ x + scale noise + offset)``, ``x`` (..., n), ``z`` (..., m).

        ``scale`` and ``offset`` are the faults' noise scale and added offset.
        """
        z = x @ self.rows.T + noise * scale + offset
        if np.any(self.adc_step > 0):
            z = quantise(z, self.adc_step, self.adc_range)
        return z
