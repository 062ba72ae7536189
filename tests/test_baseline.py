"""The open-loop baseline and the attenuation metrics, against independent references.

The baseline (scipy.signal.dlsim) is checked against the convolution of the drive with
the plant's Markov parameters, computed here from matrix powers; the attenuation of
both engines against the same formulas; an open loop against itself (0 dB exactly).
"""

import numpy as np
import pytest
from typer.testing import CliRunner

from smartbeam_cli.baseline import attenuation, baseline, open_loop_output, ratio_db, verdict
from smartbeam_cli.batch import simulate_batch, simulate_one
from smartbeam_cli.cli import app
from smartbeam_cli.engine import simulate
from smartbeam_cli.experiment import build, case
from smartbeam_cli.metrics import compute_metrics
from smartbeam_cli.scenario import load_scenario
from tests.conftest import SCENARIOS

MAIN = SCENARIOS / "fused_hosm.yaml"


def case_for(*overrides, path=MAIN):
    return case(build(load_scenario(path, list(overrides))))


def markov_response(Phi, E, C, d, x0):
    """y(k) = C Phi^k x0 + sum_{j<k} C Phi^(k-1-j) E d(j), by explicit matrix powers."""
    N = len(d)
    h = np.zeros(N)
    free = np.zeros(N)
    P = np.eye(len(Phi))
    for k in range(N):
        free[k] = C @ P @ x0
        if k + 1 < N:
            h[k + 1] = C @ P @ E
        P = P @ Phi
    return free + np.convolve(d, h)[:N]


def test_baseline_equals_the_convolution_with_the_markov_parameters():
    c = case_for("plant.initial_state=[0.01, -0.02, 0.0, 0.005]")
    p = c.loop.plant
    got = open_loop_output(p.Phi, p.E_d, p.C, c.disturbance, c.x0)
    want = markov_response(p.Phi, p.E_d[:, 0], p.C[0], c.disturbance, c.x0)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.max(np.abs(want)))


def test_open_loop_run_is_its_own_baseline_and_reports_zero_db():
    c = case_for(path=SCENARIOS / "open_loop.yaml")
    m = compute_metrics(simulate_one(c, 3))
    for name in ("attenuation_db", "peak_attenuation_db", "segment_0_attenuation_db",
                 "segment_1_attenuation_db"):
        assert m[name] == 0.0
    # The run (our engine) and the baseline (scipy) are two computations of one signal.
    assert m["output_ise"] == pytest.approx(baseline(c).output_ise, rel=1e-12)
    assert m["open_loop_output_ise"] == m["output_ise"]


@pytest.mark.parametrize("engine", ["reference", "compiled", "batch"])
def test_attenuation_of_each_engine_follows_its_definition(engine):
    c = case_for()
    if engine == "reference":
        r = simulate(c.loop, c.disturbance, np.random.default_rng(5), c.x0, c.x_hat0,
                     c.state_bound, c.segments)
        m = compute_metrics(r)
    elif engine == "compiled":
        r = simulate_one(c, 5)
        m = compute_metrics(r)
    else:
        r = simulate_one(c, 5)
        m = simulate_batch([c], [5]).as_dicts()[0]
    y, y_ol = r.y, markov_response(c.loop.plant.Phi, c.loop.plant.E_d[:, 0],
                                   c.loop.plant.C[0], c.disturbance, c.x0)
    half = c.segments[0]
    assert half == 500 and c.segments == (500, 1000)
    want = {
        "open_loop_output_ise": np.sum(y_ol**2),
        "open_loop_max_abs_output": np.max(np.abs(y_ol)),
        "open_loop_output_iae": np.sum(np.abs(y_ol)),
        "attenuation_db": 10 * np.log10(np.sum(y_ol**2) / np.sum(y**2)),
        "peak_attenuation_db": 20 * np.log10(np.max(np.abs(y_ol)) / np.max(np.abs(y))),
        "segment_0_attenuation_db": 10 * np.log10(np.sum(y_ol[:half]**2) / np.sum(y[:half]**2)),
        "segment_1_attenuation_db": 10 * np.log10(np.sum(y_ol[half:]**2) / np.sum(y[half:]**2)),
    }
    for name, value in want.items():
        assert m[name] == pytest.approx(value, rel=1e-9, abs=1e-12), name
    # At the shipped settings the HOSM/fused loop does help: 7.2 dB (see README).
    assert m["attenuation_db"] > 3


def test_each_loop_of_a_batch_is_compared_with_its_own_baseline():
    closed = case_for()
    louder = case_for("excitation.0.amplitude=0.8", "excitation.1.amplitude=0.8")
    opened = case_for("controller=none")
    res = simulate_batch([closed, louder, opened], [1, 1, 2, 2], [0, 1, 2, 0])
    ol = res.column("open_loop_output_ise")
    assert ol[0] == ol[3] == pytest.approx(baseline(closed).output_ise, rel=1e-14)
    # Twice the drive, four times the open-loop ISE (the baseline is linear in d).
    assert ol[1] == pytest.approx(4 * ol[0], rel=1e-12)
    assert res.column("attenuation_db")[2] == 0.0
    assert ol[2] == res.column("output_ise")[2]
    assert ol[2] == pytest.approx(ol[0], rel=1e-12)  # same plant and drive as `closed`


def test_a_failed_run_has_no_attenuation():
    bad = case_for("plant.state_bound=1e-4")
    res = simulate_batch([bad], [0])
    assert res.messages[0] and np.all(np.isnan(res.metrics[0]))


def test_ratio_db_edge_cases():
    got = ratio_db([1.0, 0.0, 1.0, np.nan, 100.0], [1.0, 0.0, 0.0, 1.0, 1.0])
    np.testing.assert_array_equal(got, [0.0, 0.0, np.inf, np.nan, 20.0])
    assert ratio_db(100.0, 1.0, power=20.0) == 40.0


def test_attenuation_of_scalars_and_arrays_agree():
    base = baseline(case_for())
    one = attenuation(0.01, 1.0, 0.005, [0.004, 0.006], base, open_loop=False)
    many = attenuation([0.01, 0.02], [1.0, 2.0], [0.005, 0.005], [[0.004, 0.006], [0.01, 0.01]],
                       base, open_loop=False)
    for name, value in one.items():
        assert many[name][0] == value
    assert many["attenuation_db"][1] == pytest.approx(10 * np.log10(base.output_ise / 0.02))


@pytest.mark.parametrize("db,words", [(4.7, "reduces the output ISE by 4.7 dB"),
                                      (-3.2, "INCREASES the output ISE by 3.2 dB"),
                                      (0.01, "no measurable effect"),
                                      (float("nan"), "run failed")])
def test_verdict_words(db, words):
    assert words in verdict(db)


def test_run_prints_the_verdict_and_writes_the_baseline_column(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["run", str(MAIN), "--out", str(tmp_path)], env={"COLUMNS": "120"})
    assert res.exit_code == 0, res.output
    assert "control reduces the output ISE by" in res.stdout
    import pandas as pd

    ts = pd.read_csv(tmp_path / "fused_hosm" / "timeseries.csv")
    c = case_for()
    np.testing.assert_allclose(ts["y_open_loop"], baseline(c).y, rtol=1e-9, atol=1e-15)
    metrics = pd.read_csv(tmp_path / "fused_hosm" / "metrics.csv").set_index("metric")
    assert metrics.loc["attenuation_db", "unit"] == "dB"
    assert "segment 1" in metrics.loc["segment_1_attenuation_db", "definition"]


def test_compare_adds_the_open_loop_row_and_the_attenuation_table(tmp_path):
    import json

    import pandas as pd

    runner = CliRunner()
    paper = sorted((SCENARIOS / "paper").glob("*.yaml"))
    res = runner.invoke(app, ["compare", *map(str, paper), str(SCENARIOS / "open_loop.yaml"),
                              "--out", str(tmp_path)], env={"COLUMNS": "150"})
    assert res.exit_code == 0, res.output
    assert "open loop (not in the paper)" in res.stdout
    ol = json.loads((tmp_path / "open_loop" / "metrics.json").read_text())["metrics"]
    for table in ("table4", "table5"):
        t = pd.read_csv(tmp_path / f"{table}.csv", index_col=0)
        assert list(t.index)[-1] == "open_loop" and len(t) == 4
        # The simulated open loop (our engine) against the baseline (scipy), per cell.
        for metric in ("output_ise", "output_iae", "max_abs_output"):
            assert t.loc["open_loop", metric] == pytest.approx(ol[metric], rel=1e-12)
        assert t.loc["open_loop", "max_abs_control"] == 0
    att = pd.read_csv(tmp_path / "attenuation.csv")
    assert len(att) == 6 and set(att.observer) == {"hosm", "luenberger"}
    for row in att.itertuples():
        doc = json.loads((tmp_path / row.scenario / "metrics.json").read_text())["metrics"]
        assert row.attenuation_db == pytest.approx(
            10 * np.log10(doc["open_loop_output_ise"] / doc["output_ise"]), rel=1e-12)


# --- the divergence bound: a run beyond it has diverged -----------------------------------

def open_loop_states(Phi, E, d, x0):
    """x(k), k = 0..N-1, of x(k+1) = Phi x + E d(k), by the recurrence itself (no dlsim)."""
    x = np.zeros((len(d), len(Phi)))
    x[0] = x0
    e = np.asarray(E, dtype=float).reshape(-1)
    for k in range(len(d) - 1):
        x[k + 1] = Phi @ x[k] + e * d[k]
    return x


@pytest.mark.parametrize("overrides", [
    [],  # the open loop's state peaks at 0.02 (below 1): the floor holds, bound 1e6
    ["excitation=[{kind: sine, frequency: 5.5, amplitude: 40, duration: 0.5}]"],  # 100x
    ["excitation=[{kind: sine, frequency: 5.5, amplitude: 0.4, duration: 0.5}]",
     "plant.initial_state=[3, 0, 0, 0]"],  # the initial state dominates
])
def test_the_default_bound_is_a_million_times_the_open_loops_largest_state(overrides):
    short = [] if overrides else ["excitation=[{kind: sine, frequency: 5.5, amplitude: 0.4, "
                                  "duration: 0.5}]"]
    c = case_for(*short, *overrides)
    p = c.loop.plant
    x = open_loop_states(p.Phi, p.E_d, np.asarray(c.disturbance), np.asarray(c.x0))
    expected = 1e6 * max(1.0, np.max(np.abs(x)), np.max(np.abs(c.x0)))
    assert c.state_bound is None
    np.testing.assert_allclose(c.bound, expected, rtol=1e-12)
    assert case_for(*short, *overrides, "plant.state_bound=7").bound == 7.0


def test_the_sine_bound_is_the_steady_state_amplitude_of_the_open_loop():
    from smartbeam_cli.baseline import sine_divergence_bound

    loop = case_for().loop
    p = loop.plant
    f, a = 5.3, 400.0  # near the first mode: the state's amplitude is well above 1
    N = 6000  # 60 s: the transient from rest has died out
    d = a * np.sin(2 * np.pi * f * np.arange(N) * p.tau)
    x = open_loop_states(p.Phi, p.E_d, d, np.zeros(p.n))[N // 2:]
    # The steady sine's amplitude per entry is max |x_i| over the 1000-sample period of
    # 5.3 Hz sampled at 100 Hz (its samples come within pi/1000 rad of each crest).
    steady = np.max(np.abs(x))
    assert steady > 1
    np.testing.assert_allclose(sine_divergence_bound(loop, a, f, N), 1e6 * steady, rtol=1e-5)
    # Below one state unit the floor holds: 1e6.
    assert sine_divergence_bound(loop, a * 1e-3, f, N) == 1e6


@pytest.mark.parametrize("engine", ["reference", "compiled"])
def test_a_stuck_sensor_that_makes_the_paper_loop_diverge_is_a_failed_run(engine):
    from smartbeam_cli.errors import SimulationError
    from smartbeam_cli.experiment import run

    # Sensor I stuck from 3 to 5 s: the loop's output reaches 5e10 V by 10 s (it
    # finished with finite numbers before the bound existed).
    exp = build(load_scenario(SCENARIOS / "paper" / "hosm_fused.yaml",
                              ["sensors.0.faults=[{kind: stuck, start: 3.0, duration: 2.0}]"]))
    with pytest.raises(SimulationError, match=r"exceeds the bound 1e\+06: the run diverged"):
        run(exp, 1, engine=engine)
    res = simulate_batch([case(exp)], [1, 2])
    assert np.isnan(res.metrics[:, 0]).all() and (res.failed_sample > 300).all()


# --- an unstable plant with no controller: no baseline, its own output ---------------------

UNSTABLE = {
    "name": "unstable_open", "seed": 4,
    # One mode grows (+0.05 1/s: x1.65 over 10 s), one decays; y sees both.
    "plant": {"tau": 0.01, "A": [[0.05, 0.0], [0.0, -1.0]], "B": [1.0, 1.0], "E": [1.0, 0.5],
              "C": [1.0, 1.0]},
    "sensors": [{"name": "s", "variance": 1e-4}], "fusion": {"enabled": False, "sensor": "s"},
    "observer": {"kind": "kalman"},
    "controller": {"kind": "none"},
    "excitation": [{"kind": "sine", "frequency": 2.0, "amplitude": 0.3, "duration": 10.0}],
}


@pytest.mark.parametrize("engine", ["reference", "compiled"])
def test_an_unstable_plant_without_control_has_no_baseline_and_its_own_output(engine):
    from scipy.signal import cont2discrete

    import smartbeam as sb

    r = sb.run(UNSTABLE, engine=engine)
    m = r.metrics
    # The output by scipy's ZOH of the continuous model and the recurrence, here.
    A, E, C = np.array(UNSTABLE["plant"]["A"]), np.array([[1.0], [0.5]]), np.array([[1, 1.0]])
    Phi, E_tau, *_ = cont2discrete((A, E, C, np.zeros((1, 1))), 0.01, method="zoh")
    d = 0.3 * np.sin(2 * np.pi * 2.0 * np.arange(1000) * 0.01)
    x, y = np.zeros(2), np.zeros(1000)
    for k in range(1000):
        y[k] = (C @ x)[0]
        x = Phi @ x + E_tau[:, 0] * d[k]
    np.testing.assert_allclose(r.result.y, y, rtol=0, atol=1e-10 * np.max(np.abs(y)))
    # The open loop's output is still recorded (it is this run's own: no controller).
    np.testing.assert_allclose(r.result.y_open_loop, y, rtol=0, atol=1e-10 * np.max(np.abs(y)))
    assert m["output_ise"] == pytest.approx(np.sum(y**2), rel=1e-9)
    assert m["max_abs_output"] == pytest.approx(np.max(np.abs(y)), rel=1e-9)
    assert np.max(np.abs(np.linalg.eigvals(Phi))) == pytest.approx(np.exp(0.05 * 0.01))
    # No baseline to attenuate against: every attenuation and open-loop index is NaN.
    for name in ("attenuation_db", "peak_attenuation_db", "open_loop_output_ise",
                 "open_loop_max_abs_output", "segment_0_attenuation_db"):
        assert np.isnan(m[name]), name
    assert verdict(m["attenuation_db"], np.exp(0.05 * 0.01)).startswith(
        "the open loop is unstable")


def test_a_column_or_row_matrix_is_the_same_input_or_output_vector():
    import copy

    import smartbeam as sb

    flat = sb.load(UNSTABLE).scenario.plant
    m = copy.deepcopy(UNSTABLE)
    m["plant"].update(B=[[1.0], [1.0]], E=[[1.0], [0.5]], C=[[1.0, 1.0]])  # as numpy gives
    assert sb.load(m).scenario.plant == flat
    m["plant"]["B"] = [[1.0, 0.0], [1.0, 0.0]]
    with pytest.raises(sb.ScenarioError, match=r"plant.B: must be one column or row of n "
                                               r"numbers .* got a 2 x 2 matrix"):
        sb.load(m)


def test_an_unstable_open_loops_divergence_bound_is_what_a_marginal_one_could_reach():
    """1e6 x max|E_tau| x sum_k |d(k)|, with E_tau from scipy's ZOH of the continuous model
    (the unstable plant above); and the unit circle itself is not stable."""
    from scipy.signal import cont2discrete

    import smartbeam as sb
    from smartbeam_cli.baseline import DIVERGENCE_FACTOR, divergence_bound, open_loop_stable
    from smartbeam_cli.experiment import case

    # In the given coordinates (not the canonical form), where E_tau is scipy's.
    c = case(sb.load({**UNSTABLE, "plant": {**UNSTABLE["plant"], "canonical": False}}))
    A, E = np.array(UNSTABLE["plant"]["A"]), np.array([[1.0], [0.5]])
    _, E_tau, *_ = cont2discrete((A, E, np.ones((1, 2)), np.zeros((1, 1))), 0.01, method="zoh")
    d = 0.3 * np.sin(2 * np.pi * 2.0 * np.arange(1000) * 0.01)
    expected = DIVERGENCE_FACTOR * np.max(np.abs(E_tau)) * np.sum(np.abs(d))
    assert DIVERGENCE_FACTOR == 1e6
    assert divergence_bound(c) == pytest.approx(expected, rel=1e-9)
    assert not open_loop_stable(np.diag([1.0, 0.5])) and open_loop_stable(np.diag([0.999, 0.5]))


def test_a_failed_run_has_no_open_loop_indices_and_an_unstable_baseline_none_at_all():
    """attenuation() of runs one of which failed (NaN metrics): that run's open-loop
    columns are NaN floats, the others the baseline's; from_output of an unstable open
    loop: NaN indices, one NaN per segment, not stable (values written here)."""
    from smartbeam_cli.baseline import from_output

    y = np.array([0.1, -0.2, 0.3, -0.4])
    base = from_output(y, [2, 4])
    assert (base.output_ise, base.max_abs_output) == (pytest.approx(0.3), 0.4)
    np.testing.assert_allclose(base.segment_ise, [0.05, 0.25])
    out = attenuation([0.03, np.nan], [0.5, np.nan], [0.2, np.nan], [[0.005, 0.025],
                                                                     [np.nan, np.nan]], base,
                      open_loop=False)
    for key, value in (("open_loop_output_ise", 0.3), ("open_loop_output_iae", 1.0),
                       ("open_loop_max_abs_output", 0.4)):
        assert out[key].dtype == float and out[key][0] == pytest.approx(value)
        assert np.isnan(out[key][1])
    assert out["attenuation_db"][0] == pytest.approx(10.0)  # 0.3 / 0.03
    assert out["segment_1_attenuation_db"][0] == pytest.approx(10.0)
    unstable = from_output([1.0, np.inf, 2.0], [1, 3], stable=False)
    assert unstable.stable is False and np.isnan(unstable.output_ise)
    assert unstable.segment_ise.shape == (2,) and np.isnan(unstable.segment_ise).all()
    np.testing.assert_array_equal(unstable.y, [1.0, np.nan, 2.0])


def _recurrence(Phi, E, C, d, x0):
    """y(k) = C x(k), x(k+1) = Phi x(k) + E d(k), and max_k max_i |x_i(k)|, k < N."""
    x, ys, peak = np.array(x0, dtype=float), [], 0.0
    for dk in d:
        ys.append(float(C @ x))
        peak = max(peak, float(np.max(np.abs(x))))
        x = Phi @ x + E * dk
    return np.array(ys), peak


def test_the_divergence_bound_covers_a_design_model_unlike_the_plant():
    """With a design model (the paper's printed model on the finite-element beam: other
    coordinates, other modes), the bound is 1e6 times the larger open-loop peak state of
    the two, each computed here by the plain recurrence x(k+1) = Phi x + E_d d(k); the
    drive is large enough that neither floor (1) nor plant hides the model's term. The
    stepped sine's bound likewise takes the larger steady sine of the two."""
    from smartbeam_cli.baseline import DIVERGENCE_FACTOR, divergence_bound, sine_divergence_bound

    loud = ["excitation=[{kind: sine, frequency: 5.5, amplitude: 1000.0, duration: 2.0}]"]
    c = case(build(load_scenario(SCENARIOS / "physical" / "paper_model_on_beam.yaml", loud)))
    loop = c.loop
    assert loop.model is not loop.plant

    plant, model = (_recurrence(p.Phi, p.E_d[:, 0], p.C[0], c.disturbance, np.zeros(p.n))[1]
                    for p in (loop.plant, loop.model))
    assert model > max(plant, 1.0)  # the design model's term decides
    assert divergence_bound(c) == pytest.approx(DIVERGENCE_FACTOR * model, rel=1e-9)

    def steady(p, f, a):
        z = np.exp(2j * np.pi * f * p.tau)
        return a * np.max(np.abs(np.linalg.solve(z * np.eye(p.n) - p.Phi, p.E_d[:, 0])))

    f = 5.5
    want = max(1.0, steady(loop.plant, f, 1000.0), steady(loop.model, f, 1000.0))
    assert steady(loop.model, f, 1000.0) > steady(loop.plant, f, 1000.0)
    assert sine_divergence_bound(loop, 1000.0, f, 500) == pytest.approx(
        DIVERGENCE_FACTOR * want, rel=1e-9)


def test_the_baseline_is_remembered_per_plant_and_drive_and_at_most_64_are_kept():
    """A loop run again with the same plant, drive and start reuses its baseline (the
    same object); another drive, start or plant object gets its own, and the memory
    keeps the 64 latest. A stale entry is never returned for another plant."""
    import dataclasses

    from smartbeam_cli import baseline as bl

    c = case(build(load_scenario(SCENARIOS / "paper" / "hosm_fused.yaml")))
    first = baseline(c)
    assert baseline(c) is first
    louder = dataclasses.replace(c, disturbance=2 * c.disturbance)
    assert baseline(louder) is not first
    np.testing.assert_allclose(baseline(louder).y, 2 * first.y, rtol=1e-12, atol=1e-300)
    other = dataclasses.replace(c, loop=dataclasses.replace(
        c.loop, plant=dataclasses.replace(c.loop.plant)))  # an equal plant, another object
    assert baseline(other) is not first
    for k in range(70):
        baseline(dataclasses.replace(c, disturbance=c.disturbance * (1 + k / 100)))
    assert len(bl._RECENT) <= 64
    assert baseline(c) is not first  # evicted: computed again, to the same values
    np.testing.assert_array_equal(baseline(c).y, first.y)


@pytest.mark.parametrize("N", [1, 2, 3])
def test_the_open_loop_response_of_the_shortest_drives(N):
    """One sample (which scipy's dlsim cannot simulate: its output is C x0), two and
    three, from a non-zero start, against the plain recurrence."""
    from smartbeam_cli.baseline import open_loop_response

    Phi = np.array([[0.9, 0.2], [-0.3, 0.8]])
    E, C, x0 = np.array([0.5, -1.0]), np.array([1.0, 2.0]), np.array([0.7, -0.4])
    d = np.array([1.5, -2.0, 0.25])[:N]
    y, peak = open_loop_response(Phi, E, C, d, x0)
    want_y, want_peak = _recurrence(Phi, E, C, d, x0)
    assert y.shape == (N,)
    np.testing.assert_allclose(y, want_y, rtol=1e-14, atol=1e-15)
    assert peak == pytest.approx(want_peak, rel=1e-14)


def test_an_overflowing_open_loop_says_so_without_a_warning():
    """An unstable open loop whose state overflows: no finite output, peak inf, and no
    numpy warning for the user (the run's message says what happened)."""
    import warnings

    from smartbeam_cli.baseline import open_loop_response

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        y, peak = open_loop_response(np.array([[2.0, 0.0], [0.0, 0.5]]), np.ones(2),
                                     np.ones(2), np.ones(3000), np.zeros(2))
    assert not np.all(np.isfinite(y)) and peak == np.inf
