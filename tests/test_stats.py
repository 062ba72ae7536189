"""Confidence intervals and claim fractions against textbook values."""

import numpy as np
import pytest

from smartbeam_cli.stats import fraction, mean_ci


def test_t_interval_matches_the_t_table():
    # 1..5: mean 3, s = sqrt(2.5); t(0.975, 4) = 2.7764 (printed t tables).
    ci = mean_ci([1, 2, 3, 4, 5])
    half = 2.7764 * np.sqrt(2.5) / np.sqrt(5)
    assert ci.mean == 3.0 and ci.n == 5
    assert ci.half_width == pytest.approx(half, rel=5e-5)
    assert ci.low == pytest.approx(3 - half, rel=5e-5)


def test_t_interval_covers_the_true_mean_95_percent_of_the_time():
    rng = np.random.default_rng(0)
    trials = 4000
    covered = sum(ci.low <= 2.0 <= ci.high
                  for ci in (mean_ci(rng.normal(2.0, 3.0, 10)) for _ in range(trials)))
    # Binomial(4000, 0.95): sd 0.0034, so +-0.012 is 3.5 sd.
    assert abs(covered / trials - 0.95) < 0.012


def test_interval_ignores_failed_runs_and_degenerate_samples():
    ci = mean_ci([1.0, np.nan, 3.0, np.inf])
    assert ci.n == 2 and ci.mean == 2.0
    one = mean_ci([4.0])
    assert (one.mean, one.low, one.high, one.n) == (4.0, 4.0, 4.0, 1)
    assert np.isnan(mean_ci([np.nan]).mean)
    with pytest.raises(ValueError):
        mean_ci([1, 2], confidence=1.0)


def test_wilson_interval_matches_the_closed_form():
    # 8 of 10 at 95 %: Wilson interval (0.4902, 0.9433) (Newcombe 1998, Table I style).
    f = fraction([True] * 8 + [False] * 2)
    assert f.value == 0.8
    assert f.low == pytest.approx(0.4902, abs=5e-4)
    assert f.high == pytest.approx(0.9433, abs=5e-4)
    # All held: the interval still has width (upper bound 1, lower 1 - z^2/(n + z^2)).
    f = fraction([True] * 200)
    assert f.value == 1.0 and f.high == 1.0
    assert f.low == pytest.approx(200 / (200 + 1.959964**2), rel=1e-6)
