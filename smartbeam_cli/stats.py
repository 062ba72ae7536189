"""Statistics over noise realisations: means, confidence intervals, claim fractions.

The quantiles come from scipy.stats (``t.ppf``; the Wilson interval of a fraction from
``binomtest``). The t-interval itself, ``t std / sqrt(n)``, is written out because
scipy's helpers for it (``t.interval``, ``ttest_1samp(...).confidence_interval``) give
NaN for a zero spread, with a warning, and a metric that every realisation shares (the
open loop's, a noise-free case's) has exactly that.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.stats


@dataclass(frozen=True)
class Interval:
    """Mean of a sample with a two-sided confidence interval for the mean.

    Attributes
    ----------
    mean : float
        Sample mean (NaN if no finite value).
    low, high : float
        Bounds of the interval (equal to the mean for one value; NaN for none).
    n : int
        Number of finite values used.
    confidence : float
        Confidence level, e.g. 0.95.
    """

    mean: float
    low: float
    high: float
    n: int
    confidence: float

    @property
    def half_width(self) -> float:
        """``(high - low) / 2``."""
        return 0.5 * (self.high - self.low)


def t_half_width(std, n, confidence: float = 0.95):
    """Half-width of the Student-t interval for a mean: ``t(n - 1) std / sqrt(n)``.

    Works elementwise on arrays (one group per element); 0 where ``n == 1``
    (the interval collapses to the value), NaN where ``n == 0``.

    Parameters
    ----------
    std : float or ndarray
        Sample standard deviation (``ddof=1``) of each group.
    n : int or ndarray
        Number of values in each group.
    confidence : float
        Two-sided confidence level, ``0 < confidence < 1``.
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    n = np.asarray(n)
    t = scipy.stats.t.ppf(0.5 + confidence / 2, df=np.maximum(n - 1, 1))
    half = np.where(n > 1, t * (np.asarray(std, dtype=float) / np.sqrt(np.maximum(n, 1))), 0.0)
    return np.where(n > 0, half, np.nan)


def mean_ci(values, confidence: float = 0.95) -> Interval:
    """Student-t confidence interval for the mean of independent values.

    Non-finite values (failed runs) are left out; ``n`` says how many remain.

    Parameters
    ----------
    values : array_like
        One value per independent realisation.
    confidence : float
        Two-sided confidence level, ``0 < confidence < 1``.
    """
    x = np.asarray(values, dtype=float).ravel()
    x = x[np.isfinite(x)]
    n = x.size
    std = float(x.std(ddof=1)) if n > 1 else np.nan
    half = float(t_half_width(std, n, confidence))
    mean = float(x.mean()) if n else np.nan
    return Interval(mean, mean - half, mean + half, n, confidence)


@dataclass(frozen=True)
class Fraction:
    """How often a claim held over realisations, with a Wilson score interval.

    Attributes
    ----------
    held, n : int
        Realisations in which the claim held, and realisations compared.
    low, high : float
        Wilson score interval for the true fraction at ``confidence``.
    """

    held: int
    n: int
    low: float
    high: float
    confidence: float

    @property
    def value(self) -> float:
        """``held / n`` (NaN for no realisation)."""
        return self.held / self.n if self.n else float("nan")


def fraction(outcomes, confidence: float = 0.95) -> Fraction:
    """Fraction of True outcomes with its Wilson score interval.

    The Wilson interval (``scipy.stats.binomtest(...).proportion_ci(method="wilson")``)
    stays inside [0, 1] and is informative at 0 % and 100 %, where the normal
    approximation collapses to a point.
    """
    b = np.asarray(outcomes, dtype=bool).ravel()
    n, held = int(b.size), int(b.sum())
    if n == 0:
        return Fraction(0, 0, np.nan, np.nan, confidence)
    low, high = _wilson(held, n, float(confidence))
    return Fraction(held, n, low, high, confidence)


@functools.lru_cache(maxsize=65536)
def _wilson(held: int, n: int, confidence: float) -> tuple[float, float]:
    """The Wilson interval of ``held`` in ``n``, remembered.

    A reproduction asks for the same few counts thousands of times (the amplitude study:
    ~12,000 claims over ~100 distinct counts), and ``binomtest`` also computes the exact
    test's p-value (~1 ms).
    """
    ci = scipy.stats.binomtest(held, n).proportion_ci(confidence_level=confidence,
                                                      method="wilson")
    # At 0 and n the bound is exactly 0 or 1; rounding would leave ~1e-18.
    return (0.0 if held == 0 else float(ci.low)), (1.0 if held == n else float(ci.high))
