"""Actuator limits, delay, ADC, sensor faults and gating, checked from their definitions.

Each test recomputes the block's output from the recorded signals and the seed's noise
with its own few lines (clip, rint, a shift), never with smartbeam's blocks.
"""

import numpy as np
import pytest

from smartbeam_cli.batch import simulate_product
from smartbeam_cli.experiment import build, case, run
from smartbeam_cli.plant import paper_beam
from smartbeam_cli.scenario import load_scenario

SCENARIO = "scenarios/paper/hosm_fused.yaml"
TAU = 0.01


def experiment(*overrides):
    return build(load_scenario(SCENARIO, list(overrides)))


@pytest.mark.parametrize("engine", ["reference", "compiled"])
def test_limits_clip_the_delayed_command_as_defined(engine):
    u_max, slew = 0.5, 40.0
    r, m = run(experiment(f"controller.limits={{u_max: {u_max}, slew_rate: {slew}}}",
                          "loop.delay=1"), engine=engine)
    assert np.max(np.abs(r.u)) <= u_max
    assert np.max(np.abs(np.diff(np.concatenate([[0.0], r.u])))) <= slew * TAU * (1 + 1e-12)
    # The recurrence of the definition, from the recorded commands.
    delayed = np.concatenate([[0.0], r.u_command[:-1]])
    want, last = np.empty_like(r.u), 0.0
    for k, c in enumerate(delayed):
        last = min(max(min(max(c, last - slew * TAU), last + slew * TAU), -u_max), u_max)
        want[k] = last
    np.testing.assert_array_equal(r.u, want)
    assert m["saturation_fraction"] == pytest.approx(np.mean(want != delayed))
    assert 0.05 < m["saturation_fraction"] < 1  # both the limited and the free samples occur


def test_no_limits_no_delay_changes_nothing():
    plain, m0 = run(experiment(), engine="reference")
    wide, m1 = run(experiment("controller.limits={u_max: 1e9, slew_rate: 1e12}"),
                   engine="reference")
    np.testing.assert_array_equal(plain.u, wide.u)
    assert m0["saturation_fraction"] == m1["saturation_fraction"] == 0


def test_a_delay_shifts_the_control_by_whole_samples():
    # With B = 0 the control cannot change the plant, so every delay sees the same
    # measurements: the applied u is the undelayed command k samples later.
    beam = paper_beam()
    plant = (f"plant={{tau: {TAU}, A: {beam.A.tolist()}, B: {[0.0] * beam.n}, "
             f"E: {beam.E[:, 0].tolist()}, C: {beam.C[0].tolist()}}}")
    gain = "controller={kind: state_feedback, gain: [0.5, -0.2, 0.1, 0.3]}"
    base, _ = run(experiment(plant, gain), engine="reference")
    for k in (1, 3):
        for engine in ("reference", "compiled"):
            late, _ = run(experiment(plant, gain, f"loop.delay={k}"), engine=engine)
            np.testing.assert_allclose(late.u_command, base.u_command, rtol=1e-12, atol=1e-15)
            np.testing.assert_array_equal(late.u[:k], 0.0)
            np.testing.assert_allclose(late.u[k:], base.u_command[:-k], rtol=1e-12, atol=1e-15)


def clean_readings(exp, r, seed=1):
    """rows x + noise of every sample, from the seed (the engines' noise stream)."""
    sensors = exp.loop.sensors
    noise = np.random.default_rng(seed).standard_normal((len(r.t) + 1, len(sensors)))
    return r.x @ sensors.rows.T, noise[:len(r.t)] * np.sqrt(sensors.variances)


@pytest.mark.parametrize("engine", ["reference", "compiled"])
def test_adc_readings_lie_on_the_grid_and_clip(engine):
    bits, full = 8, 0.004
    exp = experiment(f"sensors.0.adc={{bits: {bits}, range: {full}}}",
                     "controller={kind: lqr, r: 1e-3}")
    r, _ = run(exp, engine=engine)
    q = 2 * full / 2**bits
    z = r.z[:, 0]
    np.testing.assert_array_equal(z, q * np.rint(z / q))  # on the grid k q
    assert np.max(np.abs(z)) <= full and np.any(np.abs(z) == full)  # clipped somewhere
    signal, noise = clean_readings(exp, r)
    want = np.clip(q * np.rint((signal[:, 0] + noise[:, 0]) / q), -full, full)
    np.testing.assert_allclose(z, want, rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.z[:, 1], signal[:, 1] + noise[:, 1], rtol=1e-12, atol=1e-15)


FAULTY = {
    "bias": "{kind: bias, start: 3.0, duration: 2.0, value: 0.02}",
    "drift": "{kind: drift, start: 3.0, duration: 2.0, rate: 0.01}",
    "noise_burst": "{kind: noise_burst, start: 3.0, duration: 2.0, factor: 9}",
    "stuck": "{kind: stuck, start: 3.0, duration: 2.0}",
    "dropout": "{kind: dropout, start: 3.0, duration: 2.0}",
}


@pytest.mark.parametrize("engine", ["reference", "compiled"])
@pytest.mark.parametrize("kind", FAULTY)
def test_each_fault_changes_the_reading_as_defined(kind, engine):
    # With sensor I stuck from 3 to 5 s the paper's loop diverges (|y| reaches 5e10 V by
    # 10 s, a failed run under the default bound); the reading's definition is checked
    # over the whole run all the same, under a bound beyond where it goes.
    bound = ["plant.state_bound=1e12"] if kind == "stuck" else []
    exp = experiment(f"sensors.0.faults=[{FAULTY[kind]}]", *bound)
    r, _ = run(exp, engine=engine)
    signal, noise = clean_readings(exp, r)
    window = slice(300, 500)
    outside = np.r_[0:300, 500:len(r.t)]
    z = r.z[:, 0]
    np.testing.assert_allclose(z[outside], signal[outside, 0] + noise[outside, 0], atol=1e-14)
    inside = signal[window, 0]
    if kind == "bias":
        np.testing.assert_allclose(z[window] - inside - noise[window, 0], 0.02, atol=1e-14)
    elif kind == "drift":
        t = np.arange(300, 500) * TAU
        np.testing.assert_allclose(z[window] - inside - noise[window, 0], 0.01 * (t - 3.0),
                                   atol=1e-14)
    elif kind == "noise_burst":
        np.testing.assert_allclose(z[window] - inside, 3 * noise[window, 0], atol=1e-14)
    elif kind == "stuck":
        np.testing.assert_array_equal(z[window], z[299])
    else:
        assert np.all(np.isnan(z[window]))
    assert np.all(np.isfinite(r.x_hat))
    np.testing.assert_allclose(r.z[:, 1], signal[:, 1] + noise[:, 1], atol=1e-14)


@pytest.mark.parametrize("observer", ["hosm", "kalman_vector"])
def test_dropping_every_sensor_leaves_the_estimate_finite_and_predicted(observer):
    overrides = ["sensors.0.faults=[{kind: dropout, start: 4, duration: 2}]",
                 "sensors.1.faults=[{kind: dropout, start: 4, duration: 2}]"]
    if observer == "kalman_vector":
        overrides.append("observer={kind: kalman, measurement: vector}")
    exp = experiment(*overrides)
    r, m = run(exp, engine="compiled")
    assert np.all(np.isfinite(r.x_hat)) and np.all(np.isnan(r.y_meas[400:600]))
    assert np.isfinite(m["innovation_ise"])
    # Without measurements the estimate follows the model: x_hat(k+1) = Phi x_hat + Gamma u.
    p = exp.loop.plant
    pred = r.x_hat[400:599] @ p.Phi.T + np.outer(r.u[400:599], p.Gamma[:, 0])
    np.testing.assert_allclose(r.x_hat[401:600], pred, rtol=1e-9,
                               atol=1e-12 * np.max(np.abs(r.x_hat)))


def test_gating_rejects_the_biased_sensor_only_and_beats_plain_fusion():
    # A 50 mV bias on sensor I from 3 s, a Kalman filter (its S_i includes c P c^T).
    faults = ["observer={kind: kalman}",
              "sensors.0.faults=[{kind: bias, start: 3, duration: 7, value: 0.05}]"]
    plain = case(experiment(*faults))
    gated = case(experiment(*faults, "fusion.gating={threshold: 25}"))
    res = simulate_product([plain, gated], list(range(100)))
    col = {name: res.metrics[:, i] for i, name in enumerate(res.names)}
    rej_1, rej_2 = col["rejected_fraction_sensor_I"][100:], col["rejected_fraction_sensor_II"][100:]
    np.testing.assert_allclose(rej_1, 0.70, atol=0.005)  # the 7 s of the bias, of 10
    assert np.max(rej_2) <= 0.005
    assert np.all(np.isnan(col["rejected_fraction_sensor_I"][:100]))  # no gating, no count
    better = col["observer_ise"][100:] < col["observer_ise"][:100]
    assert np.mean(better) >= 0.95


def test_max_control_warning_names_the_missing_limit():
    from smartbeam_cli.actuator import max_abs_warning

    assert max_abs_warning(150.0) is None
    assert "controller.limits" in max_abs_warning(99_395.0)
