"""Exact values: every excitation kind and every metric against closed forms written here.

What this file is for: the numbers the whole chain starts from (the drive d(k)) and ends
with (the metrics) are checked at chosen samples against closed-form expressions (amplitude,
phase, frequency, segment boundaries) and on a crafted result in which each definition of
README "Metrics" matters (signs, absolute values, the alignment of d_hat(k) with d(k) and
not d(k-1), per-segment sums, 0/0 and x/0). Reference values are typed in from hand
arithmetic (shown in comments) or computed from the closed form; none is smartbeam's output.

Tolerances: 1e-12 absolute on drive samples of order 1 V (a closed form evaluated in
another order differs by a few ulps); metrics of round numbers 1e-12 relative.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from smartbeam_cli.engine import SimulationResult
from smartbeam_cli.excitation import Chirp, FileSignal, RandomNoise, Schedule, Segment
from smartbeam_cli.experiment import DRIVE_STREAM, build
from smartbeam_cli.metrics import DEFINITIONS, compute_metrics, metric_names
from smartbeam_cli.scenario import load_scenario

TAU = 0.01
ATOL = 1e-12


# --- excitation ---------------------------------------------------------------------------

def test_sine_amplitude_phase_and_frequency_at_chosen_samples():
    # 25 Hz at 100 Hz sampling: a quarter period per sample, so d = A, 0, -A, 0, ...
    d = Segment("sine", 0.08, 0.4, 25.0).signal(TAU)
    np.testing.assert_allclose(d, [0, 0.4, 0, -0.4, 0, 0.4, 0, -0.4], rtol=0, atol=ATOL)
    # The paper's 5.5 Hz: d(k) = A sin(2 pi f k tau), at k = 0, 7, 113, 499.
    d = Segment("sine", 5.0, 0.4, 5.5).signal(TAU)
    assert len(d) == 500
    for k in (0, 7, 113, 499):
        assert d[k] == pytest.approx(0.4 * math.sin(2 * math.pi * 5.5 * k * TAU), abs=ATOL)
    assert d[7] == pytest.approx(0.4 * math.sin(0.23 * math.pi), abs=ATOL)  # 0.77 pi: 0.2645 V


def test_constant_step_zero_and_impulse():
    assert list(Segment("constant", 0.03, -1.5).signal(TAU)) == [-1.5, -1.5, -1.5]
    assert list(Segment("step", 0.02, 2.0).signal(TAU)) == [2.0, 2.0]
    assert list(Segment("zero", 0.02, 9.0).signal(TAU)) == [0.0, 0.0]
    assert list(Segment("impulse", 123.0, 0.7).signal(TAU)) == [0.7]  # one sample


def test_segments_restart_their_time_at_their_boundaries():
    sched = Schedule([Segment("sine", 0.05, 0.4, 5.5), Segment("impulse", 0.0, 3.0),
                      Segment("zero", 0.02), Segment("sine", 0.04, 0.2, 25.0),
                      Segment("step", 0.01, -1.0)])
    d = sched.signal(TAU)
    assert sched.ends(TAU) == (5, 6, 8, 12, 13)
    want = [0.4 * math.sin(2 * math.pi * 5.5 * k * TAU) for k in range(5)]
    want += [3.0, 0.0, 0.0, 0.0, 0.2, 0.0, -0.2, -1.0]  # the second sine starts at phase 0
    np.testing.assert_allclose(d, want, rtol=0, atol=ATOL)


def test_durations_round_to_whole_samples():
    # 0.125 s is 12.5 samples: Python's round, ties to even -> 12; 0.135 s -> 13.5 -> 14.
    assert Segment("zero", 0.125).samples(TAU) == 12
    assert Segment("zero", 0.135).samples(TAU) == 14
    assert Schedule([Segment("zero", 0.125), Segment("zero", 0.135)]).ends(TAU) == (12, 26)


@pytest.mark.parametrize("method", ["linear", "logarithmic"])
def test_chirp_in_closed_form(method):
    T, f0, f1, A = 2.0, 2.0, 20.0, 0.3
    d = Chirp(T, f0, f1, A, method).signal(TAU)
    t = np.arange(200) * TAU
    if method == "linear":  # phase 2 pi (f0 t + (f1 - f0) t^2 / (2 T))
        phase = 2 * np.pi * (f0 * t + (f1 - f0) * t**2 / (2 * T))
        f_inst = f0 + (f1 - f0) * t / T
    else:  # phase 2 pi f0 T / ln(f1/f0) ((f1/f0)^(t/T) - 1)
        phase = 2 * np.pi * f0 * T / math.log(f1 / f0) * ((f1 / f0) ** (t / T) - 1)
        f_inst = f0 * (f1 / f0) ** (t / T)
    np.testing.assert_allclose(d, A * np.sin(phase), rtol=0, atol=1e-9)
    assert abs(d[0]) <= 1e-15  # starts at phase 0 like the sines (cos(-90 deg))
    np.testing.assert_allclose(Chirp(T, f0, f1, A, method).instantaneous_frequency(t), f_inst,
                               rtol=1e-12)
    assert f_inst[0] == f0 and f_inst[-1] == pytest.approx(f0 + (f1 - f0) * 1.99 / 2
                                                           if method == "linear"
                                                           else f0 * 10 ** (1.99 / 2))


def test_random_is_band_limited_with_the_exact_rms_and_its_own_seed():
    seg = RandomNoise(4.0, 0.25, (2.0, 10.0), seed=11)
    d = seg.signal(TAU)
    assert len(d) == 400
    assert math.sqrt(np.mean(d**2)) == pytest.approx(0.25, rel=1e-12)
    spectrum = np.abs(np.fft.rfft(d))
    f = np.fft.rfftfreq(400, TAU)
    outside = (f < 2.0) | (f > 10.0)
    assert np.max(spectrum[outside]) <= 1e-12 * np.max(spectrum)
    assert np.min(spectrum[(f >= 2.5) & (f <= 9.5)]) > 0  # the band itself is filled
    # The definition: white N(0,1) from default_rng(seed), rfft, band kept, irfft, scaled.
    white = np.random.default_rng(11).standard_normal(400)
    spec = np.fft.rfft(white)
    spec[outside] = 0
    x = np.fft.irfft(spec, 400)
    np.testing.assert_allclose(d, x * 0.25 / math.sqrt(np.mean(x**2)), rtol=0, atol=ATOL)
    assert not np.allclose(RandomNoise(4.0, 0.25, (2.0, 10.0), seed=12).signal(TAU), d)


def test_random_segment_seed_comes_from_the_scenario_seed_and_its_index():
    exp = build(load_scenario("scenarios/paper/hosm_fused.yaml", [
        "seed=5", "excitation=[{kind: zero, duration: 0.1}, "
                  "{kind: random, rms: 0.1, band: [1, 20], duration: 2}]"]))
    seg = exp.schedule.segments[1]
    assert seg.seed == (5, DRIVE_STREAM, 1)
    white = np.random.default_rng((5, DRIVE_STREAM, 1)).standard_normal(200)
    spec = np.fft.rfft(white)
    f = np.fft.rfftfreq(200, TAU)
    spec[(f < 1) | (f > 20)] = 0
    x = np.fft.irfft(spec, 200)
    np.testing.assert_allclose(exp.disturbance[10:], x * 0.1 / math.sqrt(np.mean(x**2)),
                               rtol=0, atol=ATOL)
    np.testing.assert_array_equal(exp.disturbance[:10], 0.0)


def test_file_drive_is_linearly_interpolated_on_the_sample_grid(tmp_path):
    path = tmp_path / "drive.csv"
    # Samples every 0.025 s from t = 1.0 s: 0, 1, -1, 2, 0 V.
    path.write_text("time,volts\n1.0,0\n1.025,1\n1.05,-1\n1.075,2\n1.1,0\n")
    seg = FileSignal(path, "volts", "time")
    d = seg.signal(TAU)
    # Span 0.1 s -> 11 samples at t = 1.0 + k 0.01; hand interpolation between the knots.
    want = [0, 0.4, 0.8, 0.6, -0.2, -1.0, 0.2, 1.4, 1.6, 0.8, 0.0]
    np.testing.assert_allclose(d, want, rtol=0, atol=ATOL)
    assert FileSignal(path, "volts", "time", duration=0.05).samples(TAU) == 5
    assert seg.rate_bound() == pytest.approx(3 / 0.025)  # steepest: -1 -> 2 V in 0.025 s


# --- metrics ------------------------------------------------------------------------------

def crafted(**changes):
    """Four samples, two segments of two, round numbers (README "Metrics")."""
    values = {
        "t": np.arange(4) * TAU,
        "d": np.array([0.0, 1.0, 2.0, 3.0]),
        "x": np.array([[1.0, 0.0], [-2.0, 0.0], [3.0, 0.0], [-1.0, 0.0]]),
        "x_hat": np.array([[2.0, 0.0], [-2.0, 2.0], [3.0, 0.0], [1.0, -1.0]]),
        "y": np.array([1.0, -2.0, 3.0, -1.0]),
        "y_hat": np.array([1.5, -2.0, 2.0, -1.0]),
        "y_meas": np.zeros(4), "z": np.zeros((4, 2)),
        "u": np.array([0.5, -4.0, 1.0, 2.0]),
        "s": np.zeros(4),
        "d_hat": np.array([0.5, 1.0, 2.0, 2.0]),
        "innovation": np.array([0.5, np.nan, -2.0, 1.0]),
        "y_open_loop": np.array([2.0, -4.0, 3.0, 2.0]),
        "saturation_fraction": 0.25,
        "rejected_fraction": np.array([0.5, 0.0]),
        "segment_ends": (2, 4), "sensor_names": ["a", "b"],
    }
    values.update(changes)
    return SimulationResult(**values)


def test_every_metric_of_a_crafted_result_by_hand():
    m = compute_metrics(crafted())
    assert list(m) == list(metric_names(2, ("a", "b")))
    assert set(DEFINITIONS) <= set(m)
    want = {
        "observer_ise": 1.25,  # e = yhat - y = [0.5, 0, -1, 0]
        "observer_iae": 1.5,
        "innovation_ise": 5.25,  # 0.25 + 4 + 1, the sample without a measurement skipped
        "innovation_iae": 3.5,
        "state_error_rms": math.sqrt(2.5),  # |xhat - x|^2 = 1, 4, 0, 5: mean 2.5
        "output_ise": 15.0,  # 1 + 4 + 9 + 1
        "output_iae": 7.0,
        "max_abs_output": 3.0,
        "max_abs_control": 4.0,  # |-4|: the largest magnitude is negative
        # dhat(k) - d(k) = [0.5, 0, 0, -1]; against d(k-1) it would be [., 1, 1, 0]
        "disturbance_estimate_rms_error": math.sqrt(1.25 / 4),
        "n_samples": 4.0,
        "saturation_fraction": 0.25,
        "open_loop_output_ise": 33.0,  # 4 + 16 + 9 + 4
        "open_loop_output_iae": 11.0,
        "open_loop_max_abs_output": 4.0,
        "attenuation_db": 10 * math.log10(33 / 15),
        "peak_attenuation_db": 20 * math.log10(4 / 3),
        "segment_0_attenuation_db": 10 * math.log10(20 / 5),  # (4 + 16) / (1 + 4)
        "segment_1_attenuation_db": 10 * math.log10(13 / 10),  # (9 + 4) / (9 + 1)
        "rejected_fraction_a": 0.5,
        "rejected_fraction_b": 0.0,
    }
    assert set(m) == set(want)
    for name, value in want.items():
        assert m[name] == pytest.approx(value, rel=1e-12, abs=0), name


def test_dhat_is_compared_with_d_of_the_same_sample():
    # dhat(k) = d(k) exactly: no error; the same numbers one sample late are wrong.
    d = np.array([0.0, 1.0, 2.0, 3.0])
    assert compute_metrics(crafted(d_hat=d.copy()))["disturbance_estimate_rms_error"] == 0.0
    late = compute_metrics(crafted(d_hat=np.array([0.0, 0.0, 1.0, 2.0])))
    assert late["disturbance_estimate_rms_error"] == pytest.approx(math.sqrt(3 / 4))
    assert math.isnan(compute_metrics(crafted(d_hat=np.full(4, np.nan)))[
        "disturbance_estimate_rms_error"])


def test_open_loop_run_is_its_own_baseline_and_zero_over_zero_is_zero_db():
    m = compute_metrics(crafted(open_loop=True))
    assert m["attenuation_db"] == m["peak_attenuation_db"] == 0.0
    assert m["segment_0_attenuation_db"] == m["segment_1_attenuation_db"] == 0.0
    assert m["open_loop_output_ise"] == 15.0 and m["open_loop_max_abs_output"] == 3.0
    # A closed loop whose first segment is silent in both: 0/0 -> 0 dB; a closed loop
    # with no output at all against a moving open loop: x/0 -> +inf.
    quiet = compute_metrics(crafted(y=np.array([0.0, 0.0, 3.0, -1.0]),
                                    y_open_loop=np.array([0.0, 0.0, 3.0, 2.0])))
    assert quiet["segment_0_attenuation_db"] == 0.0
    assert quiet["segment_1_attenuation_db"] == pytest.approx(10 * math.log10(13 / 10))
    still = compute_metrics(crafted(y=np.zeros(4)))
    assert still["attenuation_db"] == math.inf and still["peak_attenuation_db"] == math.inf


def test_an_unstable_open_loop_has_no_attenuation():
    m = compute_metrics(crafted(open_loop_stable=False))
    assert math.isnan(m["attenuation_db"]) and math.isnan(m["open_loop_output_ise"])
    assert m["output_ise"] == 15.0
