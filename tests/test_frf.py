"""Frequency responses: simulated (stepped sine, chirp, random H1) against the analytic FRF."""

import json
import warnings

import numpy as np
import pytest
from typer.testing import CliRunner

from smartbeam_cli import frf
from smartbeam_cli.cli import app
from smartbeam_cli.experiment import build, case
from smartbeam_cli.scenario import load_scenario
from tests.conftest import SCENARIOS
from tests.doc_claims import assert_shows, joined, sci

MAIN = SCENARIOS / "fused_hosm.yaml"
LINEAR = ["observer={kind: luenberger, poles: [0.3, 0.8, -0.3, -0.8]}",
          "controller.eps_tau=0", "controller.feedforward=none"]
F30 = np.linspace(1.0, 45.0, 30)


def quiet_case(*overrides):
    return frf.without_noise(case(build(load_scenario(MAIN, list(overrides)))))


def wrapped_deg(a, b):
    return np.degrees(np.abs(np.angle(a / b)))


def test_analytic_frf_equals_scipy_dfreqresp():
    from scipy.signal import StateSpace, dfreqresp

    for c in (frf.open_loop_case(quiet_case()), quiet_case(*LINEAR)):
        A, B, C = frf.linear_loop(c.loop)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scipy goes through a transfer function
            _, h = dfreqresp(StateSpace(A, B, C, np.zeros((1, 1)), dt=0.01),
                             w=2 * np.pi * F30 * 0.01)
        np.testing.assert_allclose(frf.analytic(c, F30).response, np.ravel(h), rtol=1e-6)


def test_open_loop_stepped_sine_matches_the_analytic_frf():
    ol = frf.open_loop_case(quiet_case())
    got, want = frf.stepped_sine(ol, F30, 0.4), frf.analytic(ol, F30)
    db = np.max(np.abs(got.magnitude_db - want.magnitude_db))
    deg = np.max(wrapped_deg(got.response, want.response))
    assert db < 0.05 and deg < 0.5
    assert_shows("docs/commands.md", f"(measured: {sci(db, 1)} dB, {sci(deg, 1)} deg)")


def test_linear_closed_loop_stepped_sine_matches_the_analytic_frf():
    cl = quiet_case(*LINEAR)
    assert frf.linear_loop(cl.loop) is not None
    got, want = frf.stepped_sine(cl, F30, 0.4), frf.analytic(cl, F30)
    db = np.max(np.abs(got.magnitude_db - want.magnitude_db))
    assert db < 0.1
    assert np.max(wrapped_deg(got.response, want.response)) < 1.0
    assert_shows("docs/commands.md", f"the linear closed loop within 0.1 dB ({sci(db, 1)} dB)")
    # The closed loop really differs from the open loop (the test is not vacuous).
    ol = frf.analytic(frf.open_loop_case(cl), F30)
    assert np.max(np.abs(want.magnitude_db - ol.magnitude_db)) > 3


@pytest.mark.parametrize("overrides", [
    ["observer={kind: kalman}", "controller={kind: lqr, r: 4.05e-5}"],
    ["observer={kind: kalman, form: prediction, measurement: vector, disturbance: sinusoid, "
     "frequency: 30.4, disturbance_variance: 1e-6}",
     "controller={kind: lqr, r: 1e-3, feedforward: estimated}"],
    ["observer={kind: kalman, disturbance: random_walk, disturbance_variance: 1e-4}",
     "controller.eps_tau=0", "controller.feedforward=measured"],
    ["observer={kind: kalman, disturbance: random_walk, disturbance_variance: 1e-4}",
     "controller={kind: lqr, r: 1e-3, feedforward: estimated}"],
], ids=["lqg", "sinusoid_model_estimated_ff", "walk_dsmc_measured_ff", "walk_estimated_ff"])
def test_kalman_loops_stepped_sine_matches_the_analytic_frf(overrides):
    # The analytic FRF of every linear observer x linear controller, feed-forward included,
    # against the compiled loop's first harmonic. Each run settles to 1e-5 of its start
    # (frf.SETTLE_TOLERANCE), so the two agree to ~1e-4 dB (measured: 1e-9 to 1e-7 dB); a
    # feed-forward term with the wrong sign in the analytic loop moved it by 8e-4-0.03 dB.
    cl = quiet_case(*overrides)
    assert frf.linear_loop(cl.loop) is not None
    f = F30[::3]
    got, want = frf.stepped_sine(cl, f, 0.4), frf.analytic(cl, f)
    assert np.max(np.abs(got.magnitude_db - want.magnitude_db)) < 1e-4
    assert np.max(wrapped_deg(got.response, want.response)) < 1e-3


def test_h1_matches_the_analytic_frf_where_coherent():
    ol = frf.open_loop_case(quiet_case())
    worst = []
    for method in ("chirp", "random"):
        got = frf.h1(ol, 1.0, 45.0, method, 0.4)
        want = frf.analytic(ol, got.frequency)
        good = got.coherence > 0.95
        assert good.mean() > 0.9, method
        worst.append(np.max(np.abs(got.magnitude_db[good] - want.magnitude_db[good])))
        assert worst[-1] < 1.0, method
    assert_shows("docs/commands.md", f"the coherence exceeds 0.95 ({joined(worst, '.2g', ' and ')} "
                 "dB)")


def test_nonlinear_loops_have_no_analytic_frf():
    assert frf.linear_loop(quiet_case().loop) is None  # HOSM + switching DSMC
    assert frf.linear_loop(quiet_case(*LINEAR[:1]).loop) is None  # switching gain > 0


def test_open_loop_peaks_at_the_models_modes():
    study = frf.measure(quiet_case(), points=60)
    peaks = [m["open_loop_peak_hz"] for m in study.modes]
    # The continuous model's damped natural frequencies (eigenvalues of A / 2 pi).
    from smartbeam_cli.plant import paper_beam

    modes = sorted({round(abs(ev.imag) / (2 * np.pi), 3)
                    for ev in np.linalg.eigvals(paper_beam().A)})
    assert modes == pytest.approx([5.540, 30.389], abs=1e-3)
    assert peaks == pytest.approx(modes, abs=0.1)
    default = [m["open_loop_peak_hz"] for m in frf.measure(quiet_case()).modes]  # as quoted
    assert_shows("docs/commands.md", "model's damped natural frequencies "
                 f"{joined(modes, '.3f', ' and ')} Hz (found at {joined(default, '.3f', ' and ')})")
    for m in study.modes:
        assert m["attenuation_db"] == pytest.approx(m["open_loop_peak_db"]
                                                    - m["closed_loop_db"])
    assert study.analytic_open_loop is not None and study.analytic_closed_loop is None


def test_refined_peaks_match_the_analytic_maximum_and_an_open_loop_reports_zero_db():
    from scipy.optimize import minimize_scalar

    ol = frf.open_loop_case(quiet_case())
    study = frf.measure(ol, points=50)
    for m in study.modes:
        f = m["open_loop_peak_hz"]
        best = minimize_scalar(lambda x: -abs(frf.analytic(ol, [x]).response[0]),
                               bounds=(f - 0.3, f + 0.3), method="bounded",
                               options={"xatol": 1e-6})
        assert f == pytest.approx(best.x, abs=2e-3)
        assert m["open_loop_peak_db"] == pytest.approx(
            frf.analytic(ol, [best.x]).magnitude_db[0], abs=0.01)
        assert m["attenuation_db"] == 0.0  # the same loop on both sides


def test_settling_follows_the_slowest_pole():
    ol = frf.open_loop_case(quiet_case())
    rho = np.max(np.abs(np.linalg.eigvals(ol.loop.plant.Phi)))
    n = frf.settling_samples(ol.loop, 1e-5)
    assert rho ** n <= 1e-5 < rho ** (n - 1)
    closed = frf.settling_samples(quiet_case().loop, 1e-5)
    assert closed > n  # the DSMC's pole 0.998598 is slower than the beam's
    assert_shows("docs/commands.md", f"{n:,} samples for the beam and {closed:,} for the paper's "
                 "closed loops")


def test_frf_command_writes_its_files(tmp_path):
    res = CliRunner().invoke(app, ["frf", str(MAIN), "--points", "40", "--out",
                                   str(tmp_path / "f")], env={"COLUMNS": "120"})
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "f").iterdir()) == [
        ".smartbeam-manifest.json", "bode.png", "bode.svg", "frf.csv", "frf.json"]
    doc = json.loads((tmp_path / "f" / "frf.json").read_text())
    assert len(doc["modes"]) == 2 and doc["amplitude_v"] == 0.4
    import pandas as pd

    t = pd.read_csv(tmp_path / "f" / "frf.csv")
    # The 40 frequencies, the two refined resonances and the refined largest
    # amplification, whose values frf.json reports.
    assert len(t) == 43 and "analytic_open_loop_magnitude_db" in t
    for m in doc["modes"]:
        row = t.iloc[int(np.argmin(np.abs(t.frequency_hz - m["open_loop_peak_hz"])))]
        assert row.frequency_hz == pytest.approx(m["open_loop_peak_hz"], abs=1e-6)
        assert row.open_loop_magnitude_db == pytest.approx(m["open_loop_peak_db"], abs=1e-6)
        assert row.closed_loop_magnitude_db == pytest.approx(m["closed_loop_db"], abs=1e-6)
        # The refined peak is the analytic response's maximum to 0.01 dB.
        assert row.open_loop_magnitude_db >= row.analytic_open_loop_magnitude_db - 1e-3
    assert "closed loop amplifies" in res.stdout or "attenuates everywhere" in res.stdout


@pytest.mark.parametrize("args,reason", [
    (["--fmax", "60"], "Nyquist"), (["--fmin", "0"], "0 < fmin"),
    (["--method", "sweep"], "is not one of"), (["--points", "2"], "from 3 to 10000"),
    (["--amplitude", "-1"], "positive number"),
])
def test_frf_bad_options_get_one_line(tmp_path, args, reason):
    res = CliRunner().invoke(app, ["frf", str(MAIN), "--out", str(tmp_path / "f"), *args])
    assert res.exit_code == 2 and reason in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "f").exists()
