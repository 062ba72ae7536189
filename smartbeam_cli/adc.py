r"""A sensor's analogue-to-digital converter: mid-tread quantisation and clipping.

With ``bits`` bits over ``[-range, range]`` V the step is
:math:`q = 2\,\mathrm{range} / 2^{bits}` and a reading ``z`` becomes

.. math::

    z_q = \mathrm{clip}\big(q\,\mathrm{round}(z / q),\; -\mathrm{range},\; \mathrm{range}\big)

(mid-tread: 0 V is a level; ``round`` to the nearest level, halves to even as
``numpy.rint``). The quantisation error of an unclipped reading is at most q/2, its
variance about q^2 / 12 (not added to the sensor's noise variance in the designs: the
observer and the fusion are designed on the stated noise, as a user would).

:func:`quantise` is the plain step; :func:`adc_lanes` the compiled loop's (numba
source, compiled by :mod:`smartbeam_cli._kernel`). This module may import numpy only.
"""

from __future__ import annotations

import numpy as np


def adc_step(bits: int, full_scale: float) -> float:
    """The quantisation step, V, of ``bits`` bits over ``[-full_scale, full_scale]``."""
    return 2.0 * full_scale / 2.0**bits


def quantise(z, step, full_scale):
    """``z`` (V) on the grid of ``step`` clipped to ``[-full_scale, full_scale]``.

    A ``step`` of 0 leaves ``z`` as it is (no converter).
    """
    z = np.asarray(z, dtype=float)
    step = np.asarray(step, dtype=float)
    levels = np.where(step > 0, np.rint(z / np.where(step > 0, step, 1.0)) * step, z)
    return np.clip(levels, -np.asarray(full_scale), np.asarray(full_scale))


def adc_lanes(S, L, Z, i, step, full_scale):
    """Sensor ``i``'s reading of every lane (row ``Z + i`` of ``S``) through its converter."""
    if step > 0:
        for ln in range(L):
            z = np.rint(S[Z + i, ln] / step) * step
            S[Z + i, ln] = min(max(z, -full_scale), full_scale)
