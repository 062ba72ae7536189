"""The Kalman filter, the LQR and state feedback against python-control, scipy and algebra.

Gains come from python-control (``control.dlqe``, ``control.dlqr``); a whole LQG run
is checked against the closed loop built from the equations here and simulated by
``scipy.signal.dlsim``; none of these references calls smartbeam's blocks.
"""

import dataclasses
from pathlib import Path

import control
import numpy as np
import pytest
import scipy.signal

from smartbeam_cli.controllers import LQR
from smartbeam_cli.engine import simulate
from smartbeam_cli.errors import DesignError
from smartbeam_cli.experiment import build, case, run
from smartbeam_cli.observers import KalmanObserver
from smartbeam_cli.scenario import load_scenario

SCENARIO = "scenarios/paper/hosm_fused.yaml"


def experiment(*overrides):
    return build(load_scenario(SCENARIO, list(overrides)))


# ------------------------------------------------------------------ gains


@pytest.mark.parametrize("q", [1e-4, 0.08, 3.0])
def test_kalman_gain_and_covariance_equal_python_controls_dlqe(plant, q):
    E = plant.E_d
    R = 0.01
    kf = KalmanObserver(plant, plant.C, [R], False, "prediction", q * E @ E.T)
    L, P, eig = control.dlqe(plant.Phi, E, plant.C, [[q]], [[R]])
    np.testing.assert_allclose(kf.gain_prediction, L, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(kf.P, P, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(np.sort_complex(kf.error_eigenvalues), np.sort_complex(eig),
                               rtol=1e-9)
    # The current-form gain: M = P C^T (C P C^T + R)^-1, and L = Phi M.
    M = P @ plant.C.T / (plant.C @ P @ plant.C.T + R)
    np.testing.assert_allclose(kf.gain_current, M, rtol=1e-9, atol=1e-15)


def test_vector_kalman_gain_equals_dlqe_with_both_sensors(plant):
    rows = np.vstack([plant.C[0], 0.5 * plant.C[0] + 0.1 * plant.Phi[0]])
    R = [0.01, 0.05]
    Q = 0.08 * plant.E_d @ plant.E_d.T + 1e-6 * np.eye(plant.n)
    kf = KalmanObserver(plant, rows, R, True, "current", Q)
    L, P, _ = control.dlqe(plant.Phi, np.eye(plant.n), rows, Q, np.diag(R))
    np.testing.assert_allclose(kf.gain_prediction, L, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(kf.P, P, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize(("q_output", "q_state", "r"), [(1.0, 0.0, 1e-4), (10.0, 1e-3, 0.1),
                                                        (0.0, 1.0, 1.0)])
def test_lqr_gain_equals_python_controls_dlqr(plant, q_output, q_state, r):
    lqr = LQR(plant, q_output, q_state, r)
    Q = q_output * plant.C.T @ plant.C + q_state * np.eye(plant.n)
    K, S, eig = control.dlqr(plant.Phi, plant.Gamma, Q, [[r]])
    np.testing.assert_allclose(lqr.K, K[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(lqr.P, S, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.sort_complex(lqr.closed_loop_eigenvalues),
                               np.sort_complex(eig), rtol=1e-9)
    # The LQ-optimal feed-forward of a disturbance known at k: -(r + G'SG)^-1 G'S E.
    G, E = plant.Gamma[:, 0], plant.E_d[:, 0]
    assert lqr.d_gain == pytest.approx(-(G @ S @ E) / (r + G @ S @ G), rel=1e-9)


def test_lqr_feedforward_minimises_the_one_step_cost(plant):
    # u = -K x + g d minimises r u^2 + x1' S x1 with x1 = Phi x + Gamma u + E d, for any
    # x and d: perturbing u either way raises that cost.
    lqr = LQR(plant, 1.0, 0.0, 1e-3)
    x, d = np.array([0.1, -0.2, 0.05, 0.3]), 0.7
    S, G, E = lqr.P, plant.Gamma[:, 0], plant.E_d[:, 0]

    def cost(u):
        x1 = plant.Phi @ x + G * u + E * d
        return lqr.r * u * u + x1 @ S @ x1

    u = lqr.F @ x + lqr.d_gain * d
    for du in (1e-3, -1e-3):
        assert cost(u + du) > cost(u)


def test_state_feedback_with_the_lqr_gain_runs_as_the_lqr():
    lqr = experiment("controller={kind: lqr, r: 1e-3}")
    K = lqr.loop.controller.K
    own = experiment(f"controller={{kind: state_feedback, gain: {K.tolist()}}}")
    a, _ = run(lqr, engine="reference")
    b, _ = run(own, engine="reference")
    np.testing.assert_array_equal(a.u, b.u)


@pytest.mark.parametrize(("overrides", "key", "reason"), [
    (["controller={kind: lqr, q_output: 0, q_state: 0, r: 1}"], "controller.q_output",
     "nothing to minimise"),
    (["controller={kind: state_feedback, gain: [0, 0, 0, -50]}"], "controller.gain",
     "unstable design"),
    (["controller={kind: state_feedback, gain: [1, 2]}"], "controller.gain", "4 entries"),
    (["observer={kind: kalman, disturbance: sinusoid, frequency: 60, "
      "disturbance_variance: 1e-6}"], "observer.frequency", "Nyquist"),
    (["observer={kind: kalman, measurement: vector}",
      "fusion={enabled: false, sensor: sensor_I}"], "observer.measurement", "contradicts"),
    (["observer={kind: kalman}", "controller.feedforward=estimated"],
     "controller.feedforward", "disturbance model"),
    (["observer={kind: kalman, Q: [[1, 2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}"],
     "observer.Q", "symmetric"),
    (["observer={kind: kalman, Q: [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}"],
     "observer.Q", "positive semi-definite"),
])
def test_bad_designs_name_their_key(overrides, key, reason):
    with pytest.raises(DesignError) as err:
        experiment(*overrides)
    assert err.value.key == key and reason in err.value.reason


def test_an_undetectable_disturbance_model_is_refused(plant):
    # A sensor that sees nothing cannot detect a random-walk disturbance (a mode at 1).
    with pytest.raises(DesignError, match="not detectable"):
        KalmanObserver(plant, np.zeros((1, plant.n)), [0.01], False, "current",
                       np.eye(plant.n), "random_walk", 1e-4)


# ------------------------------------------------------------------ whole runs


def test_vector_filter_on_sensors_of_one_row_equals_the_fused_filter():
    # Minimum-variance fusion is the information form of the vector update: with both
    # sensors on one row, R = diag(R1, R2) and the fused (R1^-1 + R2^-1)^-1 give the same
    # estimate, sample by sample.
    fused = experiment("observer={kind: kalman, state_variance: 1e-6}")
    vector = experiment("observer={kind: kalman, state_variance: 1e-6, measurement: vector}")
    a, _ = run(fused, engine="reference")
    b, _ = run(vector, engine="reference")
    scale = np.max(np.abs(a.x_hat))
    assert np.max(np.abs(a.x_hat - b.x_hat)) <= 1e-12 * scale
    np.testing.assert_allclose(vector.loop.observer.gain_current.sum(axis=1),
                               fused.loop.observer.gain_current[:, 0], rtol=1e-9)


#: Design variances of sensors whose simulated noise is off (noise_free_run).
PRECISE = ("sensors.0.variance=1e-8", "sensors.1.variance=1e-8")


def noise_free_run(exp):
    c = case(exp)
    loop = dataclasses.replace(c.loop, sensors=c.loop.sensors.without_noise())
    return simulate(loop, c.disturbance, np.random.default_rng(0), c.x0, c.x_hat0)


def test_random_walk_filter_recovers_a_constant_disturbance():
    # All process noise in the disturbance model and precise sensors in the design: the
    # filter explains y by d alone, and converges fast (slowest error mode 0.943).
    exp = experiment("observer={kind: kalman, disturbance: random_walk, process_variance: 0, "
                     "disturbance_variance: 1}", *PRECISE,
                     "excitation=[{kind: constant, duration: 5.0, amplitude: 0.5}]")
    r = noise_free_run(exp)
    np.testing.assert_allclose(r.d_hat[-100:], 0.5, atol=1e-9)
    np.testing.assert_allclose(r.x_hat[-100:], r.x[-100:], atol=1e-9)


@pytest.mark.parametrize("form", ["current", "prediction"])
def test_sinusoid_filter_recovers_a_sine_at_the_models_frequency(form):
    exp = experiment(f"observer={{kind: kalman, disturbance: sinusoid, frequency: 30.4, "
                     f"process_variance: 0, state_variance: 1e-8, disturbance_variance: 1, "
                     f"form: {form}}}", *PRECISE,
                     "excitation=[{kind: sine, duration: 5.0, amplitude: 0.4, "
                     "frequency: 30.4}]")
    r = noise_free_run(exp)
    t = np.arange(len(r.d)) * 0.01
    np.testing.assert_allclose(r.d[-100:], 0.4 * np.sin(2 * np.pi * 30.4 * t[-100:]),
                               atol=1e-12)
    np.testing.assert_allclose(r.d_hat[-100:], r.d[-100:], atol=1e-8)


@pytest.mark.parametrize("controller", ["{kind: lqr, r: 1e-3, feedforward: estimated}",
                                        "{kind: dsmc, c: [-0.045, -0.255, -0.05, 1.0], "
                                        "q_tau: 0.01, eps_tau: 0, feedforward: estimated}"])
def test_estimated_feedforward_of_a_sinusoid_model_is_the_drive_of_the_same_sample(controller):
    # The feed-forward reads the model's estimate of d(k), not d(k-1): noise-free and
    # converged, the feed-forward term is d_gain d(k) (a sample of lag at 30.4 Hz and
    # 100 Hz sampling would be a phase error of 109 degrees).
    exp = experiment("observer={kind: kalman, disturbance: sinusoid, frequency: 30.4, "
                     "process_variance: 0, state_variance: 1e-8, disturbance_variance: 1}",
                     *PRECISE, "controller=" + controller,
                     "excitation=[{kind: sine, duration: 5.0, amplitude: 0.4, frequency: 30.4}]")
    r = noise_free_run(exp)
    ctrl = exp.loop.controller
    d_ff = (r.u - r.x_hat @ ctrl.F) / ctrl.d_gain
    np.testing.assert_allclose(d_ff[-100:], r.d[-100:], atol=1e-7)
    assert np.max(np.abs(d_ff[-100:] - np.roll(r.d, 1)[-100:])) > 0.1  # not d(k-1)


def test_lqg_run_equals_the_closed_loop_simulated_by_dlsim():
    pv, q, r_u = 0.05, 1.0, 1e-3
    exp = experiment(f"observer={{kind: kalman, process_variance: {pv}}}",
                     f"controller={{kind: lqr, q_output: {q}, r: {r_u}}}")
    result, metrics = run(exp, engine="reference")
    # Plant data only; the gains from python-control, the loop from its equations.
    p, sensors = exp.loop.plant, exp.loop.sensors
    Phi, G, E, C = p.Phi, p.Gamma, p.E_d, p.C
    n, m, N = p.n, len(sensors), len(exp.disturbance)
    Rs = sensors.variances
    w = (1 / Rs) / np.sum(1 / Rs)  # minimum-variance weights (Eqs. 13-14)
    H = (w @ sensors.rows)[None, :]
    Rf = 1 / np.sum(1 / Rs)
    _, P, _ = control.dlqe(Phi, E, H, [[pv]], [[Rf]])
    M = P @ H.T / (H @ P @ H.T + Rf)  # current-form gain
    K, _, _ = control.dlqr(Phi, G, q * C.T @ C, [[r_u]])
    # State [x; w] with w the prior; inputs [d; e_1..e_m] (scaled sensor noise).
    eye = np.eye(n)
    A_obs = eye - M @ H  # w_hat = A_obs w + M H x + M w.e
    Acl = np.block([[Phi - G @ K @ M @ H, -G @ K @ A_obs],
                    [(Phi - G @ K) @ M @ H, (Phi - G @ K) @ A_obs]])
    Bcl = np.block([[E, -G @ K @ M @ w[None, :]],
                    [np.zeros((n, 1)), (Phi - G @ K) @ M @ w[None, :]]])
    Ccl = np.block([[eye, np.zeros((n, n))], [M @ H, A_obs], [-K @ M @ H, -K @ A_obs]])
    Dcl = np.block([[np.zeros((n, 1 + m))], [np.zeros((n, 1)), M @ w[None, :]],
                    [np.zeros((1, 1)), -K @ M @ w[None, :]]])
    noise = np.random.default_rng(exp.scenario.seed).standard_normal((N + 1, m))[:N]
    inputs = np.column_stack([exp.disturbance, noise * np.sqrt(Rs)])
    _, out, _ = scipy.signal.dlsim((Acl, Bcl, Ccl, Dcl, p.tau), inputs)
    x, x_hat, u = out[:, :n], out[:, n:2 * n], out[:, 2 * n]
    for name, want in (("x", x), ("x_hat", x_hat), ("u", u)):
        got = getattr(result, name)
        assert np.max(np.abs(got - want)) <= 1e-9 * np.max(np.abs(want)), name
    y = x @ C[0]
    assert metrics["output_ise"] == pytest.approx(np.sum(y**2), rel=1e-9)
    assert metrics["max_abs_control"] == pytest.approx(np.max(np.abs(u)), rel=1e-9)
    assert metrics["observer_ise"] == pytest.approx(np.sum((x_hat @ C[0] - y) ** 2), rel=1e-8)


# ------------------------------------------------------------------ audit findings


def test_a_top_level_key_named_like_a_kind_is_reported_as_itself(tmp_path):
    from smartbeam_cli.errors import ScenarioError

    path = tmp_path / "k.yaml"
    path.write_text("kalman: null\n" + Path(SCENARIO).read_text())
    with pytest.raises(ScenarioError, match=r"kalman \(line 1, column 1\): unknown key"):
        load_scenario(path)


@pytest.mark.parametrize("overrides", [
    ["observer={kind: kalman, disturbance: random_walk, disturbance_variance: 1e9}"],
    ["observer={kind: kalman, disturbance: sinusoid, frequency: 30.4, "
     "disturbance_variance: 1e12}"],
    ["observer={kind: kalman, process_variance: 1e12, disturbance: random_walk, "
     "disturbance_variance: 1e-4}"],
])
def test_large_noise_variances_are_designed_not_refused(overrides):
    # The PBH tests scale the noise covariance to the model's size: a covariance of
    # 1e9 V^2 once made every mode look uncontrollable.
    kf = experiment(*overrides).loop.observer
    assert np.all(np.abs(kf.error_eigenvalues) < 1)


@pytest.mark.parametrize(("observer", "reason"), [
    ("{kind: kalman, Q: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "
     "state_variance: 1}", "Q replaces"),
    ("{kind: kalman, disturbance_variance: 1e-4}", "disturbance model's"),
])
def test_contradictory_kalman_keys_are_refused(observer, reason):
    from smartbeam_cli.errors import ScenarioError

    with pytest.raises(ScenarioError, match=reason):
        experiment(f"observer={observer}")


def test_an_unstable_open_loop_has_no_attenuation(tmp_path):
    # Kalman filter + LQR stabilise an unstable plant; the open loop's output grows
    # without bound, so no attenuation against it is defined (it used to be +504 dB).
    from smartbeam_cli.baseline import verdict

    # The paper's beam with every eigenvalue moved 5/s to the right (the shape of the
    # paper's loop, whose compiled code the other tests have already built).
    from smartbeam_cli.plant import paper_beam

    beam = paper_beam()
    A = (beam.A + 5 * np.eye(beam.n)).tolist()
    exp = experiment(f"plant={{tau: 0.01, A: {A}, B: {beam.B[:, 0].tolist()}, "
                     f"E: {beam.E[:, 0].tolist()}, C: {beam.C[0].tolist()}}}",
                     "observer={kind: kalman, process_variance: 1}",
                     "controller={kind: lqr, r: 1e-3}")
    for engine in ("reference", "compiled"):
        result, metrics = run(exp, engine=engine)
        assert np.max(np.abs(result.y)) < 0.1  # the closed loop is stable
        for name in ("attenuation_db", "peak_attenuation_db", "open_loop_output_ise"):
            assert np.isnan(metrics[name]), (engine, name)
    largest = np.max(np.abs(np.linalg.eigvals(exp.loop.plant.Phi)))
    assert largest > 1 and "the open loop is unstable" in verdict(float("nan"), largest)
