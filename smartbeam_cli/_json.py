"""Small helpers that turn numeric results into JSON-friendly values."""

from __future__ import annotations

import math

import numpy as np


def complex_list(values) -> list:
    """Floats for real values, ``[re, im]`` pairs for complex ones."""
    out = []
    for v in np.atleast_1d(values):
        v = complex(v)
        out.append(v.real if abs(v.imag) < 1e-12 else [v.real, v.imag])
    return out


def from_complex_list(values) -> np.ndarray:
    """The inverse of :func:`complex_list`: a complex array."""
    return np.array([complex(*v) if isinstance(v, list) else complex(v) for v in values])


def finite_or_none(value: float) -> float | None:
    """``None`` (JSON null) for NaN and infinities: JSON has no NaN."""
    return value if math.isfinite(value) else None
