"""smartbeam reproduce: determinism, computed verdicts, closeness measure, files."""

import copy
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from smartbeam_cli.cli import app
from smartbeam_cli.paper import printed_cell
from smartbeam_cli.report import write_reproduction
from smartbeam_cli.reproduce import (
    CLAIMS,
    _cells,
    best_scale,
    evaluate_claims,
    geometric_mean_ratio,
    holding_ranges,
    run_study,
    tables,
    verdict,
)
from smartbeam_cli.resultcheck import compare_folders, compare_frames

ROOT = Path(__file__).resolve().parent.parent
PAPER_DIR, OPEN_LOOP = ROOT / "scenarios" / "paper", ROOT / "scenarios" / "open_loop.yaml"


#: The small reproduction of these tests, every section but the amplitude study and the
#: FRFs (test_amplitude_study_and_frequency_responses); tests/data/reproduce_small/ holds
#: its files.
SMALL = {"n_seeds": 6, "noise_seeds": 3, "noise_scales": (1e-4, 1.0),
         "baselines": ROOT / "scenarios" / "baselines",
         "hardware": ROOT / "scenarios" / "hardware", "hardware_seeds": 4,
         "physical": ROOT / "scenarios" / "physical", "physical_seeds": 2,
         "tune_trials": 12, "tune_seeds": 2}
CHANGE_DETECTOR = ROOT / "tests" / "data" / "reproduce_small"
#: The files of results/paper/ the small study writes and the change detector reads.
DETECTED = ("table3.csv", "table4.csv", "table5.csv", "attenuation.csv", "noise_study.csv",
            "claims.json", "beyond_the_paper.csv", "beyond_the_paper_wins.csv",
            "hardware.csv", "physical.csv", "calibration.csv", "physical_calibrated.csv",
            "tuned.csv")


#: The tests that share the module's small study run in one xdist worker (--dist loadgroup,
#: pyproject.toml), which computes it once (~10 s) instead of in each worker.
SMALL_STUDY = pytest.mark.xdist_group("small_study")


@pytest.fixture(scope="module")
def small_study():
    return run_study(PAPER_DIR, OPEN_LOOP, **SMALL)


@SMALL_STUDY
def test_same_seeds_same_files(small_study, tmp_path):
    again = run_study(PAPER_DIR, OPEN_LOOP, **SMALL)
    write_reproduction(small_study, tmp_path / "a", "cmd", with_figures=False)
    write_reproduction(again, tmp_path / "b", "cmd", with_figures=False)
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir())
    assert {"REPORT.md", "table3.csv", "table4.json", "claims.json",
            "noise_study.csv"} <= set(names)
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


@SMALL_STUDY
def test_tables_hold_every_printed_cell_with_its_ratio(small_study, paper):
    """Each printed cell: the paper's value from its own transcription, the mean and the
    95 % Student-t interval of the six realisations by scipy.stats, the ratio to the
    printed value, and smartbeam's value at the scenario's seed by a single run."""
    from scipy import stats

    from smartbeam_cli.experiment import build, run
    from smartbeam_cli.scenario import load_scenario

    tabs = tables(small_study)
    # 12 printed cells each; Tables 4-5 add the open loop's 4 (not in the paper).
    assert [len(tabs[t]) for t in ("table3", "table4", "table5")] == [12, 16, 16]
    kinds = {"HOSM": "hosm", "conventional": "luenberger"}
    files = {("hosm", "sensor_I"): "hosm_sensor_i", ("hosm", "sensor_II"): "hosm_sensor_ii",
             ("hosm", "fused"): "hosm_fused", ("luenberger", "sensor_I"): "conventional_sensor_i",
             ("luenberger", "sensor_II"): "conventional_sensor_ii",
             ("luenberger", "fused"): "conventional_fused"}
    single = {}
    for name in ("table3", "table4", "table5"):
        df = tabs[name]
        printed = df[df.paper.notna()]
        assert len(printed) == 12
        for _, row in printed.iterrows():
            kind = kinds[row.observer]
            cell = (paper[name][kind] if name == "table3" else paper[name])[row.observer_input]
            assert row.paper == cell[row.metric]
            values = np.asarray(small_study.metrics[(kind, row.observer_input)][row.metric])
            assert len(values) == row.realisations == 6
            mean = float(np.mean(values))
            low, high = stats.t.interval(0.95, 5, loc=mean, scale=stats.sem(values))
            assert row["mean"] == pytest.approx(mean, rel=1e-12)
            assert (row.ci_low, row.ci_high) == pytest.approx((low, high), rel=1e-9)
            assert row.ratio == pytest.approx(mean / cell[row.metric], rel=1e-12)
            key = (kind, row.observer_input)
            if key not in single:
                exp = build(load_scenario(PAPER_DIR / f"{files[key]}.yaml"))
                single[key] = run(exp, engine="reference")[1]
            assert row.smartbeam == pytest.approx(single[key][row.metric], rel=1e-9)
    t4 = tabs["table4"].set_index(["observer_input", "metric"])
    assert t4.loc[("fused", "output_ise"), "paper"] == 0.0175  # Table 4, as printed
    # The open-loop rows are the open-loop scenario's own runs.
    ol = tabs["table5"][tabs["table5"].observer.str.startswith("open loop")].set_index("metric")
    assert ol.loc["output_ise", "mean"] == pytest.approx(
        np.mean(small_study.metrics["open_loop"]["output_ise"]), rel=1e-12)
    assert ol.loc["max_abs_control", "mean"] == 0


@SMALL_STUDY
def test_control_helps_claims_follow_the_attenuation(small_study):
    by_key = {c["key"]: c for c in evaluate_claims(small_study.metrics)}
    rows = {(r["observer"], r["observer_input"]): r
            for r in tables(small_study)["attenuation"].to_dict(orient="records")}
    for o, name in (("hosm", "HOSM"), ("luenberger", "conventional")):
        for i in ("sensor_I", "sensor_II", "fused"):
            claim = by_key[f"control_helps_{o}_{i}"]
            db = small_study.metrics[(o, i)]["attenuation_db"]
            assert claim["fraction"] == pytest.approx(np.mean(db > 0))
            assert not claim["in_paper"] and claim["comparisons"][0]["paper"] is None
            assert rows[(name, i)]["attenuation_db_mean"] == pytest.approx(np.mean(db))
            assert rows[(name, i)]["fraction_positive"] == pytest.approx(np.mean(db > 0))


def synthetic(better_fraction: float, n=200):
    """Metrics where every 'better' case of every claim wins in better_fraction of runs."""
    keys = [(o, i) for o in ("hosm", "luenberger") for i in ("sensor_I", "sensor_II", "fused")]
    rank = {("hosm", "fused"): 0, ("luenberger", "fused"): 1, ("hosm", "sensor_I"): 2,
            ("luenberger", "sensor_I"): 3, ("hosm", "sensor_II"): 4, ("luenberger", "sensor_II"): 5}
    wins = np.arange(n) < round(better_fraction * n)
    metrics = {}
    for k in keys:
        # Good order in the winning runs, reversed order in the others.
        base = np.where(wins, 1.0 + rank[k], 10.0 - rank[k])
        metrics[k] = {m: base.copy() for m in ("observer_ise", "output_ise", "max_abs_output",
                                               "max_abs_control")}
        # The closed loop beats its open loop exactly in the winning runs.
        metrics[k]["open_loop_output_ise"] = np.where(wins, 100.0, 0.0)
    return metrics


@pytest.mark.parametrize(("f", "expected"), [(1.0, "holds"), (0.97, "holds"), (0.5, "mixed"),
                                             (0.03, "fails"), (0.0, "fails")])
def test_claim_fractions_and_verdicts_are_computed(f, expected):
    for claim in evaluate_claims(synthetic(f)):
        assert claim["fraction"] == pytest.approx(f)
        assert claim["verdict"] == expected
        assert claim["low"] <= claim["fraction"] <= claim["high"]
        assert all(p["fraction"] == pytest.approx(f) for p in claim["comparisons"])
    assert verdict(0.95) == "holds" and verdict(0.9499) == "mixed" and verdict(0.05) == "fails"


def test_claims_are_checked_against_the_paper_s_own_tables():
    by_key = {c["key"]: c for c in evaluate_claims(synthetic(1.0))}
    # Table 4 vs 5: HOSM output ISE 0.0398 < conventional 0.0423 (sensor I) etc.
    assert all(p["paper"] for p in by_key["hosm_suppression"]["comparisons"])
    assert all(p["paper"] for p in by_key["fusion_estimation"]["comparisons"])
    assert {c.key for c in CLAIMS} == set(by_key)


@SMALL_STUDY
def test_report_verdicts_follow_the_numbers(small_study):
    from smartbeam_cli.report import report
    from smartbeam_cli.reproduce import noise_summary

    summary = noise_summary(small_study)
    text = report(small_study, tables(small_study), summary, "cmd")
    flipped = copy.deepcopy(small_study)
    for i in ("sensor_I", "sensor_II", "fused"):  # make HOSM win everywhere, then lose
        flipped.metrics[("hosm", i)]["output_ise"] = np.zeros(6)
        flipped.metrics[("hosm", i)]["max_abs_output"] = np.zeros(6)
    won = report(flipped, tables(flipped), summary, "cmd")
    line = next(ln for ln in won.splitlines() if ln.startswith("| The HOSM observer gives"))
    assert "**holds** | 100.0 % of 6" in line
    for i in ("sensor_I", "sensor_II", "fused"):
        flipped.metrics[("hosm", i)]["output_ise"] = np.full(6, 1e9)
    lost = report(flipped, tables(flipped), summary, "cmd")
    line = next(ln for ln in lost.splitlines() if ln.startswith("| The HOSM observer gives"))
    assert "**fails** | 0.0 % of 6" in line
    assert "Generated by `cmd`" in text


def test_geometric_mean_ratio():
    exact = {c: printed_cell(*c) for c in _cells()}
    assert geometric_mean_ratio(exact) == pytest.approx(1.0)
    assert geometric_mean_ratio({c: 2 * v for c, v in exact.items()}) == pytest.approx(2.0)
    mixed = {c: v * (2 if k % 2 else 0.5) for k, (c, v) in enumerate(exact.items())}
    assert geometric_mean_ratio(mixed) == pytest.approx(2.0)  # off either way counts the same
    assert geometric_mean_ratio(mixed, ("table4",)) == pytest.approx(2.0)


def test_best_scale_and_holding_ranges():
    s = pd.DataFrame({"scale": [1e-3, 1e-2, 1e-1, 1.0], "geometric_mean_ratio": [5, 2, 3, 9],
                      "claim_x": [1.0, 0.2, 0.96, 0.99]})
    assert best_scale(s) == 1e-2
    assert holding_ranges(s, "x") == [(1e-3, 1e-3), (1e-1, 1.0)]


@SMALL_STUDY
def test_figures_are_valid_and_reproducible(small_study):
    from smartbeam_cli.figures import disturbance_estimate, open_loop

    a, b = open_loop(small_study), open_loop(small_study)
    assert a == b
    assert a["fig2_open_loop.png"][:8] == b"\x89PNG\r\n\x1a\n"
    ET.fromstring(a["fig2_open_loop.svg"])  # well-formed SVG
    assert set(disturbance_estimate(small_study)) == {"fig_disturbance_estimate.png",
                                                      "fig_disturbance_estimate.svg"}


def test_reproduce_command(tmp_path):
    runner = CliRunner()
    out = tmp_path / "paper"
    r = runner.invoke(app, ["reproduce", "--out", str(out), "--seeds", "4", "--noise-seeds",
                            "2", "--scenarios", str(PAPER_DIR), "--open-loop", str(OPEN_LOOP),
                            "--tune-trials", "2", "--tune-seeds", "2", "--no-figures"])
    assert r.exit_code == 0, r.output
    claims = json.loads((out / "claims.json").read_text())
    assert claims["realisations"] == 4 and len(claims["claims"]) == len(CLAIMS)
    assert "# Reproduction" in (out / "REPORT.md").read_text()
    r = runner.invoke(app, ["reproduce", "--out", str(out), "--scenarios", str(tmp_path / "no")])
    assert r.exit_code == 2 and "no such folder" in r.output
    r = runner.invoke(app, ["reproduce", "--seeds", "1"])
    assert r.exit_code == 2


def test_reproduce_check_compares_by_the_detectors_rules_and_touches_nothing(tmp_path):
    """``reproduce --check``: exit 0 on its own output, 1 (with a table of what moved) once
    a number is changed beyond its tolerance, 2 when the folder was made by other options;
    the folder is never written."""
    runner = CliRunner()
    out = tmp_path / "paper"
    opts = ["--seeds", "3", "--noise-seeds", "2", "--amplitude-seeds", "0", "--no-frf",
            "--no-beyond", "--no-hardware", "--no-physical", "--tune-trials", "3",
            "--tune-seeds", "2", "--scenarios", str(PAPER_DIR), "--open-loop", str(OPEN_LOOP)]
    r = runner.invoke(app, ["reproduce", "--out", str(out), *opts, "--no-figures"])
    assert r.exit_code == 0, r.output

    def snapshot():
        return {p.name: p.read_bytes() for p in out.iterdir()}

    r = runner.invoke(app, ["reproduce", "--check", "--out", str(out), *opts],
                      env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert "all 11 tables agree" in r.output
    t3 = pd.read_csv(out / "table3.csv")
    t3.loc[0, "mean"] *= 1 + 1e-5
    t3.to_csv(out / "table3.csv", index=False, float_format="%.10g")
    before = snapshot()
    r = runner.invoke(app, ["reproduce", "--check", "--out", str(out), *opts],
                      env={"COLUMNS": "200"})
    assert r.exit_code == 1, r.output
    assert "1 number in 1 of 11 tables beyond their tolerances (table3.csv)" in r.stderr
    assert "observer_ise" in r.stdout and "rtol 1e-07" in r.stdout
    assert snapshot() == before
    r = runner.invoke(app, ["reproduce", "--check", "--out", str(out), *opts[2:]])
    assert r.exit_code == 2 and "check it with the same options" in r.stderr
    assert snapshot() == before


def test_amplitude_study_and_frequency_responses(tmp_path, paper):
    from smartbeam_cli.reproduce import amplitude_summary

    calls = []
    st = run_study(PAPER_DIR, OPEN_LOOP, n_seeds=3, noise_seeds=2, noise_scales=(1e-4, 1.0),
                   amplitude_seeds=2, amplitudes=(0.1, 1.0), with_frf=True, frf_points=12,
                   progress=lambda *a: calls.append(a))
    # Progress: each stage announced once, in order, before it runs; then the end.
    assert [(done, total) for _, done, total in calls] == [(i, 4) for i in range(5)]
    assert [label.split(":")[0] for label, _, _ in calls] == [
        "Tables 3-5", "noise study", "amplitude study", "frequency responses", "done"]
    assert "2 amplitudes x 2 noise levels x 2 realisations" in calls[2][0]
    amp = amplitude_summary(st)
    assert len(amp) == 4 and set(amp.amplitude) == {0.1, 1.0}
    m = st.amplitude_metrics[("hosm", "fused")]
    # The open loop is linear in the drive: ten times the amplitude, 100 times the ISE.
    ol = m["open_loop_output_ise"]
    np.testing.assert_allclose(ol[1], 100 * ol[0], rtol=1e-10)
    row = amp[(amp.amplitude == 1.0) & (amp.scale == 1.0)].iloc[0]
    assert row.hosm_fused_attenuation_db == pytest.approx(np.mean(m["attenuation_db"][1, 1]))
    assert 0 <= row.claim_fusion_estimation <= 1
    assert set(st.frf) == {(o, i) for o in ("hosm", "luenberger")
                           for i in ("sensor_I", "sensor_II", "fused")}
    names = write_reproduction(st, tmp_path / "r", "cmd", with_figures=True)
    assert {"amplitude_study.csv", "frf_cases.csv", "frf_modes.csv", "attenuation.csv",
            "fig_amplitude_study.png", "fig_frf_cases.svg"} <= set(names)
    text = (tmp_path / "r" / "REPORT.md").read_text()
    head = text.split("## Claims")[0].strip().splitlines()
    assert sum(ln.startswith("- ") for ln in head) <= 5  # the summary
    assert "## Amplitude study" in text and "## Frequency response of the six cases" in text
    assert "hosm_suppression" not in text and "control_helps" not in text  # readable names
    # The figure's title and the text come from the setting the FRFs were measured with.
    assert all(f.noise for f in st.frf.values()) and "with the shipped sensor noise" in text
    assert next(iter(st.frf.values())).conditions == "with sensor noise, 0.4 V"
    # "The tables' numbers do not reproduce": the range of the cells' ratios at the best
    # noise scale, recomputed from noise_study.csv and the paper's printed values.
    import re

    import pandas as pd

    noise = pd.read_csv(tmp_path / "r" / "noise_study.csv")
    best = noise.loc[noise.geometric_mean_ratio.idxmin()]
    ratios = []
    for o in ("hosm", "luenberger"):
        for i in ("sensor_I", "sensor_II", "fused"):
            for mt, v in paper["table3"][o][i].items():
                ratios.append(best[f"{o}_{i}_{mt}"] / v)
            table = "table4" if o == "hosm" else "table5"
            for mt, v in paper[table][i].items():
                ratios.append(best[f"{o}_{i}_{mt}"] / v)
    assert len(ratios) == 36
    said = re.search(r"the cells range from (\S+) to (\S+) times the printed values", text)
    assert said and float(said[1]) == pytest.approx(min(ratios), rel=0.06)
    assert float(said[2]) == pytest.approx(max(ratios), rel=0.06)
    assert f"typical cell is {best.geometric_mean_ratio:.2g} times off" in text
    # Fig. 3's drift: the sliding dynamics' slowest pole, (I - Gamma c^T / c^T Gamma) Phi
    # computed here, against the open loop's slowest, |eig(Phi)|.
    exp = st.experiments[("hosm", "fused")]
    p, c = exp.loop.plant, np.asarray(exp.scenario.controller.c)
    g = p.Gamma[:, 0]
    sliding = (np.eye(p.n) - np.outer(g, c) / (c @ g)) @ p.Phi
    slow = np.max(np.abs(np.linalg.eigvals(sliding)))
    assert f"pole at {slow:.6f} (time constant {-0.01 / np.log(slow):.3g} s)" in text
    assert f"|z| = {np.max(np.abs(np.linalg.eigvals(p.Phi))):.6f}" in text


# ----------------------------------------------------------------- beyond the paper


@pytest.fixture(scope="module")
def beyond_study(small_study):
    return small_study  # SMALL has the baselines


@SMALL_STUDY
def test_beyond_runs_every_combination_on_the_tables_realisations(beyond_study):
    from smartbeam_cli.reproduce import BEYOND_CONTROLLERS, BEYOND_OBSERVERS

    for noise in ("shipped", "stated"):
        assert set(beyond_study.beyond[noise]) == {(o, c) for o in BEYOND_OBSERVERS
                                                   for c in BEYOND_CONTROLLERS}
    # The paper's own combination is the paper's fused HOSM case: same loop, same seeds.
    ours, paper = beyond_study.beyond["shipped"][("HOSM", "DSMC")], beyond_study.metrics[
        ("hosm", "fused")]
    for name in ("output_ise", "observer_ise", "max_abs_control", "attenuation_db"):
        np.testing.assert_array_equal(ours[name], paper[name])
    # At the stated noise the designs use the stated variances: the Kalman filter's
    # observer ISE is larger there.
    kal = {n: beyond_study.beyond[n][("Kalman", "LQR")]["observer_ise"].mean()
           for n in ("shipped", "stated")}
    assert kal["stated"] > 10 * kal["shipped"]


def test_beyond_wins_and_winners_count_what_they_say():
    from smartbeam_cli.reproduce import BEYOND_INDICES, Study, beyond_winners, beyond_wins

    def case(scale, attenuation):
        m = {mt: np.array([1.0, 2.0, 3.0, 4.0]) * scale for mt in BEYOND_INDICES}
        m["output_ise"] = np.array([1.0, 2.0, 3.0, 4.0]) * scale
        m["attenuation_db"] = np.full(4, attenuation)
        m["peak_attenuation_db"] = np.full(4, attenuation)
        return m

    ours = case(1.0, 3.0)
    other = case(1.0, 5.0)
    other["output_ise"] = np.array([2.0, 1.0, 3.0, 5.0])  # ours better in 0 and 3, tie in 2
    study = Study({}, [], {}, {}, (), [], {})
    study.beyond = {"shipped": {("HOSM", "DSMC"): ours, ("Kalman", "LQR"): other}}
    wins = beyond_wins(study).set_index("metric")
    assert wins.loc["output_ise", "fraction_papers_better"] == 0.5
    assert wins.loc["output_ise", "fraction_equal"] == 0.25
    assert wins.loc["observer_ise", "fraction_papers_better"] == 0.0
    assert wins.loc["observer_ise", "fraction_equal"] == 1.0
    best = beyond_winners(study).set_index("metric")
    assert best.loc["attenuation_db", "observer"] == "Kalman"  # larger is better
    assert best.loc["attenuation_db", "difference_db"] == pytest.approx(2.0)
    assert best.loc["output_ise", "observer"] == "HOSM"  # mean 2.5 < 2.75
    assert best.loc["output_ise", "factor"] == 1.0


@SMALL_STUDY
def test_report_has_the_beyond_section_and_its_files(beyond_study, tmp_path):
    names = write_reproduction(beyond_study, tmp_path / "r", "cmd", with_figures=False)
    assert {"beyond_the_paper.csv", "beyond_the_paper_wins.csv"} <= set(names)
    text = (tmp_path / "r" / "REPORT.md").read_text()
    assert "## Beyond the paper" in text and "Kalman vector | LQR" in text
    table = pd.read_csv(tmp_path / "r" / "beyond_the_paper.csv")
    assert len(table) == 16 and set(table.noise) == {"shipped", "stated"}


# ----------------------------------------------------------------- real hardware


@SMALL_STUDY
def test_hardware_runs_the_six_cases_under_each_condition_paired(small_study):
    from smartbeam_cli.reproduce import hardware_table

    study = small_study  # SMALL has the hardware conditions, over 4 realisations
    names = {p.stem for p in (ROOT / "scenarios" / "hardware").glob("*.yaml")}
    assert set(study.hardware) == names | {"none"}
    key = ("hosm", "fused")
    # "none" is the tables' own loop on their first realisations.
    np.testing.assert_array_equal(study.hardware["none"][key]["output_ise"],
                                  study.metrics[key]["output_ise"][:4])
    # Saturation at 5 V: no applied drive above it, and the fraction at the limit is counted.
    sat = study.hardware["saturation_5v"][("luenberger", "sensor_II")]
    assert np.all(sat["max_abs_control"] <= 5.0) and np.all(sat["saturation_fraction"] > 0)
    table = hardware_table(study).set_index(["condition", "observer", "observer_input"])
    row = table.loc[("delay_1", "HOSM", "fused")]
    change = study.hardware["delay_1"][key]["attenuation_db"] - study.hardware["none"][key][
        "attenuation_db"]
    assert row.attenuation_change_db == pytest.approx(np.mean(change))
    gated = table.loc[("faults_gated", "HOSM", "fused")]
    assert gated.rejected_fraction_sensor_I_mean > 0.3  # the biased sensor is left out


@SMALL_STUDY
def test_change_detector_for_results_paper(small_study, tmp_path):
    """CHANGE DETECTOR, not a correctness test: it proves nothing about the numbers.

    The small reproduction (6 realisations, noise study at 2 scales x 3) is written as
    `smartbeam reproduce` writes results/paper/ and compared with the files committed in
    tests/data/reproduce_small/ by the rules of smartbeam_cli.resultcheck (every file,
    every mismatch reported; the tolerances and their reasons are there, the spread they
    rest on in docs/testing.md). Any change of a number anywhere in the chain beyond
    what another CPU's rounding moves shows here; whether the new number is right is for
    the oracles (tests/test_oracles.py, tests/test_exact_values.py) to say. A commit
    that regenerates the files (``PYTHONPATH=. python tests/test_reproduce.py``) must
    say why they changed.
    """
    write_reproduction(small_study, tmp_path / "r", "cmd", with_figures=False)
    compared, mismatches = compare_folders(tmp_path / "r", CHANGE_DETECTOR)
    assert sorted(compared) == sorted(DETECTED)
    assert not mismatches, "\n".join(m.line() for m in mismatches)


def test_change_detector_passes_on_an_emulated_older_cpu(emulated_small):
    """The small reproduction in a fresh process whose OpenBLAS runs the Prescott kernels
    (SSE3, the most different of those measured in docs/testing.md: beyond_the_paper
    1.7e-8, physical 3e-8, hardware means up to 84 % from the native run) and whose numpy
    dispatches no AVX2/AVX-512 code: the detector must pass on it as on this machine.
    The process is started when the tests are collected (conftest.py) and runs beside
    the rest of the suite."""
    out = emulated_small()
    compared, mismatches = compare_folders(out, CHANGE_DETECTOR)
    assert sorted(compared) == sorted(DETECTED)
    assert not mismatches, "\n".join(m.line() for m in mismatches)


@SMALL_STUDY
def test_change_detector_still_sees_a_real_change(small_study, tmp_path):
    """What a real change does: one case's output ISE 1e-5 larger (a deterministic loop),
    one hardware case's every realisation shifted by 4 standard deviations of its
    realisations, a text cell. Each is reported, and nothing else is."""
    study = copy.deepcopy(small_study)
    key = ("hosm", "fused")
    study.metrics[key]["output_ise"] = study.metrics[key]["output_ise"] * (1 + 1e-5)
    hw = study.hardware["adc_12bit"][("luenberger", "fused")]
    hw["max_abs_control"] = hw["max_abs_control"] + 4 * np.std(hw["max_abs_control"], ddof=1)
    write_reproduction(study, tmp_path / "r", "cmd", with_figures=False)
    claims = json.loads((tmp_path / "r" / "claims.json").read_text())
    claims["claims"][0]["verdict"] = "changed"
    (tmp_path / "r" / "claims.json").write_text(json.dumps(claims))
    _, mismatches = compare_folders(tmp_path / "r", CHANGE_DETECTOR)
    where = {(m.file, m.column) for m in mismatches}
    assert ("table4.csv", "mean") in where  # the HOSM/fused output ISE's mean
    assert ("hardware.csv", "max_abs_control_mean") in where
    assert any(m.file == "claims.json" and m.row.endswith(".verdict") for m in mismatches)
    rows = {m.row for m in mismatches if m.file == "hardware.csv"}
    assert rows == {"adc_12bit, conventional, fused"}
    # A deterministic file moved by 1e-8 (a last-bit difference amplified, as measured
    # across machines) is not reported.
    t3 = pd.read_csv(CHANGE_DETECTOR / "table3.csv")
    t3["mean"] *= 1 + 1e-8
    assert compare_frames("table3.csv", t3, pd.read_csv(CHANGE_DETECTOR / "table3.csv")) == []


def write_small(out: Path) -> None:
    """Write the small reproduction's detected files into ``out`` (benchmarks/cpu_spread.py
    and the emulated-CPU test run it in a fresh process)."""
    import shutil
    import tempfile

    tmp = Path(tempfile.mkdtemp()) / "r"
    write_reproduction(run_study(PAPER_DIR, OPEN_LOOP, **SMALL), tmp, "cmd", with_figures=False)
    out.mkdir(parents=True, exist_ok=True)
    for name in DETECTED:
        shutil.copyfile(tmp / name, out / name)


if __name__ == "__main__":  # regenerate the change detector's files (say why in the commit)
    write_small(CHANGE_DETECTOR)
    print(f"wrote {len(DETECTED)} files to {CHANGE_DETECTOR}")


@SMALL_STUDY
def test_the_tuned_study_reports_what_its_values_give_on_fresh_realisations(small_study,
                                                                            tmp_path):
    """Every validated number of tuned.csv recomputed here: the tuned (and the scenario's
    own) values run through the batch engine on the 4 x tune_seeds realisations that
    follow the search's in the SeedSequence list, the attenuation's mean and Student-t
    interval by scipy, the share above 0 dB, the 95th percentile of the peak control."""
    import json

    from scipy import stats

    from smartbeam_cli.batch import simulate_batch
    from smartbeam_cli.experiment import build, case
    from smartbeam_cli.reproduce_tuned import CASES, NOISES, NONE, PEAK_CONTROL
    from smartbeam_cli.scenario import load_scenario
    from smartbeam_cli.sweep import realisation_seeds

    t = small_study.tuned
    assert len(t) == len(CASES) * len(NOISES) and (t.trials == SMALL["tune_trials"]).all()
    k = SMALL["tune_seeds"]
    assert small_study.seeds == realisation_seeds(1, SMALL["n_seeds"])  # base seed 1
    seeds = realisation_seeds(1, 5 * k)[k:]
    folders = {"paper": PAPER_DIR, "baselines": ROOT / "scenarios" / "baselines"}
    for _, r in t.iterrows():
        kind, file, _ = CASES[r.loop]
        for which, values in (("own", {}), ("tuned", None if r.tuned_values == NONE
                                            else json.loads(r.tuned_values))):
            if values is None:
                continue
            sc = load_scenario(folders[kind] / file, [*NOISES[r.noise],
                                                      *(f"{a}={b!r}" for a, b in values.items())])
            res = simulate_batch([case(build(sc))], seeds)
            att = res.metrics[:, res.names.index("attenuation_db")]
            peak = res.metrics[:, res.names.index("max_abs_control")]
            low, high = stats.t.interval(0.95, len(att) - 1, loc=att.mean(),
                                         scale=stats.sem(att))
            assert r[f"{which}_mean"] == pytest.approx(att.mean(), rel=1e-12)
            assert r[f"{which}_ci_low"] == pytest.approx(low, rel=1e-9)
            assert r[f"{which}_ci_high"] == pytest.approx(high, rel=1e-9)
            assert r[f"{which}_helps"] == np.mean(att > 0)
            assert r[f"{which}_q95_peak"] == pytest.approx(np.quantile(peak, 0.95), rel=1e-12)
            if which == "tuned":
                assert r.feasible >= 1 and r.least_q95_peak <= PEAK_CONTROL
    for noise in NOISES:
        rows = t[t.noise == noise].set_index("loop")
        assert rows.below_lqg_db.loc["LQG"] == 0
        np.testing.assert_allclose(rows.below_lqg_db, rows.tuned_mean.loc["LQG"]
                                   - rows.tuned_mean)
    write_reproduction(small_study, tmp_path / "r", "cmd", with_figures=False)
    text = (tmp_path / "r" / "REPORT.md").read_text()
    assert "## Tuned (not in the paper)" in text and "- **Tuned** (12 trials a loop" in text


def test_a_claims_noise_ranges_say_why_they_have_gaps():
    import pandas as pd

    from smartbeam_cli.report import _gaps
    from smartbeam_cli.reproduce import holding_ranges

    summary = pd.DataFrame({"scale": [1e-6, 1e-5, 1e-4, 1e-3, 1e-2],
                            "claim_x": [0.99, 0.9, 0.5, 0.97, 1.0]})
    runs = holding_ranges(summary, "x")
    assert runs == [(1e-6, 1e-6), (1e-3, 1e-2)]
    assert _gaps(summary, "x", runs) == (" (between them it is true in fewer than 95 % of the "
                                         "realisations: 50.0 % at 0.0001)")
    assert _gaps(summary, "x", runs[:1]) == ""
