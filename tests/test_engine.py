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
    """Each half is exactly A sin(2 pi f k tau), its time restarting at the boundary."""
    sched = Schedule([Segment("sine", 5.0, 0.4, 5.5), Segment("sine", 5.0, 0.4, 30.4)])
    d = sched.signal(0.01)
    assert d.shape == (1000,) and sched.ends(0.01) == (500, 1000)
    k = np.arange(500)
    np.testing.assert_allclose(d[:500], 0.4 * np.sin(2 * np.pi * 5.5 * k * 0.01),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(d[500:], 0.4 * np.sin(2 * np.pi * 30.4 * k * 0.01),
                               rtol=0, atol=1e-12)
    # The sampled peak of the first half reaches the amplitude: 5.5 Hz hits a quarter
    # period at k = 100 / 22 * (4j + 1) ~ integer for j = 5 (k = 95.45..): within 1e-3.
    assert np.max(np.abs(d[:500])) == pytest.approx(0.4, abs=1e-3)
    assert d[500] == 0.0 and d[501] == pytest.approx(0.4 * np.sin(2 * np.pi * 0.304), abs=1e-15)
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


def _quiet_run(feedforward, observer="hosm", eps_tau=0.001):
    """The paper's HOSM + DSMC loop with the noise made negligible (1e-14, 5e-14 V^2)."""
    from smartbeam_cli.experiment import build, run
    from smartbeam_cli.scenario import load_scenario

    extra = [] if observer == "hosm" else [
        "observer={kind: kalman, disturbance: random_walk, disturbance_variance: 1e-4}"]
    exp = build(load_scenario("scenarios/paper/hosm_fused.yaml", [
        f"controller.feedforward={feedforward}", f"controller.eps_tau={eps_tau}",
        "sensors.0.variance=1e-14", "sensors.1.variance=5e-14", *extra]))
    return exp, *run(exp, 1, engine="reference")


@pytest.mark.parametrize("feedforward", ["measured", "none"])
def test_measured_feedforward_makes_s_follow_the_reaching_law(feedforward):
    """With u = F xhat + gamma sgn(s) + g d(k), Eq. 15-20 give for the true state

        c x(k+1) = (1 - q tau) s(k) - eps tau sgn(s(k)) - c Phi (xhat(k) - x(k))

    exactly (s = c xhat): the measured drive cancels c E d(k). Without the feed-forward
    the residual is c E d(k) more. Checked from the recorded signals to 1e-12 V.
    """
    exp, r, _ = _quiet_run(feedforward)
    pl, ctrl = exp.loop.plant, exp.scenario.controller
    c = np.asarray(ctrl.c)
    law = (1 - ctrl.q_tau) * r.s[:-1] - ctrl.eps_tau * np.sign(r.s[:-1])
    law -= (r.x_hat[:-1] - r.x[:-1]) @ (c @ pl.Phi)
    residual = r.x[1:] @ c - law
    expected = 0.0 if feedforward == "measured" else (c @ pl.E_d[:, 0]) * r.d[:-1]
    np.testing.assert_allclose(residual, expected, rtol=0, atol=1e-12)
    if feedforward == "none":
        assert np.max(np.abs(residual)) > 1e-6  # c E d(k): 3.2e-6 V at most, 1e6 x atol


@pytest.mark.parametrize("observer", ["hosm", "kalman_walk"])
def test_estimated_feedforward_lowers_the_output_ise_when_the_estimate_is_good(observer):
    """Noise-free, the estimate of d(k) (HOSM: dhat(k-1); the random-walk Kalman filter
    its d state) is close to d(k): feeding it forward lowers the output ISE (by ~5 %,
    0.0091 -> 0.0086 V^2), as the measured drive does; a wrong sign would raise it."""
    _, r_none, m_none = _quiet_run("none", observer)
    _, r_est, m_est = _quiet_run("estimated", observer)
    _, _, m_meas = _quiet_run("measured", observer)
    assert m_est["output_ise"] < 0.97 * m_none["output_ise"]
    assert m_meas["output_ise"] < 0.97 * m_none["output_ise"]
    assert not np.allclose(r_est.u, r_none.u)


def test_current_form_control_uses_the_estimate_corrected_with_y_of_its_sample():
    """Current form: u(k) = F xhat(k) with xhat(k) corrected by y_meas(k).

    From the recorded signals: the prior is Phi xhat(k-1) + Gamma u(k-1) - G_l e_y(k-1)
    (Eq. 6), innovation(k) = c prior - y_meas(k), and at the samples where the implicit
    super-twisting step slides exactly (|w| <= tau^2 W), c xhat(k) = y_meas(k) although
    the prior's c xhat-(k) differs from it; and u(k)
    is F xhat(k) (eps_tau = 0), not F of the prior.
    """
    exp, r, _ = _quiet_run("none", eps_tau=0.0)
    pl, obs, ctrl = exp.loop.plant, exp.loop.observer, exp.loop.controller
    C = pl.C[0]
    e_y = r.y_hat[:-1] - r.y_meas[:-1]
    prior = r.x_hat[:-1] @ pl.Phi.T + np.outer(r.u[:-1], pl.Gamma[:, 0]) - np.outer(e_y, obs.Gl)
    np.testing.assert_allclose(r.innovation[1:], prior @ C - r.y_meas[1:], rtol=0, atol=1e-12)
    # The correction is along G_n = E_tau / (c E_tau) and uses y_meas(k).
    corr = r.x_hat[1:] - prior
    Gn = pl.E_d[:, 0] / (C @ pl.E_d[:, 0])
    np.testing.assert_allclose(corr, np.outer(corr @ C, Gn), rtol=0, atol=1e-12)
    # Noise-free, the step slides exactly at (nearly) every sample: c xhat(k) = y_meas(k)
    # while the prior missed it (innovation != 0): the estimate holds y_meas(k).
    sliding = np.abs(r.y_hat - r.y_meas) <= 1e-13
    assert sliding.sum() > 0.9 * len(r.y)
    assert np.min(np.abs(r.innovation[1:][sliding[1:]])) > 0
    assert np.max(np.abs(r.innovation)) > 1e-6
    F = -(ctrl.c @ pl.Phi - ctrl.c + ctrl.q_tau * ctrl.c) / (ctrl.c @ pl.Gamma[:, 0])
    np.testing.assert_allclose(r.u, r.x_hat @ F, rtol=0, atol=1e-12)
    assert np.max(np.abs(r.u[1:] - prior @ F)) > 1e-3  # the prior would give other u


def test_metrics_definitions_by_hand():
    class R:  # a three-sample result with round numbers and a varying drive
        t = np.array([0.0, 0.01, 0.02])
        y = np.array([0.1, -0.2, 0.0])
        y_hat = np.array([0.1, 0.0, -0.1])
        x = np.array([[0.1, 0.0], [-0.2, 0.0], [0.0, 0.0]])
        x_hat = np.array([[0.1, 0.0], [0.0, 0.0], [0.0, 0.1]])
        u = np.array([3.0, -4.0, 1.0])
        d = np.array([1.0, 2.0, 4.0])
        d_hat = np.array([1.0, 2.0, 2.0])  # estimates of d(k): errors 0, 0, -2
        innovation = np.array([0.5, -0.5, 0.25])
        y_open_loop = np.array([0.3, 0.4, 0.0])  # sum of squares 0.25, peak 0.4
        segment_ends = (1, 3)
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
    assert m["observer_ise"] == pytest.approx(0.05)  # 0 + 0.04 + 0.01
    assert m["observer_iae"] == pytest.approx(0.3)
    assert m["output_ise"] == pytest.approx(0.05)
    assert m["output_iae"] == pytest.approx(0.3)
    assert m["max_abs_output"] == pytest.approx(0.2)
    assert m["max_abs_control"] == 4.0
    assert m["innovation_ise"] == pytest.approx(0.5625)  # 0.25 + 0.25 + 0.0625
    assert m["innovation_iae"] == pytest.approx(1.25)
    assert m["state_error_rms"] == pytest.approx(np.sqrt(0.05 / 3))  # 0, 0.04, 0.01
    # dhat(k) against d(k): sqrt(4 / 3); against d(k-1) it would be sqrt((1 + 4) / 2).
    assert m["disturbance_estimate_rms_error"] == pytest.approx(np.sqrt(4 / 3))
    assert m["n_samples"] == 3
    R.open_loop = True  # an open loop is its own baseline: 0 dB exactly
    m = compute_metrics(R)
    assert m["attenuation_db"] == m["peak_attenuation_db"] == m["segment_1_attenuation_db"] == 0
    assert m["open_loop_output_ise"] == m["output_ise"]


def test_overlong_schedule_is_refused_before_allocating():
    # Found by the fuzzer: a 3.6e7 s segment ran out of memory instead of being refused.
    with pytest.raises(DesignError, match="more than the limit"):
        Schedule([Segment("sine", 36449112.0, 0.4, 30.4)]).signal(0.01)
