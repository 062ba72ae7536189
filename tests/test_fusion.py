"""Sensors and minimum-variance fusion: Eq. 14 by Monte Carlo, Eq. 13 corrected."""

import numpy as np
import pytest

from smartbeam_cli.errors import DesignError
from smartbeam_cli.fusion import MinimumVarianceFusion, SingleSensor
from smartbeam_cli.sensors import Sensor, SensorArray

ROW = np.array([1.0, 0, 0, 0])


def array(variances, rows=None):
    rows = rows or [ROW] * len(variances)
    pairs = enumerate(zip(rows, variances, strict=True))
    return SensorArray([Sensor(f"s{i}", r, v) for i, (r, v) in pairs])


@pytest.mark.parametrize("variances", [[0.01, 0.05], [0.02, 0.02, 0.08], [1.0]],
                         ids=["paper-pair", "three", "one"])
def test_fused_variance_is_eq14_by_monte_carlo(variances):
    sensors = array(variances)
    fusion = MinimumVarianceFusion(sensors)
    expected = 1.0 / np.sum(1.0 / np.array(variances))  # Eq. 14, N sensors
    assert fusion.variance == pytest.approx(expected, rel=1e-12)
    rng = np.random.default_rng(0)
    n = 200_000
    noise = sensors.draw_noise(rng, n)
    fused_error = fusion.combine(noise)
    # Sample variance of n Gaussian draws: relative standard error sqrt(2/n) = 0.3 %.
    assert np.var(fused_error) == pytest.approx(expected, rel=5 * np.sqrt(2 / n))
    # Each sensor's noise has its stated variance too.
    np.testing.assert_allclose(np.var(noise, axis=0), variances, rtol=5 * np.sqrt(2 / n))


def test_fusion_is_unbiased_and_beats_every_sensor():
    # Inverse-variance weights of R = 0.01, 0.05: 100 / 120 and 20 / 120 = 5/6 and 1/6.
    sensors = array([0.01, 0.05])
    fusion = MinimumVarianceFusion(sensors)
    np.testing.assert_allclose(fusion.weights, [5 / 6, 1 / 6], rtol=1e-12)
    assert fusion.variance == pytest.approx(1 / 120, rel=1e-12)
    # Two different readings: (0.7 / 0.01 - 0.2 / 0.05) / 120 = (70 - 4) / 120 = 0.55;
    # equal weights would give 0.25, the weights swapped -0.05.
    assert fusion.combine(np.array([0.7, -0.2])) == pytest.approx(0.55, rel=1e-12)
    # Unbiased: the same true output through both sensors comes back unchanged.
    x = np.array([0.3, 1, 2, 3])
    assert fusion.combine(sensors.measure(x, np.zeros(2))) == pytest.approx(0.3, rel=1e-12)
    # Minimum variance by Monte Carlo: any other weights summing to one do worse.
    noise = sensors.draw_noise(np.random.default_rng(1), 100_000)
    best = np.var(fusion.combine(noise))
    for w in (0.5, 0.7, 0.95, 1.0):
        assert np.var(noise @ np.array([w, 1 - w])) > best


def test_two_sensor_form_of_eq13_corrected():
    # z = z_i + R_i (R_i + R_j)^-1 (z_j - z_i) gives Eq. 14; the printed form starting
    # from z_j, z_j + R_i (R_i + R_j)^-1 (z_i - z_j), has the weights -1/6 and 7/6 and a
    # variance 0.01 / 36 + 49 * 0.05 / 36 = 0.0683 V^2, above both sensors'.
    Ri, Rj = 0.01, 0.05
    fusion = MinimumVarianceFusion(array([Ri, Rj]))
    zi, zj = 0.7, -0.2
    assert fusion.combine(np.array([zi, zj])) == pytest.approx(0.7 - 0.9 / 6, rel=1e-12)
    printed = zj + Ri / (Ri + Rj) * (zi - zj)  # -0.2 + 0.9 / 6 = -0.05
    assert abs(fusion.combine(np.array([zi, zj])) - printed) == pytest.approx(0.6)
    assert fusion.variance == pytest.approx(1 / 120, rel=1e-12)  # not 0.0683


def test_single_sensor_reads_the_named_sensor():
    sensors = array([0.01, 0.05])
    single = SingleSensor(sensors, "s1")
    assert single.combine(np.array([1.0, 2.0])) == 2.0
    assert single.variance == 0.05


def test_fusion_of_different_rows_is_refused():
    with pytest.raises(DesignError, match="same output row"):
        MinimumVarianceFusion(array([0.01, 0.05], rows=[ROW, np.array([0, 1.0, 0, 0])]))


@pytest.mark.parametrize("variance", [0.0, -0.01, float("nan")])
def test_nonpositive_variance_is_refused(variance):
    with pytest.raises(DesignError, match="variance"):
        array([variance])


def test_unknown_sensor_and_duplicate_names_are_refused():
    with pytest.raises(DesignError, match="no sensor named"):
        SingleSensor(array([0.01]), "nope")
    with pytest.raises(DesignError, match="unique"):
        SensorArray([Sensor("a", ROW, 1.0), Sensor("a", ROW, 1.0)])
