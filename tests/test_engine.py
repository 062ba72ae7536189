"""Engine, excitation and metrics against independent references."""

import numpy as np
import pytest
import scipy.signal

from smartbeam_cli.controllers import OpenLoop, ReachingLawDSMC
from smartbeam_cli.engine import Loop, simulate
from smartbeam_cli.errors import DesignError
from smartbeam_cli.excitation import Schedule, Segment
from smartbeam_cli.fusion import MinimumVarianceFusion
from smartbeam_cli.metrics import DEFINITIONS, compute_metrics
from smartbeam_cli.observers import HOSMObserver, LuenbergerObserver
from smartbeam_cli.sensors import Sensor, SensorArray


def paper_loop(plant, observer="hosm", controller="dsmc", feedforward="none", var=(0.01, 0.05)):
    sensors = SensorArray([Sensor("sensor_I", plant.C[0], var[0]),
                           Sensor("sensor_II", plant.C[0], var[1])])
    obs = (HOSMObserver(plant, plant.C[0], 0.05, 14, 4, 0.5) if observer == "hosm"
           else LuenbergerObserver(plant, plant.C[0], [0.3, 0.8, -0.3, -0.8]))
    ctrl = (ReachingLawDSMC(plant, [-0.045, -0.255, -0.05, 1.0], 0.01, 0.001, feedforward)
            if controller == "dsmc" else OpenLoop())
    return Loop(plant, sensors, MinimumVarianceFusion(sensors), obs, ctrl)


def test_schedule_samples_and_frequencies():
    sched = Schedule([Segment("sine", 5.0, 0.4, 5.5), Segment("sine", 5.0, 0.4, 30.4)])
    d = sched.signal(0.01)
    assert d.shape == (1000,)
    # Dominant frequency of each half by FFT (bin width 0.2 Hz).
    for half, f in ((d[:500], 5.5), (d[500:], 30.4)):
        spectrum = np.abs(np.fft.rfft(half))
        freqs = np.fft.rfftfreq(500, 0.01)
        assert freqs[np.argmax(spectrum)] == pytest.approx(f, abs=0.2)
    assert np.max(np.abs(d)) <= 0.4
    assert sched.rate_bound() == pytest.approx(2 * np.pi * 30.4 * 0.4)


def test_constant_and_zero_segments():
    d = Schedule([Segment("constant", 0.05, 2.0), Segment("zero", 0.03)]).signal(0.01)
    np.testing.assert_array_equal(d, [2, 2, 2, 2, 2, 0, 0, 0])


@pytest.mark.parametrize("segments,match", [
    ([], "empty"),
    ([Segment("sine", 0.001, 1.0, 5.0)], "shorter than one sample"),
    ([Segment("sine", 1.0, 1.0, 50.0)], "Nyquist"),
], ids=["empty", "too-short", "nyquist"])
def test_bad_schedules_are_refused(segments, match):
    with pytest.raises(DesignError, match=match):
        Schedule(segments).signal(0.01)


def test_open_loop_output_matches_dlsim(plant):
    d = Schedule([Segment("sine", 5.0, 0.4, 5.5), Segment("sine", 5.0, 0.4, 30.4)]).signal(0.01)
    r = simulate(paper_loop(plant, controller="none"), d, np.random.default_rng(1))
    _, y_ref, _ = scipy.signal.dlsim((plant.Phi, plant.E_d, plant.C, np.zeros((1, 1)), 0.01), d)
    np.testing.assert_allclose(r.y, y_ref[:, 0], rtol=1e-9, atol=1e-14)
    assert np.all(r.u == 0)


def test_same_seed_same_numbers_other_seed_other_numbers(plant):
    d = np.sin(np.arange(300) * 0.3)
    a = simulate(paper_loop(plant), d, np.random.default_rng(7))
    b = simulate(paper_loop(plant), d, np.random.default_rng(7))
    c = simulate(paper_loop(plant), d, np.random.default_rng(8))
    pd_a, pd_b = a.to_pandas(), b.to_pandas()
    assert pd_a.equals(pd_b)
    assert not np.allclose(a.y, c.y)


def test_timeseries_columns(plant):
    r = simulate(paper_loop(plant), np.zeros(20), np.random.default_rng(0))
    cols = list(r.to_pandas().columns)
    for c in ["t", "d", "y", "u", "s", "yhat", "dhat", "x1", "x4", "xhat1", "xhat4",
              "z_sensor_I", "z_sensor_II", "z_fused"]:
        assert c in cols


def test_measured_noise_has_the_stated_statistics(plant):
    r = simulate(paper_loop(plant, controller="none", var=(0.01, 0.05)), np.zeros(20000),
                 np.random.default_rng(0))
    noise = r.z - r.y[:, None]
    np.testing.assert_allclose(np.var(noise, axis=0), [0.01, 0.05], rtol=0.05)
    assert abs(np.corrcoef(noise.T)[0, 1]) < 0.03
    assert np.var(r.y_meas - r.y) == pytest.approx(1 / (100 + 20), rel=0.05)


@pytest.mark.parametrize("feedforward", ["none", "estimated", "measured"])
def test_feedforward_modes_run_and_differ(plant, feedforward):
    d = Schedule([Segment("sine", 2.0, 0.4, 5.5)]).signal(0.01)
    base = simulate(paper_loop(plant, var=(1e-8, 5e-8)), d, np.random.default_rng(0))
    r = simulate(paper_loop(plant, feedforward=feedforward, var=(1e-8, 5e-8)), d,
                 np.random.default_rng(0))
    if feedforward == "none":
        np.testing.assert_array_equal(r.u, base.u)
    else:
        assert not np.allclose(r.u, base.u)


def test_metrics_definitions_by_hand():
    class R:  # a two-sample result with round numbers
        t = np.array([0.0, 0.01])
        y = np.array([0.1, -0.2])
        y_hat = np.array([0.1, 0.0])
        x = np.array([[0.1, 0.0], [-0.2, 0.0]])
        x_hat = np.array([[0.1, 0.0], [0.0, 0.0]])
        u = np.array([3.0, -4.0])
        d = np.array([1.0, 1.0])
        d_hat = np.array([1.0, 0.0])
        innovation = np.array([0.5, -0.5])
        y_open_loop = np.array([0.3, 0.4])  # sum of squares 0.25, peak 0.4
        segment_ends = (1, 2)
        open_loop = False
        open_loop_stable = True
        saturation_fraction = 0.0
        rejected_fraction = None
    m = compute_metrics(R)
    assert set(m) == set(DEFINITIONS) | {"segment_0_attenuation_db", "segment_1_attenuation_db"}
    assert m["open_loop_output_ise"] == pytest.approx(0.25)
    assert m["open_loop_max_abs_output"] == pytest.approx(0.4)
    assert m["open_loop_output_iae"] == pytest.approx(0.7)
    assert m["attenuation_db"] == pytest.approx(10 * np.log10(0.25 / 0.05))  # 6.99 dB
    assert m["peak_attenuation_db"] == pytest.approx(20 * np.log10(0.4 / 0.2))  # 6.02 dB
    assert m["segment_0_attenuation_db"] == pytest.approx(10 * np.log10(0.09 / 0.01))
    assert m["segment_1_attenuation_db"] == pytest.approx(10 * np.log10(0.16 / 0.04))
    R.open_loop = True  # an open loop is its own baseline: 0 dB exactly
    m = compute_metrics(R)
    assert m["attenuation_db"] == m["peak_attenuation_db"] == m["segment_1_attenuation_db"] == 0
    assert m["open_loop_output_ise"] == m["output_ise"]
    assert m["observer_ise"] == pytest.approx(0.04)
    assert m["observer_iae"] == pytest.approx(0.2)
    assert m["output_ise"] == pytest.approx(0.05)
    assert m["output_iae"] == pytest.approx(0.3)
    assert m["max_abs_output"] == pytest.approx(0.2)
    assert m["max_abs_control"] == 4.0
    assert m["innovation_ise"] == pytest.approx(0.5)
    assert m["state_error_rms"] == pytest.approx(np.sqrt(0.02))
    assert m["disturbance_estimate_rms_error"] == pytest.approx(np.sqrt(0.5))
    assert m["n_samples"] == 2


def test_overlong_schedule_is_refused_before_allocating():
    # Found by the fuzzer: a 3.6e7 s segment ran out of memory instead of being refused.
    with pytest.raises(DesignError, match="more than the limit"):
        Schedule([Segment("sine", 36449112.0, 0.4, 30.4)]).signal(0.01)
