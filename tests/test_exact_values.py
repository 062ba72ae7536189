"""Exact values: every excitation kind and every metric against closed forms written here.

What this file is for: the numbers the whole chain starts from (the drive d(k)) and ends
with (the metrics) are checked at chosen samples against closed-form expressions (amplitude,
phase, frequency, segment boundaries) and on a crafted result in which each definition of
README "Metrics" matters (signs, absolute values, the alignment of d_hat(k) with d(k) and
not d(k-1), per-segment sums, 0/0 and x/0). Reference values are typed in from hand
arithmetic (shown in comments) or computed from the closed form; none is smartbeam's output.

The last section checks, the same way, every block's design report (gains, eigenvalues,
pass/fail checks with their values, Eq. 11's bound solved by hand) and the excitation's soft
and hard checks at their boundaries, each check made to fail once: lines that mutation
testing (docs/testing.md) found unchecked by any fast test.

Tolerances: 1e-12 absolute on drive samples of order 1 V (a closed form evaluated in
another order differs by a few ulps); metrics of round numbers 1e-12 relative.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from smartbeam_cli.controllers import LQR, ReachingLawDSMC, StateFeedback
from smartbeam_cli.engine import SimulationResult
from smartbeam_cli.excitation import Chirp, FileSignal, RandomNoise, Schedule, Segment
from smartbeam_cli.experiment import DRIVE_STREAM, build
from smartbeam_cli.metrics import DEFINITIONS, compute_metrics, definition, metric_names
from smartbeam_cli.observers import HOSMObserver, KalmanObserver, LuenbergerObserver
from smartbeam_cli.observers.hosm import supertwisting_rate_bound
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


# --- design reports and checks ---------------------------------------------------------

C_PAPER = np.array([-0.045, -0.255, -0.05, 1.0])


def checks(report):
    return {c["name"]: c for c in report["checks"]}


def test_dsmc_report(plant):
    ctrl = ReachingLawDSMC(plant, C_PAPER, 0.01, 0.001, "measured")
    rep = ctrl.design_report()
    cG = C_PAPER @ plant.Gamma[:, 0]
    F = -(C_PAPER @ plant.Phi - C_PAPER + 0.01 * C_PAPER) / cG
    eig = np.linalg.eigvals(plant.Phi + np.outer(plant.Gamma[:, 0], F))
    ch = checks(rep)
    assert ch["1 - q_tau > 0"] == {"name": "1 - q_tau > 0", "passed": True, "value": 0.99}
    assert ch["c^T Gamma_tau != 0"]["passed"] is True
    assert ch["c^T Gamma_tau != 0"]["value"] == pytest.approx(cG, rel=1e-12)
    cl = ch["closed-loop eigenvalues inside unit circle"]
    assert cl["passed"] is True and cl["value"] == pytest.approx(np.max(np.abs(eig)), rel=1e-12)
    assert cl["value"] == pytest.approx(0.998598, abs=1e-6)  # docs/paper-notes.md
    np.testing.assert_allclose(rep["F"], F, rtol=1e-12)
    assert rep["gamma"] == pytest.approx(-0.001 / cG, rel=1e-12)
    assert rep["feedforward"] == "measured"
    assert rep["feedforward_gain"] == pytest.approx(-(C_PAPER @ plant.E_d[:, 0]) / cG, rel=1e-12)
    assert rep["c_Gamma_tau"] == pytest.approx(cG, rel=1e-12)


def test_state_feedback_and_lqr_reports(plant):
    K = np.array([0.5, 0.1, 0.0, 0.2])
    rep = StateFeedback(plant, K).design_report()
    eig = np.linalg.eigvals(plant.Phi - np.outer(plant.Gamma[:, 0], K))
    (check,) = rep["checks"]
    assert check["passed"] is True
    assert check["value"] == pytest.approx(np.max(np.abs(eig)), rel=1e-12)
    assert rep["K"] == K.tolist() and rep["feedforward_gain"] == 0.0
    lqr = LQR(plant, 1.0, 0.0, 1e-3, "estimated").design_report()
    assert [c["passed"] for c in lqr["checks"]] == [True, True]
    assert lqr["checks"][1]["value"] < 1 and lqr["r"] == 1e-3 and lqr["q_state"] == 0.0


def test_hosm_report_and_eq11(plant):
    obs = HOSMObserver(plant, plant.C[0], 0.05, 14, 4, 0.5)
    # Eq. 11 with unit input gain: lam^2 = 4 Phi (W + Phi) / (W - Phi), i.e. the positive
    # root of 4 Phi^2 + (4 W + lam^2) Phi - lam^2 W = 0: b = 212, (-212 + sqrt(57488)) / 8.
    bound = (-212 + math.sqrt(212**2 + 16 * 196 * 4)) / 8
    assert supertwisting_rate_bound(14, 4) == pytest.approx(bound, rel=1e-12)
    assert 14**2 == pytest.approx(4 * bound * (4 + bound) / (4 - bound), rel=1e-12)
    CE = plant.C[0] @ plant.E_d[:, 0]
    rep = obs.design_report(disturbance_rate_bound=76.0, bound_source="test")
    ch = checks(rep)
    assert ch["rank(C E_tau) = q = 1"]["passed"] is True
    assert ch["rank(C E_tau) = q = 1"]["value"] == pytest.approx(CE, rel=1e-12)
    zeros = ch["invariant zeros of (Phi_tau, E_tau, C) inside unit circle"]
    assert zeros["passed"] is True and 0 < zeros["value"] < 1
    assert ch["|A22s| < 1"] == {"name": "|A22s| < 1", "passed": True, "value": 0.05}
    eq11 = rep["checks"][-1]
    rate = abs(CE) / 0.01 * 76.0
    assert eq11["passed"] is True and eq11["value"] == pytest.approx(rate, rel=1e-12)
    assert " satisfy Eq. 11 " in eq11["message"] and "not" not in eq11["message"]
    assert f"perturbation rate {rate:.4g} <= {bound:.4g}" in eq11["message"]
    assert rep["eq11_perturbation_rate"] == pytest.approx(rate, rel=1e-12)
    assert rep["eq11_disturbance_rate_bound"] == 76.0 and rep["eq11_bound_source"] == "test"
    assert rep["eq11_rate_bound_max"] == pytest.approx(bound, rel=1e-12)
    # A drive rate whose perturbation rate exceeds the bound fails the (soft) check.
    big = bound * 0.01 / abs(CE) * 1.01
    fail = obs.design_report(disturbance_rate_bound=big)["checks"][-1]
    assert fail["passed"] is False and fail["soft"] is True and fail["key"] == "observer"
    assert "eq11_perturbation_rate" not in obs.design_report()
    assert len(obs.design_report()["checks"]) == 3


def test_linear_observer_reports(plant):
    rep = LuenbergerObserver(plant, plant.C[0], [0.3, 0.8, -0.3, -0.8]).design_report()
    np.testing.assert_allclose(np.sort([z["re"] if isinstance(z, dict) else z
                                        for z in rep["error_eigenvalues"]]),
                               [-0.8, -0.3, 0.3, 0.8], atol=1e-9)
    (check,) = rep["checks"]
    assert check["passed"] is True and check["value"] == pytest.approx(0.8, abs=1e-9)
    E = plant.E_d[:, 0]
    kf = KalmanObserver(plant, plant.C[0][None, :], [1e-4], False, "current",
                        1e-2 * np.outer(E, E) + 1e-8 * np.eye(4))
    rep = kf.design_report()
    L = np.asarray(rep["gain_prediction"])
    eig = np.linalg.eigvals(plant.Phi - L @ plant.C)
    assert rep["checks"][-1]["passed"] is True
    assert rep["checks"][-1]["value"] == pytest.approx(np.max(np.abs(eig)), rel=1e-9)
    np.testing.assert_allclose(L, plant.Phi @ np.asarray(rep["gain_current"]), rtol=1e-12)


def test_excitation_soft_checks():
    sched = Schedule([Segment("sine", 1.005, 0.4, 41.0), Segment("sine", 1.0, 0.4, 30.4),
                      Segment("impulse", 0.0, 1.0),
                      Chirp(2.0, 1.0, 45.0, 0.1), RandomNoise(2.0, 0.1, (1.0, 42.0), 3)])
    ch = sched.checks(0.01)
    by = {(c["key"]): c for c in ch}
    # 1.005 s is 100.5 samples: rounded (to 100, ties to even), a warning with that value.
    dur = by["excitation.0.duration"]
    assert dur["passed"] is False and dur["value"] == pytest.approx(100.5)
    assert "rounded to 100 samples (1 s)" in dur["message"]
    assert by["excitation.1.duration"]["passed"] is True
    assert by["excitation.1.duration"]["value"] == pytest.approx(100.0)
    # A passing check states the fact, no failure's words ("rounded", "poorly resolved").
    assert by["excitation.1.duration"]["message"] == "1 s is 100 samples at tau = 0.01 s"
    assert by["excitation.1.frequency"]["message"] == ("30.4 Hz is 61% of the Nyquist frequency "
                                                       "50 Hz (3.29 samples a period)")
    # 41 Hz is 0.82 of the 50 Hz Nyquist frequency (> 0.8): a warning; 30.4 Hz, 0.608, none.
    ny = by["excitation.0.frequency"]
    assert ny["passed"] is False and ny["value"] == pytest.approx(0.82) and ny["soft"] is True
    assert "Nyquist frequency 50 Hz" in ny["message"] and "2.44 samples a period" in ny["message"]
    assert by["excitation.1.frequency"]["passed"] is True
    assert by["excitation.1.frequency"]["value"] == pytest.approx(0.608)
    assert "excitation.2.duration" not in by  # an impulse has no duration to round
    assert by["excitation.3.f1"]["value"] == pytest.approx(0.9) and not by["excitation.3.f1"][
        "passed"]
    assert by["excitation.3.f0"]["passed"] is True
    assert by["excitation.4.band"]["value"] == pytest.approx(0.84)
    assert len(ch) == 2 + 2 + 3 + 2
    assert Chirp(2.0, 3.0, 20.0, 0.5).rate_bound() == pytest.approx(2 * math.pi * 20 * 0.5)
    assert Chirp(2.0, 2.0, 8.0, 0.5, "logarithmic").instantaneous_frequency(1.0) == \
        pytest.approx(2.0 * 2.0)  # f0 (f1 / f0)^(t / T) = 2 * 4^(1/2)


def test_file_drive_checks(tmp_path):
    path = tmp_path / "d.csv"
    # Sampled every 2.5 ms (faster than the loop): a 150 Hz tone folds down, 100 %.
    t = np.arange(400) * 0.0025
    path.write_text("t,v\n" + "".join(f"{a},{math.sin(2 * math.pi * 150 * a)}\n" for a in t))
    (check,) = FileSignal(path, "v", "t").checks(0.01, 0)
    assert check["passed"] is False and check["value"] == pytest.approx(1.0, abs=1e-6)
    slow = tmp_path / "s.csv"
    slow.write_text("t,v\n" + "".join(f"{a},{math.sin(2 * math.pi * 2 * a)}\n" for a in t))
    (check,) = FileSignal(slow, "v", "t").checks(0.01, 0)
    assert check["passed"] is True and check["value"] < 1e-6
    with_duration = FileSignal(slow, "v", "t", duration=0.5).checks(0.01, 0)
    assert [c["key"] for c in with_duration] == ["excitation.0.duration", "excitation.0.path"]
    from smartbeam_cli.errors import DesignError

    one = tmp_path / "one.csv"
    one.write_text("t,v\n0,1\n0.01,2\n")
    FileSignal(one, "v", "t").validate(0.01, 0)  # two samples: valid
    with pytest.raises(DesignError, match="shorter"):
        FileSignal(one, "v", "t", duration=0.05).validate(0.01, 0)


def test_metric_definitions_name_their_segment_and_sensor():
    assert definition("segment_3_attenuation_db")[1].endswith("excitation segment 3")
    assert "sensor_II" in definition("rejected_fraction_sensor_II")[1]
    assert definition("output_ise") == ("V^2", "sum_k y(k)^2, true controlled output")


def test_excitation_validation_boundaries():
    """Each hard check at its boundary: the last valid value passes, the next fails."""
    from smartbeam_cli.errors import DesignError

    def refused(seg, match):
        with pytest.raises(DesignError, match=match):
            seg.validate(0.01, 2)

    Chirp(0.01, 1.0, 2.0, 1.0).validate(0.01, 0)  # one sample is enough
    refused(Chirp(0.004, 1.0, 2.0, 1.0), "shorter than one sample")
    refused(Chirp(1.0, 50.0, 2.0, 1.0), "excitation.2.f0")
    refused(Chirp(1.0, 1.0, 50.0, 1.0), "excitation.2.f1")
    RandomNoise(1.0, 0.1, (0.0, 49.9), 1).validate(0.01, 0)  # f_lo = 0 is allowed
    # Two samples pass the length check (their bins, 0 and 50 Hz, then fail the band's).
    refused(RandomNoise(0.02, 0.1, (0.0, 49.9), 1), "holds no frequency")
    refused(RandomNoise(0.01, 0.1, (0.0, 10.0), 1), "shorter than two samples")
    refused(RandomNoise(1.0, 0.1, (10.0, 10.0), 1), "0 <= f_lo < f_hi")
    refused(RandomNoise(1.0, 0.1, (-1.0, 10.0), 1), "0 <= f_lo < f_hi")
    refused(RandomNoise(1.0, 0.1, (50.0, 60.0), 1), "starts at 50 Hz")
    refused(RandomNoise(1.0, 0.1, (10.0, 50.0), 1), "ends at 50 Hz")
    # A 1 s segment has bins every 1 Hz: [10, 10.5] holds 10 Hz (at its lower edge),
    # [9.5, 10] at its upper edge, [10.2, 10.8] none, [0, 0.5] only the mean (0 Hz).
    RandomNoise(1.0, 0.1, (10.0, 10.5), 1).validate(0.01, 0)
    RandomNoise(1.0, 0.1, (9.5, 10.0), 1).validate(0.01, 0)
    refused(RandomNoise(1.0, 0.1, (10.2, 10.8), 1), "holds no frequency")
    refused(RandomNoise(1.0, 0.1, (0.0, 0.5), 1), "holds no frequency")
    # An empty band draws nothing; an odd length keeps its length and RMS.
    np.testing.assert_array_equal(RandomNoise(1.0, 0.1, (10.2, 10.8), 1).signal(0.01), 0.0)
    odd = RandomNoise(4.01, 0.25, (2.0, 10.0), 11).signal(0.01)
    assert len(odd) == 401 and math.sqrt(np.mean(odd**2)) == pytest.approx(0.25, rel=1e-12)
    # The schedule's rate bound passes tau on: the sampled random drive's slope.
    sched = Schedule([RandomNoise(1.0, 0.1, (1.0, 20.0), 4)])
    d = sched.signal(0.01)
    assert sched.rate_bound(0.01) == pytest.approx(np.max(np.abs(np.diff(d))) / 0.01)


def test_adc_and_amplifier_warning_boundaries():
    from smartbeam_cli.actuator import max_abs_warning
    from smartbeam_cli.adc import adc_step, quantise

    assert adc_step(12, 1.0) == 2.0 / 4096
    # Mid-tread: 0.3 V on a 0.25 V grid -> 0.25; 0.4 -> 0.5 (rint); beyond +/- 1 V clipped.
    np.testing.assert_array_equal(quantise(np.array([0.3, 0.4, -0.13, 1.7, -3.0]), 0.25, 1.0),
                                  [0.25, 0.5, -0.25, 1.0, -1.0])
    np.testing.assert_array_equal(quantise(np.array([0.3, 7.0]), np.array([0.0, 0.0]), np.inf),
                                  [0.3, 7.0])  # no converter
    assert max_abs_warning(200.0) is None and max_abs_warning(float("nan")) is None
    assert "200.1 V exceeds 200 V" in max_abs_warning(200.1)


def test_file_drive_is_reread_when_it_changes_and_errors_name_the_segment(tmp_path):
    from smartbeam_cli.errors import DesignError

    path = tmp_path / "d.csv"
    path.write_text("t,v\n0,1\n0.01,2\n0.02,3\n")
    seg = FileSignal(path, "v", "t", index=3)
    np.testing.assert_array_equal(seg.signal(0.01), [1, 2, 3])
    path.write_text("t,v\n0,-1\n0.01,-2\n0.02,-3\n0.03,-4\n")  # a new version of the file
    np.testing.assert_array_equal(seg.signal(0.01), [-1, -2, -3, -4])
    path.write_text("t,v\n0,1\n0.01,x\n")
    with pytest.raises(DesignError, match="line 3: v = 'x' is not a finite number") as exc:
        seg.signal(0.01)
    assert exc.value.key == "excitation.3.column"
    missing = FileSignal(tmp_path / "none.csv", "v", "t", index=3)
    with pytest.raises(DesignError, match="no such file") as exc:
        missing.signal(0.01)
    assert exc.value.key == "excitation.3.path"


def test_fault_windows_and_observer_inputs_by_hand():
    from smartbeam_cli.errors import DesignError
    from smartbeam_cli.faults import Fault
    from smartbeam_cli.fusion import MinimumVarianceFusion, SingleSensor, VectorMeasurement
    from smartbeam_cli.sensors import Sensor, SensorArray

    # start 0: from sample 0; 0.03 s from 0.02 s: samples 2, 3, 4; clipped to 0..n-1.
    assert Fault("bias", 0.0, 0.03).samples(0.01, 10) == slice(0, 3)
    assert Fault("bias", 0.02, 0.03).samples(0.01, 10) == slice(2, 5)
    assert Fault("bias", 0.05, 1.0).samples(0.01, 10) == slice(5, 10)
    assert Fault("bias", -0.05, 0.05).samples(0.01, 10) == slice(0, 0)  # over before 0
    row = np.array([1.0, 0.0, 0.0, 0.0])
    two = SensorArray([Sensor("a", row, 0.01), Sensor("b", row, 0.05)])
    assert MinimumVarianceFusion(two).label == "fused"
    assert SingleSensor(two, "b").label == "b"
    vec = VectorMeasurement(two)
    assert vec.label == "vector" and vec.variance == pytest.approx(1 / 120, rel=1e-12)
    np.testing.assert_allclose(vec.weights, [5 / 6, 1 / 6], rtol=1e-12)
    # Rows that differ by 1e-9 relative are different quantities: refused, naming the key.
    other = SensorArray([Sensor("a", row, 0.01), Sensor("b", row * (1 + 1e-9), 0.05)])
    with pytest.raises(DesignError, match="same output row") as exc:
        MinimumVarianceFusion(other)
    assert exc.value.key == "fusion.enabled"
    quiet = two.without_noise()
    assert [s.variance for s in quiet.sensors] == [0.0, 0.0]
    np.testing.assert_array_equal(quiet.variances, 0.0)
    np.testing.assert_array_equal(two.variances, [0.01, 0.05])  # the original is kept


def test_fusion_over_the_sensors_in_use_renormalises_its_weights():
    from smartbeam_cli.fusion import MinimumVarianceFusion
    from smartbeam_cli.sensors import Sensor, SensorArray

    row = np.array([1.0, 0.0, 0.0, 0.0])
    three = SensorArray([Sensor("a", row, 0.01), Sensor("b", row, 0.05),
                         Sensor("c", row, 0.02)])
    fusion = MinimumVarianceFusion(three)  # weights 100, 20, 50 over 170
    z = np.array([0.7, -0.2, np.nan])
    assert fusion.combine_used(z, np.array([True, True, False])) == pytest.approx(0.55)
    assert fusion.combine_used(z, np.array([False, True, False])) == pytest.approx(-0.2)
    full = np.array([0.7, -0.2, 0.1])
    assert fusion.combine_used(full, np.ones(3, bool)) == pytest.approx((70 - 4 + 5) / 170)
    assert math.isnan(fusion.combine_used(z, np.zeros(3, bool)))
    # A reading with its noise and the faults' scale and offset (README "Hardware").
    x = np.array([0.3, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(three.measure(x, np.array([0.1, -0.1, 0.2])),
                               [0.4, 0.2, 0.5], rtol=1e-12)
    np.testing.assert_allclose(three.measure(x, np.array([0.1, -0.1, 0.2]), 3.0, 0.5),
                               [1.1, 0.5, 1.4], rtol=1e-12)


def test_overlapping_faults_add_up_by_hand():
    from smartbeam_cli.faults import Fault, fault_table

    table = fault_table([[Fault("bias", 0.0, 0.05, value=0.1),
                          Fault("bias", 0.02, 0.05, value=0.2),
                          Fault("drift", 0.03, 0.02, rate=1.0),
                          Fault("noise_burst", 0.0, 0.03, factor=4.0),
                          Fault("noise_burst", 0.01, 0.01, factor=9.0)],
                         [Fault("stuck", 0.01, 0.02), Fault("dropout", 0.04, 0.01)]],
                        0.01, 8)
    # offset: bias 0.1 on 0..4, 0.2 on 2..6, drift 1 V/s (t - 0.03) on 3..4.
    np.testing.assert_allclose(table.offset[:, 0], [0.1, 0.1, 0.3, 0.3, 0.31, 0.2, 0.2, 0.0],
                               rtol=0, atol=1e-15)
    # noise scale: sqrt(4) on 0..2, times sqrt(9) on 1.
    np.testing.assert_allclose(table.noise_scale[:, 0], [2, 6, 2, 1, 1, 1, 1, 1], rtol=1e-15)
    assert table.stuck.dtype == bool and table.present.dtype == bool
    assert table.stuck[:, 1].tolist() == [False, True, True, False, False, False, False, False]
    assert table.present[:, 1].tolist() == [True] * 4 + [False] + [True] * 3
    assert not table.stuck[:, 0].any() and table.present[:, 0].all()


def test_sensor_array_errors_name_their_keys():
    from smartbeam_cli.errors import DesignError
    from smartbeam_cli.sensors import Sensor, SensorArray

    row = np.array([1, 0, 0, 0])  # integers: the rows are kept as floats
    assert SensorArray([Sensor("a", row, 0.01)]).rows.dtype == np.float64
    with pytest.raises(DesignError, match="unique") as exc:
        SensorArray([Sensor("a", row, 0.01), Sensor("a", row, 0.02)])
    assert exc.value.key == "sensors"
    with pytest.raises(DesignError, match="variance must be > 0") as exc:
        SensorArray([Sensor("a", row, 0.01), Sensor("b", row, 0.0)])
    assert exc.value.key == "sensors.1.variance"


# --- the PBH tests (riccati.py) -----------------------------------------------------------

def _design_error(fn, *args, **kwargs):
    from smartbeam_cli.errors import DesignError

    with pytest.raises(DesignError) as err:
        fn(*args, **kwargs)
    return err.value


def _pbh_sigma(A, B, z):
    """The smallest singular value of [A - zI, B]: the PBH margin, by its definition."""
    return np.linalg.svd(np.hstack([A - z * np.eye(len(A)), B]), compute_uv=False)[-1]


def _delta_with_margin(A, scale, margin):
    """delta in [0, 1] at which B = scale [delta, 1] gives mode 1 of A the PBH margin
    ``margin`` (scipy's root finder on the singular value, which grows with delta)."""
    import scipy.optimize

    return scipy.optimize.brentq(
        lambda delta: _pbh_sigma(A, scale * np.array([[delta], [1.0]]), 1.0) - margin,
        0.0, 1.0, xtol=1e-300, rtol=4 * np.finfo(float).eps)


def test_uncontrollable_modes_by_the_pbh_definition():
    from smartbeam_cli.riccati import uncontrollable_modes

    # 2 is moved by B; 0.5 and -1 are not, and 0.5 lies inside the circle. Eigenvalues
    # come in the diagonal's order, so the inside one is met before -1.
    A = np.diag([2.0, 0.5, -1.0])
    bad = uncontrollable_modes(A, np.array([[1.0], [0.0], [0.0]]))
    assert bad.dtype == complex and bad.tolist() == [-1.0]
    # B as a row is the same input; outside=0 tests every mode.
    assert uncontrollable_modes(A, [[1.0, 0.0, 0.0]]).tolist() == [-1.0]
    assert uncontrollable_modes(A, [1.0, 0.0, 0.0], outside=0.0).tolist() == [0.5, -1.0]
    # No input at all: every mode outside the circle is uncontrollable.
    assert uncontrollable_modes(np.diag([2.0, 0.5]), np.zeros((2, 0))).tolist() == [2.0]
    # The circle's edge is 1 - 1e-12: 1 - 1e-13 is on it, 0.999 inside.
    edge = np.diag([1 - 1e-13, 0.999])
    assert uncontrollable_modes(edge, np.zeros((2, 1))).tolist() == [1 - 1e-13]


@pytest.mark.parametrize("a2,scale", [(0.2, 1.0), (-4.0, 4.0)])
def test_pbh_threshold_is_tol_times_the_larger_of_one_and_max_abs_a(a2, scale):
    """Mode 1 of diag(1, a2) with B = [delta, 1]: B is scaled by max(1, max|A|) / max|B|,
    and the mode counts as uncontrollable below tol x max(1, max|A|)."""
    from smartbeam_cli.riccati import uncontrollable_modes

    A = np.diag([1.0, a2])
    tol = 1e-11

    def verdict(target):  # with a PBH margin of target x tol x scale
        delta = _delta_with_margin(A, scale, target * tol * scale)
        return 1.0 in uncontrollable_modes(A, np.array([[delta], [1.0]]), tol=tol).real

    assert verdict(0.5) and not verdict(1.5)
    # The scaling: B of 1e-12 V is as controllable as B of 1 V.
    assert uncontrollable_modes(A, 1e-12 * np.array([[1.0], [1.0]])).size == 0


def test_unit_circle_modes_keeps_only_the_circle_and_its_own_tolerance():
    from smartbeam_cli.riccati import unit_circle_modes

    # -1 and 1.5 are both uncontrollable; only -1 is on the circle.
    A = np.diag([-1.0, 1.5, 0.3])
    B = np.array([[0.0], [0.0], [1.0]])
    assert unit_circle_modes(A, B).tolist() == [-1.0]
    # Its tolerance is 1e-13, not uncontrollable_modes' 1e-11: a margin of 1e-12 passes.
    A = np.diag([1.0, 0.2])
    B = np.array([[_delta_with_margin(A, 1.0, 1e-12)], [1.0]])
    assert unit_circle_modes(A, B).size == 0
    from smartbeam_cli.riccati import uncontrollable_modes

    assert uncontrollable_modes(A, B).tolist() == [1.0]


# --- the continuous plant's checks (plant.py) ---------------------------------------------

def test_continuous_plant_stores_floats_and_its_errors_name_their_keys():
    from smartbeam_cli.plant import ContinuousPlant, DiscretePlant

    p = ContinuousPlant([[0, 1], [-2, -3]], [0, 1], [1, 0], [1, 0])  # integers given
    assert all(M.dtype == np.float64 for M in (p.A, p.B, p.E, p.C))
    assert (p.B.shape, p.E.shape, p.C.shape) == ((2, 1), (2, 1), (1, 2))
    bad = {
        "plant.A": ([[0.0, 1.0, 2.0], [1.0, 0.0, 0.0]], [0, 1], [1, 0], [1, 0]),
        "plant.B": ([[0.0, 1.0], [-2.0, -3.0]], [0, 1, 2], [1, 0], [1, 0]),
        "plant.E": ([[0.0, 1.0], [-2.0, -3.0]], [0, 1], [1], [1, 0]),
        "plant.C": ([[0.0, 1.0], [-2.0, -3.0]], [0, 1], [1, 0], [1, math.inf]),
    }
    for key, args in bad.items():
        assert _design_error(ContinuousPlant, *args).key == key, key
    assert _design_error(p.discretize, 0.0).key == "plant.tau"
    # An unobservable output has no canonical form: the error names C.
    d = DiscretePlant(np.diag([0.5, 0.5]), np.ones((2, 1)), np.ones((2, 1)),
                      np.array([[1.0, 0.0]]), 0.01)
    assert _design_error(d.to_observable_canonical).key == "plant.C"


def test_discretize_caches_unless_told_not_to(tmp_path, monkeypatch):
    from smartbeam_cli.plant import ContinuousPlant

    monkeypatch.setenv("SMARTBEAM_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("SMARTBEAM_NO_CACHE", raising=False)
    p = ContinuousPlant([[0.0, 1.0], [-2.0, -3.1]], [0, 1], [1, 0], [1, 0])
    p.discretize(0.01, cache=False)
    assert not any(tmp_path.rglob("*.*"))  # a realisation's plant leaves nothing behind
    d = p.discretize(0.01)
    assert any(tmp_path.rglob("*.*"))
    # And the ZOH: Phi = expm(A tau), [Gamma E] = int_0^tau expm(A s) ds [B E].
    import scipy.linalg

    M = scipy.linalg.expm(np.block([[p.A, np.hstack([p.B, p.E])], [np.zeros((2, 4))]]) * 0.01)
    np.testing.assert_allclose(d.Phi, M[:2, :2], rtol=1e-12)
    np.testing.assert_allclose(np.hstack([d.Gamma, d.E_d]), M[:2, 2:], rtol=1e-12)


# --- the observers' own checks, at their boundaries ---------------------------------------

def test_kalman_checks_its_inputs_at_their_boundaries(plant):
    """Q's symmetry and definiteness at 1e-12 of its largest entry (1e-6 V^2 here, so a
    tolerance of 1 or of 1e-8 absolute would pass what must fail), the sinusoid's frequency
    (> 0, below Nyquist), a disturbance model's variance (> 0), each error naming its key."""
    E, C = plant.E_d[:, 0], plant.C
    Q = 1e-6 * (np.outer(E, E) / (E @ E) + np.eye(4))

    def kf(Qm=Q, **kw):
        return KalmanObserver(plant, C, [1e-4], False, "current", Qm, **kw)

    skew = np.zeros((4, 4))
    skew[0, 1] = 1e-17  # 1e-11 of max|Q|: asymmetric beyond 1e-12
    assert _design_error(kf, Q + skew).key == "observer.Q"
    kf(Q + skew / 20)  # 5e-13 of max|Q|: symmetric enough
    assert _design_error(kf, Q - 1.01e-6 * np.eye(4)).key == "observer.Q"  # min eig -1e-8
    v = np.linalg.eigh(Q)[1][:, 0]
    assert _design_error(kf, Q - (1e-6 + 1e-17) * np.outer(v, v)).key == "observer.Q"
    sine = {"disturbance": "sinusoid", "disturbance_variance": 1e-6}
    for f in (None, 0.0, 50.0):
        err = _design_error(kf, frequency=f, **sine)
        assert err.key == "observer.frequency", f
    assert "Nyquist frequency 50 Hz" in str(_design_error(kf, frequency=50.0, **sine))
    assert kf(frequency=0.5, **sine).design_report()["disturbance_frequency_hz"] == 0.5
    assert _design_error(kf, disturbance="random_walk").key == "observer.disturbance_variance"
    assert _design_error(kf, disturbance="random_walk",
                         disturbance_variance=0.0).key == "observer.disturbance_variance"


def test_kalman_report_and_detectability_errors(plant):
    from smartbeam_cli.plant import DiscretePlant

    E = plant.E_d[:, 0]
    Q = 1e-6 * np.outer(E, E) + 1e-8 * np.eye(4)
    rows = np.vstack([plant.C, plant.C])
    rep = KalmanObserver(plant, rows, [1e-4, 2e-4], True, "current", Q).design_report()
    assert rep["measurement"] == "vector (every sensor)" and rep["disturbance"] == "none"
    assert "disturbance_frequency_hz" not in rep
    assert rep["checks"][:2] == [
        {"name": "(A_w, H) detectable (value: undetectable modes)", "passed": True,
         "value": 0},
        {"name": "every mode on the unit circle gets process noise (value: modes without)",
         "passed": True, "value": 0}]
    one = KalmanObserver(plant, plant.C, [1e-4], False, "prediction", Q).design_report()
    assert one["measurement"] == "the observer input" and one["form"] == "prediction"
    # A random walk the measurement cannot see (row 0): the augmented model's z = 1.
    err = _design_error(KalmanObserver, plant, np.zeros((1, 4)), [1e-4], False, "current", Q,
                        "random_walk", 1e-4)
    assert err.key == "observer" and "the augmented model is not detectable" in str(err)
    # An unstable mode at 1.23456789 the row does not see: its value to 6 decimals.
    p = DiscretePlant(np.diag([1.23456789, 0.5]), np.ones((2, 1)), np.ones((2, 1)),
                      np.array([[0.0, 1.0]]), 0.01)
    err = _design_error(KalmanObserver, p, p.C, [1e-4], False, "current", np.eye(2))
    assert err.key == "observer" and str(err).count("the model is not detectable") == 1
    assert "1.234568" in str(err) and "1.2345679" not in str(err)


def test_luenberger_checks_and_complex_poles(plant, tmp_path, monkeypatch):
    row = plant.C[0]
    assert _design_error(LuenbergerObserver, plant, row, [0.3, 0.5, 0.2]).key == "observer.poles"
    err = _design_error(LuenbergerObserver, plant, row, [1.0, 0.5, 0.2, 0.1])  # on the circle
    assert err.key == "observer.poles" and "inside the unit circle" in str(err)
    # Complex poles are placed as given (their imaginary parts kept), each set on its own:
    # two designs on one plant must not share a cached gain.
    monkeypatch.setenv("SMARTBEAM_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("SMARTBEAM_NO_CACHE", raising=False)
    for poles in ([0.5 + 0.2j, 0.5 - 0.2j, 0.3, -0.3], [0.6 + 0.1j, 0.6 - 0.1j, 0.2, -0.2]):
        obs = LuenbergerObserver(plant, row, poles)
        np.testing.assert_allclose(np.sort_complex(obs.eigenvalues), np.sort_complex(poles),
                                   atol=1e-9)


def test_disturbance_models_in_closed_form():
    from smartbeam_cli.observers.kalman import disturbance_model

    Ad, h = disturbance_model("none", 0.01)
    assert Ad.shape == (0, 0) and h.shape == (0,)
    Ad, h = disturbance_model("random_walk", 0.01)
    assert Ad.tolist() == [[1.0]] and h.tolist() == [1.0]
    Ad, h = disturbance_model("sinusoid", 0.01, 12.5)  # theta = 2 pi 12.5 0.01 = pi / 4
    r = math.sqrt(0.5)
    np.testing.assert_allclose(Ad, [[r, r], [-r, r]], rtol=0, atol=1e-15)
    assert h.tolist() == [1.0, 0.0]


def test_hosm_checks_at_their_boundaries_with_their_keys(plant, tmp_path, monkeypatch):
    from smartbeam_cli.observers.hosm import null_space
    from smartbeam_cli.plant import DiscretePlant

    row = plant.C[0]

    def hosm(A22s=0.05, lam=14.0, W=4.0, rho=0.5, p=plant, c=row):
        return HOSMObserver(p, c, A22s, lam, W, rho)

    hosm(lam=0.5, W=0.5, rho=0.5)  # positive gains below 1 are gains
    for kwargs, key in (({"lam": 0.0}, "observer.lam"), ({"W": 0.0}, "observer.W"),
                        ({"rho": 0.0}, "observer.rho"), ({"rho": 0.51}, "observer.rho"),
                        ({"A22s": 1.0}, "observer.A22s"), ({"A22s": -1.0}, "observer.A22s")):
        assert _design_error(hosm, **kwargs).key == key, kwargs
    # One state, no invariant zero: the report's zero check passes with value 0.
    one = DiscretePlant(np.array([[0.5]]), np.ones((1, 1)), np.array([[1e-3]]),
                        np.array([[1.0]]), 0.01)
    zeros = checks(hosm(p=one, c=[1.0]).design_report())[
        "invariant zeros of (Phi_tau, E_tau, C) inside unit circle"]
    assert zeros["passed"] is True and zeros["value"] == 0.0
    # rank(C E): |c E| against 1e-12 |c| |E|. E = [1e-3, 0], c = [delta, 1]: c E = 1e-3
    # delta, |c| |E| = 1e-3 (to 1e-24): delta = 2e-12 counts, 5e-13 does not.
    flat = DiscretePlant(np.diag([0.5, 0.3]), np.ones((2, 1)), np.array([[1e-3], [0.0]]),
                         np.array([[0.0, 1.0]]), 0.01)
    assert hosm(p=flat, c=[2e-12, 1.0]).rank_CE == 1
    err = _design_error(hosm, p=flat, c=[5e-13, 1.0])
    assert err.key == "observer" and "rank(C E_tau) = 0" in str(err)
    # diag(a, b), E = [1, -2], c = [1, 1]: c (zI - Phi)^-1 E = (2a - b - z) / ((z-a)(z-b)),
    # one invariant zero at 2a - b.
    def two(a, b):
        return DiscretePlant(np.diag([a, b]), np.ones((2, 1)), np.array([[1.0], [-2.0]]),
                             np.array([[1.0, 1.0]]), 0.01)

    assert hosm(p=two(0.6, 0.3), c=[1.0, 1.0]).zeros.real == pytest.approx([0.9])
    err = _design_error(hosm, p=two(0.9, 0.3), c=[1.0, 1.0])  # zero at 1.5
    assert err.key == "observer" and "outside the unit circle: [(1.5+0j)]" in str(err)
    err = _design_error(hosm, p=two(0.9, 0.5654321), c=[1.0, 1.0])  # 1.2345679
    assert "1.234568" in str(err) and "1.2345679" not in str(err)
    # The feed-forward estimate exists from sample 1 on (that of d(0)); at 0 it is 0.
    obs = hosm()
    state = np.concatenate([np.zeros(4), [0.3]])
    assert obs.disturbance_feedforward(state, 0) == 0.0
    assert obs.disturbance_feedforward(state, 1) == pytest.approx(0.01 * 0.3 / obs.CE)
    # null_space is cached by its matrix: two matrices, two null spaces.
    monkeypatch.setenv("SMARTBEAM_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("SMARTBEAM_NO_CACHE", raising=False)
    for c in ([[1.0, 0.0, 0.0]], [[0.0, 1.0, 1.0]]):
        N = null_space(np.array(c))
        assert N.shape == (3, 2) and np.allclose(np.array(c) @ N, 0, atol=1e-15)


def test_controller_checks_at_their_boundaries_with_their_keys(plant):
    from smartbeam_cli.plant import DiscretePlant

    def dsmc(c=C_PAPER, q_tau=0.01, eps_tau=0.001, ff="none", p=plant):
        return ReachingLawDSMC(p, c, q_tau, eps_tau, ff)

    for kwargs, key in (({"c": [1.0, 0.0, 0.0]}, "controller.c"),
                        ({"q_tau": 0.0}, "controller.q_tau"),
                        ({"q_tau": 1.0}, "controller.q_tau"),
                        ({"eps_tau": -1e-9}, "controller.eps_tau"),
                        ({"eps_tau": math.inf}, "controller.eps_tau"),
                        ({"ff": "sometimes"}, "controller.feedforward")):
        assert _design_error(dsmc, **kwargs).key == key, kwargs
    # c Gamma against 1e-12 |c| |Gamma|, on a plant with |Gamma| = 10 and |c| = 1e3:
    # c = 1e3 [delta, 1], Gamma = [10, 0], so the test is delta <= 1e-12.
    p = DiscretePlant(np.diag([0.5, 0.3]), np.array([[10.0], [0.0]]), np.ones((2, 1)),
                      np.array([[1.0, 0.0]]), 0.01)
    err = _design_error(dsmc, c=[5e-10, 1e3], p=p)  # delta = 5e-13
    assert err.key == "controller.c" and "c^T Gamma_tau = 0" in str(err)
    # delta = 2e-12: solvable; the sliding mode keeps 0.3, the reaching law 1 - q_tau.
    d = dsmc(c=[2e-9, 1e3], p=p)
    assert d.c_Gamma == pytest.approx(2e-8, rel=1e-12)
    np.testing.assert_allclose(np.sort(np.abs(d.closed_loop_eigenvalues)), [0.3, 0.99],
                               atol=1e-9)

    # A mode Gamma cannot move (1.5): the closed loop keeps it, an unstable design of c.
    bad = DiscretePlant(np.diag([0.5, 1.5]), np.array([[10.0], [0.0]]), np.ones((2, 1)),
                        np.array([[1.0, 0.0]]), 0.01)
    err = _design_error(dsmc, c=[1.0, 1.0], p=bad)
    assert err.key == "controller.c" and "max |z| = 1.5" in str(err)
    # On the circle is not inside it: a mode at exactly 1 that Gamma cannot move.
    edge = DiscretePlant(np.diag([0.5, 1.0]), np.array([[10.0], [0.0]]), np.ones((2, 1)),
                         np.array([[1.0, 0.0]]), 0.01)
    assert "max |z| = 1)" in str(_design_error(dsmc, c=[1.0, 1.0], p=edge))
    err = _design_error(StateFeedback, edge, [0.05, 0.0])
    assert err.key == "controller.gain" and "max |z| = 1)" in str(err)

    def lqr(q_output=1.0, q_state=0.0, r=1e-3, ff="none"):
        return LQR(plant, q_output, q_state, r, ff)

    for kwargs, key in (({"q_output": math.inf}, "controller.q_output"),
                        ({"q_state": -1.0}, "controller.q_state"),
                        ({"r": 0.0}, "controller.r"), ({"r": math.inf}, "controller.r"),
                        ({"ff": "sometimes"}, "controller.feedforward"),
                        ({"q_output": 0.0}, "controller.q_output")):
        assert _design_error(lqr, **kwargs).key == key, kwargs
    assert lqr().design_report()["checks"][0] == {
        "name": "(Phi_tau, Gamma_tau) stabilisable (value: unstabilisable modes)",
        "passed": True, "value": 0}
    assert _design_error(StateFeedback, plant, [1.0, 2.0]).key == "controller.gain"


def test_excitation_errors_name_their_keys_and_say_why():
    """Each hard check of a segment (the Python API's layer, below the scenario schema)
    with the key of its segment and the numbers of its message."""

    def error(*segments):
        err = _design_error(lambda: Schedule(list(segments)).signal(TAU))
        return err.key, str(err)

    ok = Segment("sine", 1.0, 0.4, 5.0)
    cases = [
        ((ok, Segment("sine", 0.004, 0.4, 5.0)), "excitation.1.duration", "0.004 s"),
        ((ok, Segment("sine", 1.0, 0.4, 50.0)), "excitation.1.frequency",
         "Nyquist frequency 50 Hz"),
        ((ok, Chirp(0.004, 1.0, 5.0, 0.4)), "excitation.1.duration", "shorter than one"),
        ((ok, Chirp(1.0, 1.0, 50.0, 0.4)), "excitation.1.f1", "Nyquist frequency 50 Hz"),
        ((RandomNoise(0.01, 0.1, (1.0, 5.0), 1),), "excitation.0.duration", "two samples"),
        ((RandomNoise(1.0, 0.1, (5.0, 5.0), 1),), "excitation.0.band", "0 <= f_lo < f_hi"),
        ((RandomNoise(1.0, 0.1, (50.0, 60.0), 1),), "excitation.0.band",
         "starts at 50 Hz, at or above the Nyquist frequency 50 Hz"),
        ((RandomNoise(1.0, 0.1, (1.0, 50.0), 1),), "excitation.0.band",
         "ends at 50 Hz, at or above the Nyquist frequency 50 Hz"),
        # 2 s: bins every 0.5 Hz; [1.2, 1.4] holds none.
        ((RandomNoise(2.0, 0.1, (1.2, 1.4), 1),), "excitation.0.band",
         "no frequency of a 2 s segment (resolution 0.5 Hz)"),
    ]
    for segments, key, text in cases:
        got_key, message = error(*segments)
        assert got_key == key and text in message, (key, message)
    # A band from 0 to 0.5 Hz holds no bin above 0 Hz of a 1 s segment; one to 1 Hz does.
    assert error(RandomNoise(1.0, 0.1, (0.0, 0.5), 1))[0] == "excitation.0.band"
    Schedule([RandomNoise(1.0, 0.1, (0.0, 1.0), 1)]).signal(TAU)
    assert _design_error(Schedule, []).key == "excitation"
    # The sample limit, 10,000,000: at it a schedule is valid (its length counted only);
    # one more sample is not, and the count is written out in full.
    from smartbeam_cli import excitation

    at_limit = Schedule([Segment("zero", 50_000.0, 0.0), Segment("zero", 50_000.0, 0.0)])
    assert len(at_limit.signal(TAU)) == 10_000_000
    big = [Segment("zero", 50_000.0, 0.0), Segment("zero", 50_000.01, 0.0)]
    key, message = error(*big)
    assert key == "excitation" and "10,000,001 samples at tau = 0.01 s" in message
    assert "limit of 10,000,000" in message
    key, message = error(Segment("zero", 2e13, 0.0))
    assert "2e+15 samples" in message  # from 10^15 on, in powers of ten
    key, message = error(Segment("zero", 1e13, 0.0))
    assert "1e+15 samples" in message
    assert excitation.MAX_SAMPLES == 10_000_000


def test_excitation_soft_checks_at_their_boundaries(tmp_path):
    # A duration within 1e-9 of a whole number of samples (relative; absolute below one
    # sample) is whole.
    def duration_check(duration, tau=TAU):
        (c,) = [c for c in Segment("sine", duration, 0.4, 5.0).checks(tau, 3)
                if c["key"] == "excitation.3.duration"]
        return c

    assert duration_check(1.0 * (1 + 0.5e-9))["passed"] is True  # 100 + 5e-8 samples
    assert duration_check(1.0 * (1 + 2e-9))["passed"] is False  # 100 + 2e-7 samples
    assert duration_check(0.01 * (1 + 0.5e-9))["passed"] is True  # 1 + 5e-10 samples
    assert duration_check(0.01 * (1 + 1.5e-9))["passed"] is False  # 1 + 1.5e-9
    c = duration_check(1.005)
    assert c["passed"] is False and c["soft"] is True
    # 40 Hz is exactly 80 % of Nyquist: passes; 40.1 Hz does not, with its period.
    (ny,) = [c for c in Segment("sine", 1.0, 0.4, 40.0).checks(TAU, 0)
             if c["key"] == "excitation.0.frequency"]
    assert ny["passed"] is True and ny["value"] == pytest.approx(0.8)
    (ny,) = [c for c in Segment("sine", 1.0, 0.4, 40.1).checks(TAU, 0)
             if c["key"] == "excitation.0.frequency"]
    assert ny["passed"] is False and "(2.49 samples a period)" in ny["message"]
    assert "the sampled sine is poorly resolved" in ny["message"]
    keys = [c["key"] for c in Chirp(1.005, 1.0, 45.0, 0.4).checks(TAU, 2)]
    assert keys == ["excitation.2.duration", "excitation.2.f0", "excitation.2.f1"]
    assert "the sampled chirp is poorly resolved there" in Chirp(
        1.0, 1.0, 45.0, 0.4).checks(TAU, 2)[2]["message"]
    rn = RandomNoise(1.005, 0.1, (1.0, 45.0), 1).checks(TAU, 4)
    assert [c["key"] for c in rn] == ["excitation.4.duration", "excitation.4.band"]
    assert "the band's top is poorly resolved" in rn[1]["message"]
    # The sampled noise's slope; one sample has none.
    assert RandomNoise(0.01, 0.1, (1.0, 5.0), 1).rate_bound(TAU) == 0.0
    d = RandomNoise(0.02, 0.1, (1.0, 5.0), 1).signal(TAU)
    assert RandomNoise(0.02, 0.1, (1.0, 5.0), 1).rate_bound(TAU) == pytest.approx(
        abs(d[1] - d[0]) / TAU)
    # A file drive's aliasing check needs at least 8 rows sampled faster than tau. Over 8
    # rows at 5 ms, 0.5 + cos(25 Hz) + 2 cos(75 Hz): the offset is not power, the tones'
    # bins hold (4 x 1)^2 and (4 x 2)^2, and 75 Hz lies above the loop's 50 Hz: 64 / 80.
    fast = tmp_path / "f.csv"
    t = np.arange(8) * 0.005
    v = 0.5 + np.cos(2 * np.pi * 25 * t) + 2 * np.cos(2 * np.pi * 75 * t)
    rows = [f"{float(a)!r},{float(b)!r}\n" for a, b in zip(t, v, strict=True)]
    fast.write_text("t,v\n" + "".join(rows))
    (check,) = FileSignal(fast, "v", "t").checks(TAU, 1)
    assert check["key"] == "excitation.1.path" and check["soft"] is True
    assert check["value"] == pytest.approx(0.8, abs=1e-12) and check["passed"] is False
    assert "80 % of the file's power lies above the Nyquist frequency 50 Hz of the loop (file " \
        "sampled every 0.005 s)" in check["message"]
    assert FileSignal(fast, "v", "t").checks(0.005, 1) == []  # not faster than tau
    seven = tmp_path / "s.csv"
    seven.write_text("t,v\n" + "".join(rows[:7]))
    assert FileSignal(seven, "v", "t").checks(TAU, 1) == []  # too short to tell
    # A file shorter than its segment: its span and the segment's, in seconds.
    short = tmp_path / "short.csv"
    short.write_text("t,v\n1.0,0\n1.02,1\n1.04,0\n")
    err = _design_error(FileSignal(short, "v", "t", duration=0.06).validate, TAU, 5)
    assert err.key == "excitation.5.duration"
    assert "spans 0.04 s, shorter than the segment's 6 samples (0.05 s from the first" in \
        str(err)
    FileSignal(short, "v", "t", duration=0.05).validate(TAU, 5)  # 5 samples: 0 .. 0.04 s
    FileSignal(short, "v", "t", duration=0.01).validate(TAU, 5)  # one sample is a segment
    assert _design_error(FileSignal(short, "v", "t", duration=0.004).validate, TAU,
                         5).key == "excitation.5.duration"


def test_drive_file_errors_and_edge_cases(tmp_path):
    """A drive file's errors name its segment (index: the scenario's position)."""

    def error(seg):
        err = _design_error(seg.validate, TAU, 2)
        return err.key, str(err)

    back = tmp_path / "back.csv"
    back.write_text("t,v\n0,0\n0.01,1\n0.01,2\n")  # the third row's time repeats
    key, message = error(FileSignal(back, "v", "t", index=2))
    assert key == "excitation.2.time_column"
    assert "line 4: time 0.01 s does not increase (previous 0.01 s)" in message
    folder = tmp_path / "folder.csv"
    folder.mkdir()
    key, message = error(FileSignal(folder, "v", "t", index=2))
    assert key == "excitation.2.path" and "is not a regular file" in message
    key, message = error(FileSignal(tmp_path / "none.csv", "v", "t", index=2))
    assert key == "excitation.2.path" and "no such file" in message
    # A constant file sampled faster than the loop has no power at all: nothing aliases.
    flat = tmp_path / "flat.csv"
    flat.write_text("t,v\n" + "".join(f"{k * 0.005!r},0.3\n" for k in range(8)))
    (check,) = FileSignal(flat, "v", "t").checks(TAU, 0)
    assert check["passed"] is True and check["value"] == 0.0
    # A 0 Hz sine is a constant: infinitely many samples a period.
    (ny,) = [c for c in Segment("sine", 1.0, 0.4, 0.0).checks(TAU, 0)
             if c["key"] == "excitation.0.frequency"]
    assert ny["passed"] is True and "(inf samples a period)" in ny["message"]
