"""The design reports' numbers and checks, and the excitation's soft checks, by hand.

What this file is for: `smartbeam design` and the warnings of `run` report, for every
block, gains, eigenvalues and pass/fail checks with a value. Each is compared here with an
independent computation (numpy eigenvalues of the closed loop built from the equations,
Eq. 11's bound solved by hand, the Nyquist ratio and sample counts by arithmetic), and
each check is made to fail once by a parameter just past its boundary. Found necessary
by mutation testing (docs/testing.md): these lines were not checked by any fast test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from smartbeam_cli.controllers import LQR, ReachingLawDSMC, StateFeedback
from smartbeam_cli.excitation import Chirp, FileSignal, RandomNoise, Schedule, Segment
from smartbeam_cli.metrics import definition
from smartbeam_cli.observers import HOSMObserver, KalmanObserver, LuenbergerObserver
from smartbeam_cli.observers.hosm import supertwisting_rate_bound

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
    # 41 Hz is 0.82 of the 50 Hz Nyquist rate (> 0.8): a warning; 30.4 Hz, 0.608, none.
    ny = by["excitation.0.frequency"]
    assert ny["passed"] is False and ny["value"] == pytest.approx(0.82) and ny["soft"] is True
    assert "Nyquist rate 50 Hz" in ny["message"] and "2.44 samples a period" in ny["message"]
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
