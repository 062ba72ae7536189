"""The smartbeam command: happy paths, outputs, and bad input."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from smartbeam_cli.atomic import MANIFEST
from smartbeam_cli.cli import app
from smartbeam_cli.scenario import dump_scenario, load_scenario, scenario_from_dict
from tests.conftest import SCENARIOS

runner = CliRunner()
MAIN = SCENARIOS / "fused_hosm.yaml"
PAPER = sorted((SCENARIOS / "paper").glob("*.yaml"))


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args], env={"COLUMNS": "120"})


def scenario_file(tmp_path, edit=None, text=None, name="case.yaml"):
    raw = yaml.safe_load(MAIN.read_text())
    if edit:
        edit(raw)
    path = tmp_path / name
    path.write_text(text if text is not None else yaml.safe_dump(raw))
    return path


def test_run_writes_the_three_files(tmp_path):
    out = tmp_path / "out"
    res = invoke("run", MAIN, "--out", out)
    assert res.exit_code == 0, res.output
    folder = out / "fused_hosm"
    assert sorted(p.name for p in folder.iterdir()) == [MANIFEST, "metrics.csv", "metrics.json",
                                                          "timeseries.csv"]
    doc = json.loads((folder / "metrics.json").read_text())
    assert doc["observer"] == "hosm" and doc["observer_input"] == "fused"
    assert doc["seed"] == 1
    ts = pd.read_csv(folder / "timeseries.csv")
    assert len(ts) == 1000
    for col in ["t", "d", "y", "u", "s", "yhat", "dhat", "x1", "xhat4", "z_sensor_I",
                "z_sensor_II", "z_fused"]:
        assert col in ts.columns
    # The table is computed from the time series it was written with.
    assert doc["metrics"]["output_ise"] == pytest.approx(float(np.sum(ts["y"] ** 2)), rel=1e-8)
    csv = pd.read_csv(folder / "metrics.csv")
    assert csv.set_index("metric").loc["max_abs_control", "value"] == pytest.approx(
        doc["metrics"]["max_abs_control"])


def test_run_is_deterministic_and_seed_matters(tmp_path):
    a = invoke("run", MAIN, "--out", tmp_path / "a", "--json")
    b = invoke("run", MAIN, "--out", tmp_path / "b", "--json")
    c = invoke("run", MAIN, "--out", tmp_path / "c", "--json", "--seed", "2")
    assert a.exit_code == b.exit_code == c.exit_code == 0
    assert json.loads(a.stdout) == json.loads(b.stdout)
    assert json.loads(a.stdout)["metrics"] != json.loads(c.stdout)["metrics"]
    ta = (tmp_path / "a" / "fused_hosm" / "timeseries.csv").read_bytes()
    tb = (tmp_path / "b" / "fused_hosm" / "timeseries.csv").read_bytes()
    assert ta == tb


def test_set_overrides_reach_the_run(tmp_path):
    # The paper's stated covariances are 10^3.5 x the shipped ones. The innovation
    # c xhat-(k) - y_meas(k) holds the fused measurement's noise (variance
    # 1 / (1/R_I + 1/R_II) = 1/120 V^2, Eq. 14), independent of the prior, so its ISE is
    # at least N / 120 (0.9 N / 120 allows the sample's spread, ~5 % at N = 1000); in a
    # noise-dominated loop every error grows with the noise: the innovation ISE by
    # 10^3.5 = 3162 within a factor 2 (measured 3023; the HOSM's |e|^(1/2) term is not
    # linear, so no tighter claim).
    res = invoke("run", MAIN, "--out", tmp_path, "--json",
                 "--set", "sensors.0.variance=1e-2", "--set", "sensors.1.variance=5e-2",
                 "--set", "observer.lam=10")
    assert res.exit_code == 0, res.output
    loud = json.loads(res.stdout)
    assert loud["overrides"] == ["sensors.0.variance=1e-2", "sensors.1.variance=5e-2",
                                 "observer.lam=10"]
    loud = loud["metrics"]
    quiet = json.loads(invoke("run", MAIN, "--out", tmp_path / "x", "--json",
                              "--set", "observer.lam=10").stdout)["metrics"]
    ratio = loud["innovation_ise"] / quiet["innovation_ise"]
    assert 10**3.5 / 2 < ratio < 10**3.5 * 2
    assert loud["innovation_ise"] > 0.9 * loud["n_samples"] / 120
    assert quiet["observer_ise"] < loud["observer_ise"] / 10**3


def test_open_loop_scenario(tmp_path):
    import scipy.signal

    from smartbeam_cli.plant import paper_beam

    res = invoke("run", SCENARIOS / "open_loop.yaml", "--out", tmp_path, "--json")
    assert res.exit_code == 0, res.output
    m = json.loads(res.stdout)["metrics"]
    assert m["max_abs_control"] == 0.0
    # The exact response: the paper's continuous model (Eq. 1) discretised by scipy (ZOH,
    # 0.01 s) in its own coordinates, driven by 0.4 sin(2 pi f k tau) for 500 samples at
    # 5.5 Hz then 500 at 30.4 Hz (each restarting at phase 0).
    beam = paper_beam()
    Ad, Ed, Cd, _, _ = scipy.signal.cont2discrete((beam.A, beam.E, beam.C, np.zeros((1, 1))),
                                                  0.01, method="zoh")
    k = np.arange(500)
    d = np.concatenate([0.4 * np.sin(2 * np.pi * f * k * 0.01) for f in (5.5, 30.4)])
    _, y, _ = scipy.signal.dlsim((Ad, Ed, Cd, np.zeros((1, 1)), 0.01), d)
    y = y[:, 0]
    assert m["max_abs_output"] == pytest.approx(np.max(np.abs(y)), rel=1e-9)
    assert m["output_ise"] == pytest.approx(np.sum(y**2), rel=1e-9)
    # It is reached in the 30.4 Hz segment, below the steady-state amplitude
    # 0.4 |H(e^{j w tau})| = 0.01314 V (H = C (zI - Phi)^-1 E), which the transient of
    # the first mode (|z| = 0.996, not decayed after 5 s) and the sampling (the crest
    # is not a sample) keep it under.
    H = (Cd @ np.linalg.solve(np.exp(2j * np.pi * 30.4 * 0.01) * np.eye(4) - Ad, Ed))[0, 0]
    assert 0.4 * abs(H) == pytest.approx(0.01314, abs=5e-6)
    assert np.argmax(np.abs(y)) >= 500 and m["max_abs_output"] < 0.4 * abs(H)


def test_compare_writes_paper_tables(tmp_path):
    res = invoke("compare", *PAPER, "--out", tmp_path)
    assert res.exit_code == 0, res.output
    t3 = pd.read_csv(tmp_path / "table3.csv", index_col=0)
    assert list(t3.index) == ["sensor_I", "sensor_II", "fused"]
    assert list(t3.columns) == ["hosm_observer_ise", "hosm_observer_iae",
                                "luenberger_observer_ise", "luenberger_observer_iae"]
    for name in ("table4", "table5"):
        t = pd.read_csv(tmp_path / f"{name}.csv", index_col=0)
        assert list(t.columns) == ["output_ise", "output_iae", "max_abs_output",
                                   "max_abs_control"]
        assert t.shape == (4, 4) and list(t.index)[-1] == "open_loop"
        j = json.loads((tmp_path / f"{name}.json").read_text())
        assert j["fused"]["output_ise"] == pytest.approx(t.loc["fused", "output_ise"])
    long = pd.read_csv(tmp_path / "metrics_long.csv")
    assert set(long["scenario"]) == {p.stem for p in PAPER}
    # Table cells are the per-scenario metrics, not computed on the side.
    one = json.loads((tmp_path / "hosm_fused" / "metrics.json").read_text())
    assert t3.loc["fused", "hosm_observer_ise"] == pytest.approx(one["metrics"]["observer_ise"])
    assert "Table 3" in res.stdout and "Table 5" in res.stdout


def test_compare_refuses_two_scenarios_for_one_cell(tmp_path):
    # Same name: refused before anything runs (the second would replace the first's folder).
    res = invoke("compare", PAPER[0], PAPER[0], "--out", tmp_path / "a")
    assert res.exit_code == 2 and "are both named" in res.stderr
    assert not (tmp_path / "a").exists()
    other = scenario_file(tmp_path, lambda r: r.update(name="other_name"),
                          text=PAPER[0].read_text().replace("name: ", "name: other_", 1))
    res = invoke("compare", PAPER[0], other, "--out", tmp_path / "b")
    assert res.exit_code == 2
    assert "both fill" in res.stderr


def test_compare_refuses_a_name_that_is_one_of_its_tables(tmp_path):
    bad = scenario_file(tmp_path, text=MAIN.read_text().replace("name: fused_hosm",
                                                                "name: table3.csv"))
    res = invoke("compare", bad, "--out", tmp_path / "o")
    assert res.exit_code == 2 and "one of the table files" in res.stderr
    assert not (tmp_path / "o").exists()


def test_design_json_reports_every_block():
    res = invoke("design", MAIN, "--json")
    assert res.exit_code == 0, res.output
    rep = json.loads(res.stdout)
    assert set(rep) >= {"plant", "observer", "controller", "checks", "observer_input"}
    assert len(rep["plant"]["Phi_tau"]) == 4
    assert len(rep["observer"]["Gl"]) == 4 and len(rep["controller"]["F"]) == 4
    assert all(c["passed"] for c in rep["checks"])
    v = [s["variance"] for s in yaml.safe_load(MAIN.read_text())["sensors"]]
    assert rep["observer_input"]["variance"] == pytest.approx(1 / (1 / v[0] + 1 / v[1]))  # Eq. 14


def test_design_human_output():
    res = invoke("design", MAIN)
    assert res.exit_code == 0
    for word in ("Phi_tau", "Gamma_tau", "Gl", "Gn", "closed_loop_eigenvalues", "checks"):
        assert word in res.stdout


def test_soft_check_warns_but_runs(tmp_path):
    path = scenario_file(tmp_path, lambda r: r["excitation"][1].update(amplitude=2.0))
    res = invoke("run", path, "--out", tmp_path / "o")
    assert res.exit_code == 0
    assert "warning" in res.stderr and "Eq. 11" in res.stderr


# ---------------------------------------------------------------- bad input


def _set(path, value):
    def edit(raw):
        node = raw
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
    return edit


BAD = [
    ("unknown-key", lambda r: r["observer"].update(lamda=3), None, "observer.lamda",
     "unknown key"),
    ("wrong-type", _set(["observer", "W"], "four"), None, "observer.W", "number"),
    ("negative-variance", _set(["sensors", 0, "variance"], -0.01), None, "sensors.0.variance",
     "greater than 0"),
    ("empty-schedule", _set(["excitation"], []), None, "excitation", "at least 1"),
    ("missing-key", lambda r: r.pop("seed"), None, "seed", "missing"),
    ("unknown-observer", _set(["observer", "kind"], "particle"), None, "observer", "particle"),
    ("fusion-off-unknown-sensor", _set(["fusion"], {"enabled": False, "sensor": "III"}), None,
     "fusion", "no sensor named"),
    ("malformed-yaml", None, "name: [unclosed\n", "line", "malformed YAML"),
    ("not-a-mapping", None, "- just\n- a list\n", "", "mapping"),
    ("not-utf8", None, b"name: caf\xe9\n", "", "UTF-8"),
    ("unstable-design", _set(["controller", "c"], [0.0, 0.0, 0.0, 1.0]), None, "controller.c",
     "unstable design"),
    ("q_tau-too-big", _set(["controller", "q_tau"], 1.5), None, "controller.q_tau",
     "1 - q_tau"),
    ("poles-outside", _set(["observer"], {"kind": "luenberger", "poles": [0.3, 0.8, -0.3, 1.1]}),
     None, "observer.poles", "unit circle"),
    ("A22s-unstable", _set(["observer", "A22s"], 1.5), None, "observer.A22s", "unit circle"),
    ("nyquist", _set(["excitation", 0, "frequency"], 60.0), None, "excitation.0.frequency",
     "Nyquist"),
    ("plant-partial", _set(["plant", "A"], [[0, 1], [-1, 0]]), None, "plant",
     "all of A, B, E, C"),
    ("feedforward-estimated-conventional",
     lambda r: (r.update(observer={"kind": "luenberger", "poles": [0.3, 0.8, -0.3, -0.8]}),
                r["controller"].update(feedforward="estimated")), None,
     "controller.feedforward", "no disturbance estimate"),
]


@pytest.mark.parametrize("command", ["run", "design"])
@pytest.mark.parametrize("case,edit,text,key,reason", BAD, ids=[b[0] for b in BAD])
def test_bad_input_gets_one_line_and_exit_2(tmp_path, command, case, edit, text, key, reason):
    if isinstance(text, bytes):
        path = tmp_path / "case.yaml"
        path.write_bytes(text)
    else:
        path = scenario_file(tmp_path, edit, text)
    out = tmp_path / "out"
    args = [command, path] + (["--out", out] if command == "run" else [])
    res = invoke(*args)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert str(path) in lines[0] and key in lines[0] and reason in lines[0], lines[0]
    assert "Traceback" not in res.output
    assert not out.exists()


def test_missing_file(tmp_path):
    res = invoke("run", tmp_path / "nope.yaml", "--out", tmp_path / "o")
    assert res.exit_code == 2
    assert "nope.yaml: no such file" in res.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("item,reason", [
    ("observer", "KEY.PATH=VALUE"),
    ("sensors.7.variance=1", "out of range"),
    ("sensors.x.variance=1", "list index"),
    ("observer.lam=[1", "not valid YAML"),
    ("seed.deeper=1", "not a mapping"),
])
def test_bad_overrides(tmp_path, item, reason):
    res = invoke("run", MAIN, "--out", tmp_path / "o", "--set", item)
    assert res.exit_code == 2
    assert reason in res.stderr
    assert not (tmp_path / "o").exists()


def test_override_to_unknown_key_is_an_error(tmp_path):
    res = invoke("run", MAIN, "--out", tmp_path / "o", "--set", "observer.gain=3")
    assert res.exit_code == 2 and "observer.gain (from --set): unknown key" in res.stderr


def test_failed_run_keeps_the_previous_results(tmp_path):
    out = tmp_path / "out"
    assert invoke("run", MAIN, "--out", out).exit_code == 0
    before = (out / "fused_hosm" / "metrics.json").read_bytes()
    bad = invoke("run", MAIN, "--out", out, "--set", "observer.A22s=2")
    assert bad.exit_code == 2
    assert (out / "fused_hosm" / "metrics.json").read_bytes() == before
    assert [p.name for p in out.iterdir()] == ["fused_hosm"]  # no temporary leftovers


# ---------------------------------------------------------------- scenarios


@pytest.mark.parametrize("path", [MAIN, SCENARIOS / "open_loop.yaml", *PAPER],
                         ids=lambda p: Path(p).stem)
def test_shipped_scenarios_round_trip(path):
    sc = load_scenario(path)
    assert sc.name == Path(path).stem
    again = scenario_from_dict(yaml.safe_load(dump_scenario(sc)))
    assert again == sc


def test_paper_scenarios_differ_only_in_observer_and_input():
    scs = [load_scenario(p) for p in PAPER]
    keys = {(s.observer.kind, "fused" if s.fusion.enabled else s.fusion.sensor) for s in scs}
    assert len(keys) == 6
    for s in scs:
        assert s.plant == scs[0].plant and s.sensors == scs[0].sensors
        assert s.controller == scs[0].controller and s.excitation == scs[0].excitation


def test_version():
    res = invoke("--version")
    assert res.exit_code == 0 and "smartbeam" in res.stdout


def test_custom_second_order_plant_with_complex_poles(tmp_path):
    # A lightly damped 2-state oscillator: any n works, and complex poles are accepted.
    def edit(raw):
        raw["plant"].update(A=[[0.0, 1.0], [-400.0, -0.8]], B=[0.0, 1.0], E=[0.0, 0.5],
                            C=[1.0, 0.0])
        raw["observer"] = {"kind": "luenberger", "poles": ["0.5+0.2j", "0.5-0.2j"]}
        raw["controller"]["c"] = [1.0, 0.5]  # sliding eigenvalue 0.315 in canonical form
        raw["excitation"] = [{"kind": "sine", "frequency": 3.0, "amplitude": 1.0,
                              "duration": 1.0}]
    path = scenario_file(tmp_path, edit)
    rep = json.loads(invoke("design", path, "--json").stdout)
    eig = np.sort_complex([complex(*e) if isinstance(e, list) else complex(e)
                           for e in rep["observer"]["error_eigenvalues"]])
    np.testing.assert_allclose(eig, [0.5 - 0.2j, 0.5 + 0.2j], atol=1e-9)
    res = invoke("run", path, "--out", tmp_path / "o", "--json")
    assert res.exit_code == 0, res.output
    ts = pd.read_csv(tmp_path / "o" / "fused_hosm" / "timeseries.csv")
    assert "x2" in ts.columns and "x3" not in ts.columns and len(ts) == 100


def test_controller_none_shorthand_runs_open_loop(tmp_path):
    res = invoke("run", MAIN, "--out", tmp_path, "--json", "--set", "controller=none")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["metrics"]["max_abs_control"] == 0.0


# ---------------------------------------------------------------- validate, schema, locations


def test_validate_reports_each_file(tmp_path):
    bad = scenario_file(tmp_path, lambda r: r["observer"].update(lamda=3), name="bad.yaml")
    res = invoke("validate", MAIN, bad, *PAPER)
    assert res.exit_code == 2
    assert f"ok: {MAIN}" in res.stdout and res.stdout.count("ok: ") == 1 + len(PAPER)
    assert "bad.yaml" in res.stderr and "did you mean 'lam'?" in res.stderr
    assert invoke("validate", MAIN).exit_code == 0


def test_errors_give_yaml_line_and_column(tmp_path):
    text = MAIN.read_text().replace("  W: 4\n", "  W: four\n").replace("lam: 14", "lamda: 14")
    path = tmp_path / "typo.yaml"
    path.write_text(text)
    lines = text.splitlines()
    w_line = next(i for i, line in enumerate(lines) if line.startswith("  W: four")) + 1
    lam_line = next(i for i, line in enumerate(lines) if line.startswith("  lamda:")) + 1
    res = invoke("validate", path)
    assert res.exit_code == 2
    msg = res.stderr
    # Every error at once, each with its place in the file.
    assert f"observer.W (line {w_line}, column 3)" in msg
    assert f"observer.lamda (line {lam_line}, column 3): unknown key (did you mean 'lam'?)" in msg
    assert "observer.lam: required key is missing" in msg or "observer.lam (line" in msg


def test_override_errors_say_they_come_from_set(tmp_path):
    res = invoke("run", MAIN, "--out", tmp_path / "o", "--set", "observer.W=-1")
    assert res.exit_code == 2
    assert "observer.W (from --set): Input should be greater than 0" in res.stderr


def test_schema_is_strict_json_schema():
    res = invoke("schema")
    assert res.exit_code == 0
    schema = json.loads(res.stdout)
    assert schema["additionalProperties"] is False
    assert {"name", "seed", "plant", "sensors", "fusion", "observer", "controller",
            "excitation"} <= set(schema["required"])
    assert schema["$defs"]["HOSMSpec"]["additionalProperties"] is False


# ---------------------------------------------------------------- faults, provenance


def test_state_bound_stops_the_run_naming_sample_and_block(tmp_path):
    out = tmp_path / "o"
    res = invoke("run", MAIN, "--out", out, "--set", "plant.state_bound=1e-3")
    assert res.exit_code == 1  # a run that fails on good input
    line = res.stderr.strip()
    assert len(line.splitlines()) == 1
    assert str(MAIN) in line and "sample " in line and "t = " in line
    assert "plant.state_bound" in line and ("plant" in line or "observer" in line)
    assert not out.exists()


def test_engine_names_a_non_finite_block(plant):
    from smartbeam_cli.engine import simulate
    from smartbeam_cli.errors import SimulationError
    from tests.test_engine import paper_loop

    d = np.zeros(50)
    d[10] = np.inf
    with pytest.raises(SimulationError, match=r"sample 10 \(t = 0.1 s\): plant \(state\)"):
        simulate(paper_loop(plant), d, np.random.default_rng(0))


def test_compare_goes_on_after_a_failed_scenario_and_keeps_the_complete_tables(tmp_path):
    bad = scenario_file(tmp_path, lambda r: (r.update(name="diverges"),
                                             r["plant"].update(state_bound=1e-3)),
                        name="diverges.yaml")
    out = tmp_path / "out"
    assert invoke("compare", *PAPER, "--out", out).exit_code == 0
    tables = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert pd.read_csv(out / "table3.csv").shape[0] == 3
    res = invoke("compare", bad, *PAPER[:2], "--out", out)
    assert res.exit_code == 1  # only a run failed
    assert "diverges.yaml" in res.stderr and "1 of 3 scenarios failed" in res.stderr
    assert "tables not written" in res.stderr
    assert not (out / "diverges").exists()
    for p in PAPER[:2]:
        assert (out / p.stem / "metrics.json").exists()
    # The partial set (two scenarios) did not replace the six-scenario tables.
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == tables


def test_provenance_and_rerun_from_metrics_json(tmp_path):
    first = tmp_path / "first"
    assert invoke("run", MAIN, "--out", first, "--seed", "5",
                  "--set", "observer.lam=12").exit_code == 0
    doc = json.loads((first / "fused_hosm" / "metrics.json").read_text())
    prov = doc["provenance"]
    assert prov["seed"] == 5 and prov["scenario"]["observer"]["lam"] == 12
    assert len(prov["scenario_sha256"]) == 64 and prov["numpy_version"] == np.__version__
    again = tmp_path / "again"
    res = invoke("run", "--from", first / "fused_hosm" / "metrics.json", "--out", again)
    assert res.exit_code == 0, res.output
    for name in ("metrics.json", "metrics.csv", "timeseries.csv"):
        assert (again / "fused_hosm" / name).read_bytes() == \
            (first / "fused_hosm" / name).read_bytes()


@pytest.mark.parametrize("args,reason", [
    ([], "either a SCENARIO"),
    ([MAIN, "--from", MAIN], "either a SCENARIO"),
    (["--from", MAIN], "provenance block"),
])
def test_run_needs_exactly_one_source(tmp_path, args, reason):
    res = invoke("run", *args, "--out", tmp_path / "o")
    assert res.exit_code == 2 and reason in res.stderr


def test_ctrl_c_during_compare_keeps_finished_results_and_leaves_no_partial_files(
        tmp_path, monkeypatch):
    import smartbeam_cli.atomic as output

    out = tmp_path / "out"
    # A previous complete result of the third scenario must survive the interruption whole.
    assert invoke("run", PAPER[2], "--out", out).exit_code == 0
    before = (out / PAPER[2].stem / "metrics.json").read_bytes()

    real_write, writes = output._write, []

    def interrupted_write(path, content):
        writes.append(Path(path).name)
        # Third scenario, halfway through its folder (after metrics.json and metrics.csv).
        if writes.count("timeseries.csv") == 3:
            raise KeyboardInterrupt
        real_write(path, content)

    monkeypatch.setattr(output, "_write", interrupted_write)
    res = invoke("compare", *PAPER, "--out", out)
    assert res.exit_code == 130
    assert "interrupted: 2 of 6 scenarios finished" in res.stderr
    for p in PAPER[:2]:
        folder = out / p.stem
        assert sorted(f.name for f in folder.iterdir()) == [MANIFEST, "metrics.csv",
                                                            "metrics.json", "timeseries.csv"]
        json.loads((folder / "metrics.json").read_text())
    assert (out / PAPER[2].stem / "metrics.json").read_bytes() == before
    leftovers = [p.name for p in out.iterdir() if p.name.startswith(".")]
    assert leftovers == [] and not (out / "table3.csv").exists()
    assert not (out / PAPER[3].stem).exists()


def test_a_file_where_a_result_folder_should_go_is_refused_not_replaced(tmp_path):
    from smartbeam_cli.atomic import write_files_atomically, write_folder_atomically
    from smartbeam_cli.errors import OutputError

    f = tmp_path / "results"
    f.write_text("mine")
    with pytest.raises(OutputError, match="exists and is not a folder"):
        write_folder_atomically(f, {"a.csv": "x"})
    with pytest.raises(OutputError, match="exists and is not a folder"):
        write_files_atomically(f, {"a.csv": "x"})
    assert f.read_text() == "mine" and [p.name for p in tmp_path.iterdir()] == ["results"]


def test_compare_refuses_two_runs_of_one_cell_before_running(tmp_path):
    # Same observer, input and controller in two files of other names: refused before any
    # scenario runs, so nothing is written.
    base = SCENARIOS / "baselines" / "lqg_fused.yaml"
    other = tmp_path / "lqg_prediction.yaml"
    other.write_text(base.read_text().replace("name: lqg_fused", "name: lqg_prediction")
                     .replace("form: current", "form: prediction"))
    res = invoke("compare", base, other, "--out", tmp_path / "out")
    assert res.exit_code == 2 and "both fill the table cells" in res.stderr
    assert not (tmp_path / "out").exists()


def test_run_json_carries_the_run_and_its_warnings(tmp_path):
    # A drive whose 30.4 Hz sine breaks Eq. 11's sufficient condition: a soft warning, in
    # the JSON (not on stderr) in --json mode; counts are integers.
    res = invoke("run", MAIN, "--out", tmp_path, "--json", "--set", "excitation.1.amplitude=2",
                 "--seed", "3", "--engine", "reference")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["scenario"] == "fused_hosm" and doc["seed"] == 3 and doc["engine"] == "reference"
    assert doc["overrides"] == ["excitation.1.amplitude=2"]
    assert any("Eq. 11" in w for w in doc["warnings"]) and "warning" not in res.stderr
    assert doc["metrics"]["n_samples"] == 1000 and isinstance(doc["metrics"]["n_samples"], int)


def test_a_failed_run_exits_1_and_bad_input_2(tmp_path):
    assert invoke("run", MAIN, "--out", tmp_path, "--set", "plant.state_bound=1e-3").exit_code == 1
    assert invoke("run", MAIN, "--out", tmp_path, "--set", "observer.lam=-1").exit_code == 2


def test_run_plot_writes_the_figure_beside_the_tables(tmp_path):
    import xml.etree.ElementTree as ET

    res = invoke("run", MAIN, "--out", tmp_path, "--plot")
    assert res.exit_code == 0, res.output
    folder = tmp_path / "fused_hosm"
    assert (folder / "figure.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert ET.parse(folder / "figure.svg").getroot().tag.endswith("svg")
    # A rerun without --plot replaces the folder whole: no stale figure stays.
    assert invoke("run", MAIN, "--out", tmp_path).exit_code == 0
    assert not (folder / "figure.png").exists()


def test_set_appends_to_a_list_with_plus_equals(tmp_path):
    res = invoke("run", MAIN, "--out", tmp_path, "--json",
                 "--set", "excitation+={kind: zero, duration: 1.0}")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["metrics"]["n_samples"] == 1100
    bad = invoke("validate", MAIN, "--set", "observer.lam+=3")
    assert bad.exit_code == 2 and "+= appends to a list" in bad.stderr


def test_shell_completion_is_offered():
    assert "--install-completion" in invoke("--help").stdout


# ------------------------------------------------- --json on every command that reports

def _json_of(*args):
    done = runner.invoke(app, [str(a) for a in args])
    return done, (json.loads(done.stdout) if done.stdout.strip().startswith(("{", "["))
                  else None)


def test_compare_json_and_no_header_only_table(tmp_path):
    paper = SCENARIOS / "paper"
    # An earlier compare with a Kalman filter leaves its table; the next one removes it.
    done, doc = _json_of("compare", paper / "hosm_fused.yaml",
                         SCENARIOS / "baselines" / "lqg_fused.yaml", "--out", tmp_path,
                         "--json")
    assert done.exit_code == 0, done.output
    assert "table_kalman" in doc["tables"] and (tmp_path / "table_kalman.csv").exists()
    done, doc = _json_of("compare", paper / "hosm_fused.yaml", paper / "conventional_fused.yaml",
                         "--out", tmp_path, "--json")
    assert done.exit_code == 0, done.output
    assert doc["scenarios"] == ["hosm_fused", "conventional_fused"] and doc["failed"] == []
    assert set(doc["tables"]) == {"table3", "table4", "table5", "attenuation"}
    assert not (tmp_path / "table_kalman.csv").exists()
    table4 = json.loads((tmp_path / "table4.json").read_text())
    assert doc["tables"]["table4"] == table4


def test_validate_json_one_entry_per_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\n")
    done, doc = _json_of("validate", SCENARIOS / "fused_hosm.yaml", bad, "--json")
    assert done.exit_code == 2
    assert [d["ok"] for d in doc] == [True, False] and doc[1]["error"].startswith(str(bad))


def test_frf_and_sweep_json(tmp_path):
    done, doc = _json_of("frf", SCENARIOS / "fused_hosm.yaml", "--points", 5,
                         "--out", tmp_path / "frf", "--json")
    assert done.exit_code == 0, done.output
    assert doc == {**json.loads((tmp_path / "frf" / "frf.json").read_text()),
                   "folder": str(tmp_path / "frf"), "files": doc["files"]}
    done, doc = _json_of("sweep", SCENARIOS / "fused_hosm.yaml", "--grid",
                         "observer.lam=10,14", "--out", tmp_path / "sw", "--json")
    assert done.exit_code == 0, done.output
    assert (doc["points"], doc["seeds"], doc["runs"], doc["failed"]) == (2, 1, 2, 0)
    assert [row["observer.lam"] for row in doc["summary"]] == [10, 14]


def test_a_file_with_several_errors_gets_their_count_and_one_line_each(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text((SCENARIOS / "fused_hosm.yaml").read_text().replace(
        "seed: 1", "seed: x").replace("  tau: 0.01", "  tau: -1"))
    done = runner.invoke(app, ["validate", str(bad)])
    assert done.exit_code == 2 and "Traceback" not in done.output
    lines = done.output.strip().splitlines()
    assert lines[0] == f"error: {bad}: 2 errors:"
    assert lines[1].startswith("  seed (line ") and "valid integer" in lines[1]
    assert lines[2].startswith("  plant.tau (line ") and "greater than 0" in lines[2]
    one = tmp_path / "one.yaml"
    one.write_text((SCENARIOS / "fused_hosm.yaml").read_text().replace("seed: 1", "seed: x"))
    done = runner.invoke(app, ["validate", str(one)])
    assert len(done.output.strip().splitlines()) == 1  # a single error stays one line
