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
    sensors = array([0.01, 0.05])
    fusion = MinimumVarianceFusion(sensors)
    assert fusion.weights.sum() == pytest.approx(1.0)
    assert fusion.variance < sensors.variances.min()
    x = np.array([0.3, 1, 2, 3])
    assert fusion.combine(sensors.measure(x, np.zeros(2))) == pytest.approx(0.3)


def test_two_sensor_form_of_eq13_corrected():
    # z = z_i + R_i (R_i + R_j)^-1 (z_j - z_i) gives Eq. 14; the printed form starting
    # from z_j does not (its weights are 1 + w and -w).
    Ri, Rj = 0.01, 0.05
    fusion = MinimumVarianceFusion(array([Ri, Rj]))
    zi, zj = 0.7, -0.2
    corrected = zi + Ri / (Ri + Rj) * (zj - zi)
    assert fusion.combine(np.array([zi, zj])) == pytest.approx(corrected)
    printed_weights = np.array([-Ri / (Ri + Rj), 1 + Ri / (Ri + Rj)])
    printed_variance = printed_weights**2 @ np.array([Ri, Rj])
    assert printed_variance > Rj > 1 / (1 / Ri + 1 / Rj)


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
