"""A finite-element beam as the plant, and a design model other than the simulated plant.

Oracles: the loop with a design model equal to the plant (but in other coordinates) gives
the loop's numbers without one; the compiled engine (its wide form, for more than
WIDE_STATES states) meets the reference loop on a 6-mode, 3-sensor beam; the scenario's
sensors are the beam's patches.
"""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from smartbeam_cli import _kernel as K
from smartbeam_cli import batch
from smartbeam_cli.baseline import baseline
from smartbeam_cli.batch import simulate_one
from smartbeam_cli.cli import app
from smartbeam_cli.errors import DesignError, ScenarioError, SimulationError
from smartbeam_cli.experiment import build, case, run
from smartbeam_cli.scenario import load_scenario

from .test_batch import assert_metrics_agree, assert_signals_agree, reference

PAPER = "scenarios/paper/hosm_fused.yaml"
SPILLOVER = "scenarios/physical/spillover_lqg.yaml"
THREE_SENSORS = [
    'plant.patches=[{name: sensor_I, role: sensor, position: 0.01, side: bottom}, '
    '{name: sensor_II, role: sensor, position: 0.105, side: bottom}, '
    '{name: sensor_III, role: sensor, position: 0.25, side: bottom}, '
    '{name: control, role: control, position: 0.01}, '
    '{name: disturbance, role: disturbance, position: 0.375}]',
    "sensors+={name: sensor_III, variance: 2.0e-6}",
    "observer.measurement=vector", "fusion.enabled=true", "excitation.0.duration=1",
    "excitation.1.duration=1",
]


def test_a_design_model_inherits_the_plants_keys():
    loop = build(load_scenario(SPILLOVER, ["design_model={modes: 3, canonical: false}"])).loop
    assert loop.model.n == 6 and loop.plant.n == 12  # the plant's beam, three modes
    with pytest.raises(DesignError) as err:  # a matrices plant has no modes
        build(load_scenario(PAPER, ["design_model={modes: 3}"]))
    assert err.value.key == "design_model" and "belong to model: beam" in err.value.reason


def test_a_design_model_equal_to_the_plant_changes_no_number_but_the_state_error():
    # The plant is then simulated in its own coordinates and the observer designed in
    # the canonical ones: the same loop, written differently.
    plain = build(load_scenario(PAPER))
    split = build(load_scenario(PAPER, ["design_model={canonical: true}"]))
    assert split.loop.design is not None
    assert not np.allclose(split.loop.plant.Phi, split.loop.design.Phi)
    for engine in ("reference", "compiled"):
        r1, m1 = run(plain, engine=engine)
        r2, m2 = run(split, engine=engine)
        np.testing.assert_allclose(r2.u, r1.u, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(r2.y, r1.y, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(r2.x_hat, r1.x_hat, rtol=1e-7, atol=1e-12)
        assert np.isnan(m2["state_error_rms"]) and np.isfinite(m1["state_error_rms"])
        for name, value in m1.items():
            if name != "state_error_rms":
                assert m2[name] == pytest.approx(value, rel=1e-6, abs=1e-12), name


def test_compiled_meets_reference_on_a_six_mode_beam_with_three_sensors():
    c = case(build(load_scenario(SPILLOVER, [*THREE_SENSORS, "design_model.modes=3"])))
    assert c.loop.plant.n == 12 and c.loop.model.n == 6 and len(c.loop.sensors) == 3
    assert 12 > K.WIDE_STATES  # this shape runs through the wide (looped) kernel
    ref, fast = reference(c, 5), simulate_one(c, 5)
    assert ref.x.shape == fast.x.shape == (200, 12) and fast.x_hat.shape == (200, 6)
    assert_signals_agree(ref, fast)
    from smartbeam_cli.metrics import compute_metrics

    assert_metrics_agree(compute_metrics(ref), compute_metrics(fast))


def test_the_wide_kernel_gives_the_unrolled_kernels_numbers(monkeypatch):
    c = case(build(load_scenario(PAPER, ["excitation.0.duration=1", "excitation.1.duration=1"])))
    monkeypatch.setattr(batch, "UNROLL_WORK", 0)
    unrolled = simulate_one(c, 3)
    K.kernel.cache_clear()
    monkeypatch.setattr(K, "WIDE_STATES", 0)
    try:
        wide = simulate_one(c, 3)
    finally:
        K.kernel.cache_clear()
    assert_signals_agree(unrolled, wide, rtol=0)


def test_sensors_are_the_beams_patches():
    sc = load_scenario(SPILLOVER)
    loop = build(sc).loop
    assert loop.plant.n == 12 and loop.model.n == 4
    # Different places, different rows: sensor I (root) and II (105 mm) differ.
    assert not np.allclose(loop.sensors.rows[0], loop.sensors.rows[1])
    with pytest.raises(DesignError) as err:
        build(load_scenario(SPILLOVER, ["sensors.1.name=sensor_X"]))
    assert err.value.key == "sensors.1.name" and "sensor patches are" in err.value.reason
    with pytest.raises(DesignError) as err:
        build(load_scenario(SPILLOVER, ["sensors.0.row=[1, 0, 0, 0]"]))
    assert err.value.key == "sensors.0.row"


@pytest.mark.parametrize("overrides, key, reason", [
    (["fusion.enabled=true"], "fusion.enabled", "same output row"),
    (["plant.modes=21"], "plant.modes", "less than or equal to 20"),
    (["plant.A=[[1]]", "plant.B=[1]", "plant.E=[1]", "plant.C=[1]"], "plant",
     "model: beam builds A, B, E, C"),
    (["design_model.tau=0.02"], "design_model", "differs from the plant's"),
    (["plant.output=sensor_Z"], "plant.output", "no sensor patch named 'sensor_Z'"),
    (["plant.patches=[{name: c, role: control, position: 0.6}]"], "plant.patches.0.position",
     "must lie on the beam"),
    (["plant.damping=[1.5]"], "plant.damping.0", "less than 1"),
    (["design_model={model: matrices, modes: 3}"], "design_model", "modes belong to model: beam"),
    (["design_model.initial_state=[0.1, 0, 0, 0]"], "design_model",
     "initial_state belong to the simulated plant"),
    (["plant.output=''"], "plant.output", "at least 1 character"),
])
def test_bad_beam_input_names_the_key(overrides, key, reason):
    with pytest.raises((DesignError, ScenarioError)) as err:
        build(load_scenario(SPILLOVER, overrides), source="s.yaml")
    assert key in err.value.one_line() and reason in err.value.one_line()


def test_model_command_reports_frequencies_and_the_papers(tmp_path):
    r = CliRunner().invoke(app, ["model", SPILLOVER, "--json", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output)
    plant = doc["plant"]
    assert len(plant["frequencies_hz"]) == 6 and plant["frequencies_hz"][0] == pytest.approx(
        4.506, abs=1e-3)
    first = plant["paper"][0]
    assert first["paper_hz"] == 5.5
    assert first["difference_hz"] == pytest.approx(plant["frequencies_hz"][0] - 5.5)
    assert set(plant["sensor_gains"]) == {"sensor_I", "sensor_II"}
    assert len(doc["design_model"]["frequencies_hz"]) == 2
    assert {"model.json", "modes.png", "modes.svg"} <= {
        p.name for p in (tmp_path / "spillover_lqg").iterdir()}
    # A bare beam: modal analysis only, the analytic cantilever's 4.09 Hz, and no
    # comparison with the paper's patched beam.
    r = CliRunner().invoke(app, ["model", SPILLOVER, "--set", "plant.patches=[]", "--json"])
    assert r.exit_code == 0, r.output
    bare = json.loads(r.output)["plant"]
    assert bare["frequencies_hz"][0] == pytest.approx(4.0907, abs=1e-4)
    assert "paper" not in bare and "sensor_gains" not in bare
    # More modes than the mesh has degrees of freedom: refused, as a run refuses them.
    r = CliRunner().invoke(app, ["model", SPILLOVER, "--set", "plant.elements=1",
                                 "--set", "plant.modes=20"])
    assert r.exit_code == 2 and "plant.modes: must lie in 1.." in r.output
    # The paper's printed model: 5.54 and 30.39 Hz from the eigenvalues of its A.
    r = CliRunner().invoke(app, ["model", PAPER, "--json"])
    freqs = json.loads(r.output)["plant"]["frequencies_hz"]
    assert freqs == pytest.approx([5.541, 30.389], abs=1e-3)


UNCERTAIN = "scenarios/physical/uncertain_beam.yaml"


def test_uncertainty_draws_are_reproducible_per_seed_and_lognormal():
    from smartbeam_cli.experiment import uncertainty_draw

    p = load_scenario(UNCERTAIN, ["plant.uncertainty.frequency=0.05"]).plant
    a, b, c = uncertainty_draw(p, 3), uncertainty_draw(p, 3), uncertainty_draw(p, 4)
    np.testing.assert_array_equal(a["frequency"], b["frequency"])
    assert not np.allclose(a["frequency"], c["frequency"])
    f = np.array([uncertainty_draw(p, s)["frequency"] for s in range(3000)]).ravel()
    # Lognormal with mean 1 and standard deviation 0.05 (standard errors 0.0007, 0.0005).
    assert f.mean() == pytest.approx(1.0, abs=0.003) and f.std() == pytest.approx(0.05, abs=0.002)
    assert f.min() > 0
    # A deviation of 0 draws exactly 1, and moves no other draw.
    q = load_scenario(UNCERTAIN, ["plant.uncertainty.frequency=0.05",
                                  "plant.uncertainty.damping=0"]).plant
    np.testing.assert_array_equal(uncertainty_draw(q, 3)["damping"], 1.0)
    np.testing.assert_array_equal(uncertainty_draw(q, 3)["frequency"], a["frequency"])


def test_an_uncertain_plant_keeps_the_nominal_design_and_the_sensor_noise():
    from smartbeam_cli.experiment import realisation

    nominal = build(load_scenario(UNCERTAIN, ["plant.uncertainty=null",
                                              "design_model={}"]))
    uncertain = build(load_scenario(UNCERTAIN))
    # The design is the nominal beam's, whatever the realisation.
    np.testing.assert_array_equal(uncertain.loop.design.Phi, nominal.loop.design.Phi)
    r0, m0 = run(nominal, seed=3, engine="reference")
    r1, m1 = run(uncertain, seed=3, engine="reference")
    drawn = realisation(uncertain, 3)
    assert not np.allclose(drawn.loop.plant.Phi, nominal.loop.plant.Phi)
    # The sensor noise is the same stream with or without the plant's draw.
    noise0 = r0.z - r0.x @ nominal.loop.sensors.rows.T
    noise1 = r1.z - r1.x @ drawn.loop.sensors.rows.T
    np.testing.assert_allclose(noise1, noise0, rtol=0, atol=1e-12)
    assert m1["output_ise"] != m0["output_ise"]
    # Zero deviations: the nominal loop's numbers.
    zero = build(load_scenario(UNCERTAIN, ["plant.uncertainty={}"]))
    _, mz = run(zero, seed=3, engine="reference")
    assert mz["output_ise"] == pytest.approx(m0["output_ise"], rel=1e-9)


def test_a_sweep_draws_each_seeds_plant_and_records_it(tmp_path):
    from smartbeam_cli.experiment import uncertainty_draw
    from smartbeam_cli.sweep import plan_sweep, simulate_points

    plan = plan_sweep(UNCERTAIN, ["plant.uncertainty.frequency=0,0.03"], n_seeds=2)
    table = simulate_points(plan.source, plan.raw, plan.text,
                            [plan.point_overrides(pt) for pt in plan.points],
                            list(range(len(plan.points))), plan.seeds)
    assert len(table) == 4 and (table.status == "ok").all()
    certain, drawn = table[table.point == 0], table[table.point == 1]
    assert drawn.plant_frequency_scale_1.nunique() == 2
    np.testing.assert_array_equal(certain.plant_frequency_scale_1, 1.0)
    # Each row is the compiled run of that seed's plant: the reference loop agrees.
    sc = load_scenario(UNCERTAIN, ["plant.uncertainty.frequency=0.03"])
    for _, row in drawn.iterrows():
        seed = int(row.seed)
        assert row.plant_frequency_scale_1 == uncertainty_draw(sc.plant, seed)["frequency"][0]
        _, m = run(build(sc), seed=seed, engine="reference")
        assert row.output_ise == pytest.approx(m["output_ise"], rel=1e-9)


def test_the_analytic_frf_of_a_loop_designed_on_another_model_is_the_stepped_sines():
    from smartbeam_cli import frf

    c = frf.without_noise(case(build(load_scenario(SPILLOVER, [
        "plant.modes=2", "design_model={damping: [0.05, 0.01], canonical: true}"]))))
    # The observer's rows (design model, canonical) are not the plant's (modal): the
    # closed loop must read the plant through the plant's rows.
    assert not np.allclose(c.loop.observer_input.row, c.loop.sensors.rows[0])
    hz = np.array([3.0, 4.53, 10.0, 24.68, 30.0])
    got, want = frf.stepped_sine(c, hz, 0.4), frf.analytic(c, hz)
    assert np.max(np.abs(got.magnitude_db - want.magnitude_db)) < 0.01
    assert np.max(np.degrees(np.abs(np.angle(got.response / want.response)))) < 0.05


def test_a_diverging_run_is_a_failed_sweep_row_as_it_is_a_failed_run():
    from smartbeam_cli.experiment import simulate_experiments

    # Spillover at 2400x the control authority: y passes 1e154 V within 20 s. The run
    # has diverged once a state passes 1e6 times the open loop's largest (or 1e6: the
    # open loop's state stays below 2e-4 here): a failed row, NaN metrics, the reason.
    e = build(load_scenario(SPILLOVER, ["controller.r=4e-7", "excitation.1.duration=15"]))
    c = case(e)
    assert baseline(c).peak_state < 1 and c.bound == 1e6
    res = simulate_experiments([e], [1])
    assert np.isnan(res.metrics[0, res.names.index("output_ise")])
    assert "exceeds the bound 1e+06: the run diverged" in res.messages[0]
    with pytest.raises(SimulationError, match="the run diverged"):
        run(e, 1, engine="compiled")


def test_run_many_records_each_realisations_draw():
    from smartbeam_cli import run_many
    from smartbeam_cli.experiment import uncertainty_draw

    table = run_many(UNCERTAIN, seeds=[3, 4], overrides=["excitation.0.duration=1",
                                                         "excitation.1.duration=1"])
    p = load_scenario(UNCERTAIN).plant
    for _, row in table.iterrows():
        draw = uncertainty_draw(p, int(row.seed))
        assert row.plant_frequency_scale_2 == draw["frequency"][1]
        assert row.plant_sensor_gain_scale_sensor_II_1 == draw["sensor_gain"]["sensor_II"][0]
    assert table.output_ise.nunique() == 2


def test_the_api_refuses_a_negative_seed_in_one_line():
    from smartbeam_cli import run as api_run

    with pytest.raises(ScenarioError, match=r"seed: must be an integer in \[0, 2\^64\)"):
        api_run(UNCERTAIN, seed=-1)


def test_reproduce_runs_the_physical_scenarios_on_the_tables_realisations(tmp_path):
    from smartbeam_cli.report import write_reproduction
    from smartbeam_cli.reproduce import physical_table, run_study

    root = Path(__file__).resolve().parents[1] / "scenarios"
    calls = []
    st = run_study(root / "paper", root / "open_loop.yaml", n_seeds=3, noise_seeds=2,
                   noise_scales=(1.0,), physical=root / "physical", physical_seeds=2,
                   progress=lambda *a: calls.append(a[0]))
    assert "physical beam: each scenario x 2 realisations" in calls
    assert st.physical_seeds == st.seeds[:2]
    table = physical_table(st).set_index("scenario")
    assert set(table.index) >= {"spillover_lqg", "uncertain_beam", "paper_model_on_beam"}
    assert table.loc["uncertain_beam", "design_model"] == "the nominal plant"
    assert table.loc["spillover_lqg", "design_model"] == "beam, 2 modes"
    # Each row is its scenario's own runs: the reference loop, seed by seed, agrees.
    sc = load_scenario(SPILLOVER)
    for r, seed in enumerate(st.physical_seeds):
        _, m = run(build(sc), seed=seed, engine="reference")
        assert st.physical["spillover_lqg"]["output_ise"][r] == pytest.approx(
            m["output_ise"], rel=1e-9)
    names = write_reproduction(st, tmp_path / "r", "cmd", with_figures=False)
    assert "physical.csv" in names
    assert "## The physical beam" in (tmp_path / "r" / "REPORT.md").read_text()


def test_an_uncertain_beams_realisation_is_the_documented_draw_and_not_the_noises():
    """The multipliers recomputed here from the documented stream ([seed, "unce"]: the four
    ASCII bytes 0x756E6365) and formula (lognormal, mean 1: exp(s z - s^2/2), s^2 =
    log(1 + sigma^2); frequency, then damping, one per mode), against the simulated
    plant's own modes (its discrete poles mapped back to s), and the sensor noise of the
    uncertain run the one the seed gives without uncertainty."""
    from smartbeam_cli.experiment import realisation

    seed = 11
    e = build(load_scenario(UNCERTAIN))
    u = e.scenario.plant.uncertainty
    rng = np.random.default_rng([seed, int.from_bytes(b"unce", "big")])

    def factors(sigma, n=2):
        s2 = np.log(1 + sigma**2)
        return np.exp(np.sqrt(s2) * rng.standard_normal(n) - s2 / 2)

    f_scale, z_scale = factors(u.frequency), factors(u.damping)

    def modes(plant):
        s = np.log(np.linalg.eigvals(plant.Phi).astype(complex)) / plant.tau
        s = s[s.imag > 0]
        s = s[np.argsort(np.abs(s))]
        return np.abs(s), -s.real / np.abs(s)  # natural frequency (rad/s), damping ratio

    w0, z0 = modes(e.loop.plant)
    w1, z1 = modes(realisation(e, seed).loop.plant)
    np.testing.assert_allclose(w1 / w0, f_scale, rtol=1e-9)
    np.testing.assert_allclose(z1 / z0, z_scale, rtol=1e-8)
    assert np.all(np.abs(f_scale - 1) > 1e-4)  # a real draw, not the nominal beam
    # The noise stream does not depend on the plant's draw.
    r = run(e, seed, engine="reference")[0]
    rows = realisation(e, seed).loop.sensors.rows
    std = np.sqrt([s.variance for s in e.scenario.sensors])
    noise = np.random.default_rng(seed).standard_normal((len(r.t) + 1, len(std)))[:-1] * std
    np.testing.assert_allclose(r.z - r.x @ rows.T, noise, rtol=0, atol=1e-12)
