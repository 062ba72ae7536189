"""Tests a mutation audit of the Kalman and LQR numerics asked for (independent oracles).

Each one catches a deliberate bug that the other tests let through (the audit's M05-M31):
the disturbance-model gains, the state variance, the vector y_meas, sensors of different
rows, a feed-forward that matters, near-ties in the win counts, the grid's sources.
"""

import control
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from smartbeam_cli import frf
from smartbeam_cli.batch import simulate_one
from smartbeam_cli.engine import simulate
from smartbeam_cli.experiment import build, case, run
from smartbeam_cli.observers import KalmanObserver
from smartbeam_cli.scenario import load_scenario

SCENARIO = "scenarios/paper/hosm_fused.yaml"
OTHER_ROW = "sensors.1.row=[1.0, 0.0, 0.3, 0.0]"


def experiment(*overrides):
    return build(load_scenario(SCENARIO, list(overrides)))


# P1: the augmented (disturbance-model) filter against dlqe on a model built here.
@pytest.mark.parametrize("model", ["random_walk", "sinusoid"])
def test_augmented_kalman_gain_equals_dlqe_on_the_model_built_here(plant, model):
    pv, sv, dv, R, f = 0.08, 1e-6, 3e-3, 0.01, 30.4
    Phi, E, C, tau = plant.Phi, plant.E_d, plant.C, plant.tau
    n = plant.n
    if model == "random_walk":
        Ad, h = np.eye(1), np.array([[1.0]])
    else:
        th = 2 * np.pi * f * tau  # d = zeta_1 of an oscillator at f Hz
        Ad, h = np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]]), np.array(
            [[1.0, 0.0]])
    q = Ad.shape[0]
    Aw = np.block([[Phi, E @ h], [np.zeros((q, n)), Ad]])
    Hw = np.hstack([C, np.zeros((1, q))])
    Qw = scipy.linalg.block_diag(pv * E @ E.T + sv * np.eye(n), dv * np.eye(q))
    kf = KalmanObserver(plant, C, [R], False, "prediction", pv * E @ E.T + sv * np.eye(n),
                        model, dv, f if model == "sinusoid" else None)
    L, P, _ = control.dlqe(Aw, np.eye(n + q), Hw, Qw, [[R]])
    np.testing.assert_allclose(kf.gain_prediction, L, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(kf.P, P, rtol=1e-8, atol=1e-15)
    # d(k-1) = h Ad^-1 zeta(k): the estimate row is fixed by the model built here.
    np.testing.assert_allclose(kf.Dprev[n:], np.linalg.solve(Ad.T, h[0]), rtol=1e-12)


# P2: a whole LQG run with a state-variance Q (default 0 elsewhere) against dlsim.
def test_lqg_with_state_variance_uses_q_from_e_and_the_identity():
    pv, sv = 0.05, 1e-4
    exp = experiment(f"observer={{kind: kalman, process_variance: {pv}, state_variance: {sv}}}")
    p = exp.loop.plant
    H = exp.loop.observer_input.row[None, :]
    Rf = exp.loop.observer_input.variance
    Q = pv * p.E_d @ p.E_d.T + sv * np.eye(p.n)
    _, P, _ = control.dlqe(p.Phi, np.eye(p.n), H, Q, [[Rf]])
    np.testing.assert_allclose(exp.loop.observer.P, P, rtol=1e-9)


# P3: vector measurement: the recorded y_meas is the information-weighted mean, weights
# computed here from the sensors' variances.
def test_vector_measurement_records_the_information_weighted_mean():
    exp = experiment("observer={kind: kalman, measurement: vector}")
    r, _ = run(exp, engine="reference")
    R = np.array([3.16227766e-06, 1.58113883e-05])
    w = (1 / R) / np.sum(1 / R)
    np.testing.assert_allclose(r.y_meas, r.z @ w, rtol=1e-12, atol=1e-15)


# P4: vector prediction filter on sensors of DIFFERENT rows: compiled == reference (the
# registry's vector variants use sensors of one row, where G_j is proportional to the
# fusion weights and RES = H w - y_fused is indistinguishable from H_j w - z_j).
def test_compiled_vector_prediction_on_distinct_rows_matches_reference():
    c = case(experiment("observer={kind: kalman, measurement: vector, form: prediction}",
                        OTHER_ROW))
    ref = simulate(c.loop, c.disturbance, np.random.default_rng(7), c.x0, c.x_hat0)
    fast = simulate_one(c, seed=7)
    scale = np.max(np.abs(ref.x_hat))
    assert np.max(np.abs(ref.x_hat - fast.x_hat)) <= 1e-9 * scale


# P5: the estimated feed-forward in the FRF test must matter, at the model's frequency.
def test_estimated_feedforward_frf_is_not_vacuous():
    obs = ("observer={kind: kalman, form: prediction, measurement: vector, disturbance: sinusoid, "
           "frequency: 30.4, disturbance_variance: 1e-2}")
    quiet = lambda *o: frf.without_noise(case(build(load_scenario(  # noqa: E731
        "scenarios/fused_hosm.yaml", list(o)))))
    with_ff = quiet(obs, "controller={kind: lqr, r: 1e-6, feedforward: estimated}")
    no_ff = quiet(obs, "controller={kind: lqr, r: 1e-6, feedforward: none}")
    f = np.array([25.0, 29.0, 30.4, 32.0])
    want = frf.analytic(with_ff, f)
    base = frf.analytic(no_ff, f).response
    assert np.max(np.abs(want.response - base) / np.abs(want.response)) > 0.1  # not vacuous
    got = frf.stepped_sine(with_ff, f, 0.4)
    assert np.max(np.abs(got.magnitude_db - want.magnitude_db)) < 0.1
    assert np.max(np.degrees(np.abs(np.angle(got.response / want.response)))) < 1.0


# P6: near-ties and a winner that is not the paper's combination.
def test_beyond_wins_ties_within_tolerance_and_factor_direction():
    from smartbeam_cli.reproduce import BEYOND_INDICES, Study, beyond_winners, beyond_wins

    def case_(scale):
        m = {mt: np.array([1.0, 2.0, 3.0, 4.0]) * scale for mt in BEYOND_INDICES}
        m["attenuation_db"] = np.full(4, 3.0)
        m["peak_attenuation_db"] = np.full(4, 3.0)
        return m

    ours, other = case_(1.0), case_(1.0)
    other["output_ise"] = ours["output_ise"] * (1 + 1e-12)  # equal within 1e-9
    other["max_abs_control"] = ours["max_abs_control"] / 4  # the other wins, 4x
    study = Study({}, [], {}, {}, (), [], {})
    study.beyond = {"shipped": {("HOSM", "DSMC"): ours, ("Kalman", "LQR"): other}}
    wins = beyond_wins(study).set_index("metric")
    assert wins.loc["output_ise", "fraction_papers_better"] == 0.0
    assert wins.loc["output_ise", "fraction_equal"] == 1.0
    best = beyond_winners(study).set_index("metric")
    assert best.loc["max_abs_control", "observer"] == "Kalman"
    assert best.loc["max_abs_control", "factor"] == pytest.approx(4.0)


# P7: the beyond grid's blocks are those of the named files (read here with PyYAML).
def test_beyond_grid_takes_each_block_from_its_file():
    from pathlib import Path

    import yaml

    from smartbeam_cli.reproduce import _load_baselines, _load_cases, beyond_scenarios

    root = Path(__file__).resolve().parent.parent / "scenarios"
    paper = _load_cases(root / "paper", root / "open_loop.yaml")
    grid = beyond_scenarios(paper, _load_baselines(root / "baselines"))
    raw = lambda p: yaml.safe_load((root / p).read_text())  # noqa: E731
    files = {"HOSM": "paper/hosm_fused.yaml", "conventional": "paper/conventional_fused.yaml",
             "Kalman": "baselines/kalman_fused_dsmc.yaml",
             "Kalman vector": "baselines/kalman_vector_dsmc.yaml"}
    for (o, c), sc in grid.items():
        want = raw(files[o])["observer"]
        got = sc.observer.model_dump()
        assert {k: got[k] for k in want if k != "process_variance"} == {
            k: v for k, v in want.items() if k != "process_variance"}, (o, c)
        assert sc.controller.kind == ("dsmc" if c == "DSMC" else "lqr")
