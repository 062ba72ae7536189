r"""Sensor faults: what each sensor's reading suffers, sample by sample.

Each fault acts from ``start`` for ``duration`` seconds, on samples
``round(start / tau) <= k < round((start + duration) / tau)``:

- ``bias``: ``value`` V added to the reading;
- ``drift``: ``rate * (t - start)`` V added (``rate`` in V/s);
- ``noise_burst``: the noise's variance multiplied by ``factor`` (its standard
  deviation by ``sqrt(factor)``);
- ``stuck``: the converter's output holds the last reading before the fault (0 V if
  the fault starts at the first sample);
- ``dropout``: no reading at all. The observer is corrected only by the sensors that
  remain (fusion renormalises its weights over them); with none, it predicts only.

A reading is ``z = c x + s n + a`` (``s`` the noise scale, ``a`` the added offset),
then the sensor's ADC (:mod:`smartbeam_cli.adc`), then the stuck hold. The fault
schedule is the same in every noise realisation.

:class:`FaultTable` holds the per-sample arrays that both engines read. This module
may import numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KINDS = ("bias", "drift", "stuck", "dropout", "noise_burst")


@dataclass(frozen=True)
class Fault:
    """One fault of one sensor (module docstring); times in s."""

    kind: str
    start: float
    duration: float
    value: float = 0.0
    rate: float = 0.0
    factor: float = 1.0

    def samples(self, tau: float, n: int) -> slice:
        """The samples it acts on, within ``0..n-1``."""
        first = int(np.rint(self.start / tau))
        last = int(np.rint((self.start + self.duration) / tau))
        return slice(min(max(first, 0), n), min(max(last, 0), n))


@dataclass(frozen=True)
class FaultTable:
    """Per-sample fault effects of every sensor, arrays of shape (samples, m).

    Attributes
    ----------
    offset : ndarray
        Added to the reading, V.
    noise_scale : ndarray
        Multiplies the noise draw's standard deviation.
    stuck : ndarray of bool
        The reading holds the last one before the fault.
    present : ndarray of bool
        A reading exists (False: dropout).
    """

    offset: np.ndarray
    noise_scale: np.ndarray
    stuck: np.ndarray
    present: np.ndarray

    @property
    def any(self) -> bool:
        """Whether any fault acts at any sample."""
        return bool(np.any(self.offset) or np.any(self.noise_scale != 1) or np.any(self.stuck)
                    or not np.all(self.present))


def fault_table(faults: list[list[Fault]], tau: float, samples: int) -> FaultTable:
    """The table of ``faults[i]`` (sensor i's faults) over ``samples`` samples."""
    m = len(faults)
    offset = np.zeros((samples, m))
    scale = np.ones((samples, m))
    stuck = np.zeros((samples, m), dtype=bool)
    present = np.ones((samples, m), dtype=bool)
    t = np.arange(samples) * tau
    for i, own in enumerate(faults):
        for f in own:
            k = f.samples(tau, samples)
            if f.kind == "bias":
                offset[k, i] += f.value
            elif f.kind == "drift":
                offset[k, i] += f.rate * (t[k] - f.start)
            elif f.kind == "noise_burst":
                scale[k, i] *= np.sqrt(f.factor)
            elif f.kind == "stuck":
                stuck[k, i] = True
            elif f.kind == "dropout":
                present[k, i] = False
            else:
                raise ValueError(f"unknown fault kind {f.kind!r}")
    return FaultTable(offset, scale, stuck, present)


def no_faults(m: int, samples: int = 1) -> FaultTable:
    """A table in which nothing happens."""
    return fault_table([[] for _ in range(m)], 1.0, samples)
