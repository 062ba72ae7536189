"""Numbers the docs quote that smartbeam computes, recomputed here (issue 28).

Each claim is the text a page shows, formatted here from its source: the committed
reproduction (``results/paper/``, itself checked by ``smartbeam reproduce --check`` and the
change detector), a run or a frequency response computed in the test, or the paper's
continuous model through numpy. When a number changes, the test names the page and the
text it should now show. Whitespace is collapsed, so a claim may wrap in the page.
"""

import numpy as np
import pandas as pd
import pytest

from tests.doc_claims import ROOT, assert_shows, joined, page, sci

PAPER = ROOT / "results" / "paper"


def _attenuation():
    a = pd.read_csv(PAPER / "attenuation.csv").set_index(["observer", "observer_input"])
    return a


def test_metrics_page_quotes_the_reproductions_attenuation():
    a = _attenuation()

    def mean(obs, inp):
        return a.loc[(obs, inp), "attenuation_db_mean"]

    def helps(obs, inp):
        return 100 * a.loc[(obs, inp), "fraction_positive"]

    stated = a["attenuation_db_at_stated_noise_mean"]
    assert_shows(
        "docs/metrics.md",
        f"HOSM/fused {mean('HOSM', 'fused'):+.1f} dB (helps in {helps('HOSM', 'fused'):.1f} %",
        f"HOSM/sensor I {mean('HOSM', 'sensor_I'):+.1f} dB ({helps('HOSM', 'sensor_I'):.1f} %)",
        f"conventional/fused {mean('conventional', 'fused'):+.1f} dB",
        f"conventional/sensor I {mean('conventional', 'sensor_I'):+.1f} dB",
        f"HOSM/sensor II {mean('HOSM', 'sensor_II'):+.1f} dB",
        f"conventional/sensor II {mean('conventional', 'sensor_II'):+.1f} dB",
        f"every closed loop is {-stated.max():.0f}-{-stated.min():.0f} dB worse",
        f"only {int((a['attenuation_db_mean'] > 0).sum())} of the six cases".replace(
            "only 2", "only two"))


def test_the_shipped_runs_verdict_is_the_one_quoted():
    """The main scenario's run (its metrics, as `smartbeam run` prints them), and where
    its seed lies among 1000 realisations (sb.run_many: the sweep's seeds)."""
    import smartbeam_cli as sb

    metrics = sb.run(ROOT / "scenarios" / "fused_hosm.yaml").metrics
    db = metrics["attenuation_db"]
    assert_shows("docs/metrics.md", f"reduces the output ISE by {db:.1f} dB",
                 f"HOSM/fused {db:+.1f} dB there")
    assert_shows("README.md", f"What the {len(metrics)} printed metrics mean")
    many = sb.run_many(ROOT / "scenarios" / "paper" / "hosm_fused.yaml", seeds=1000)
    # The same realisations as the reproduction's attenuation table.
    mean = _attenuation().loc[("HOSM", "fused"), "attenuation_db_mean"]
    assert many["attenuation_db"].mean() == pytest.approx(mean, rel=1e-6)
    top = 100 * (many["attenuation_db"] >= db).mean()
    assert_shows("docs/metrics.md", f"in the top {top:.1f} % of the")


def test_the_beams_modes_are_the_quoted_frequencies():
    """5.5 Hz and 30.4 Hz: the damped natural frequencies of the paper's continuous model
    (numpy's eigenvalues of A), quoted by the README and the docs' home page."""
    from smartbeam_cli.plant import paper_beam

    eig = np.linalg.eigvals(paper_beam().A)
    hz = sorted({round(abs(e.imag) / (2 * np.pi), 1) for e in eig})
    assert len(hz) == 2
    claim = f"first ({hz[0]} Hz) and second ({hz[1]} Hz) modes"
    assert_shows("README.md", claim)
    exact = sorted({abs(e.imag) / (2 * np.pi) for e in np.round(eig, 12)})
    assert_shows("docs/what-is-simulated.md",
                 f"the paper's printed model: {exact[0]:.2f} and {exact[1]:.2f} Hz")


def test_the_finite_element_beams_modes_are_the_quoted_frequencies():
    """docs/what-is-simulated.md's default beam against the paper's 5.5 and 30.4 Hz: the
    frequencies `smartbeam model --json` reports for the physical scenario."""
    import json

    from typer.testing import CliRunner

    from smartbeam_cli.beam import PAPER_FREQUENCIES_HZ
    from smartbeam_cli.cli import app

    res = CliRunner().invoke(app, ["model", str(ROOT / "scenarios" / "physical" /
                                                "spillover_lqg.yaml"), "--json"])
    assert res.exit_code == 0, res.output
    f = json.loads(res.stdout)["plant"]["frequencies_hz"][:2]
    below = [100 * (1 - fi / paper) for fi, paper in zip(f, PAPER_FREQUENCIES_HZ, strict=True)]
    assert_shows("docs/what-is-simulated.md",
                 f"**{f[0]:.2f} and {f[1]:.2f} Hz, {below[0]:.1f} % and {below[1]:.1f} % below "
                 "the paper's**")


@pytest.mark.extended
def test_the_noise_free_frequency_response_at_the_modes_is_the_one_quoted(tmp_path):
    """The noise-free `smartbeam frf` at the modes: the metrics page's paper HOSM and
    conventional fused loops, the commands page's main scenario with its largest
    amplification (the CLI's --json, ~5 s each)."""
    import json

    from typer.testing import CliRunner

    from smartbeam_cli.cli import app

    modes, docs = {}, {}
    # The modes' values do not depend on the grid; the largest amplification is refined
    # between grid points, so the main scenario runs with the default grid, as quoted.
    for name, path, grid in (("hosm_fused", "paper/hosm_fused.yaml", ["--points", "8"]),
                             ("conventional_fused", "paper/conventional_fused.yaml",
                              ["--points", "8"]),
                             ("main", "fused_hosm.yaml", [])):
        res = CliRunner().invoke(app, ["frf", str(ROOT / "scenarios" / path), *grid, "--json",
                                       "--out", str(tmp_path / name)])
        assert res.exit_code == 0, res.output
        docs[name] = json.loads(res.stdout)
        modes[name] = [m["attenuation_db"] for m in docs[name]["modes"]]
    main, worst = docs["main"], docs["main"]["largest_amplification"]
    peaks = [m["open_loop_peak_hz"] for m in main["modes"]]
    assert_shows("docs/commands.md",
                 f"(found at {peaks[0]:.3f} and {peaks[1]:.3f})",
                 f"The main scenario attenuates {modes['main'][0]:.1f} dB at the first mode and "
                 f"{modes['main'][1]:.1f} dB at the second, but amplifies {worst['db']:.1f} dB "
                 f"at {worst['frequency_hz']:.2f} Hz")
    hosm, conventional = modes["hosm_fused"], modes["conventional_fused"]
    assert_shows("docs/metrics.md",
                 f"first mode {hosm[0]:.1f} dB (HOSM) and {conventional[0]:.1f} dB "
                 f"(conventional), at the second {hosm[1]:.1f} dB and {conventional[1]:.1f} dB")


@pytest.mark.extended
def test_the_single_precision_export_is_the_one_quoted():
    """docs/export.md's single-precision figures on the paper's loop: the report of
    sb.export(..., precision="single") (the C step compiled and run in the loop, ~3 s)."""
    import smartbeam as sb

    _, doc = sb.export(ROOT / "scenarios" / "paper" / "hosm_fused.yaml", precision="single",
                       timing=False)
    single = doc["software_in_the_loop"]["single_precision"]
    db, diff = single["attenuation_db"], single["attenuation_difference_db"]
    assert_shows("docs/export.md",
                 f"On the paper's loop: {db:.4f} dB against {db - diff:.4f} dB ({sci(diff)} dB) "
                 f"and at most {sci(single['max_abs_u_difference_V'])} V of command difference")
    assert_shows("README.md", f"(--precision single: float, {sci(abs(diff), 1)} dB and "
                 f"{sci(single['max_abs_u_difference_V'], 1)} V from double on the paper's loop)")


def sig(x: float, digits: int) -> str:
    """``x`` to ``digits`` significant digits in positional notation, trailing zeros kept
    (``0.000060365``, ``0.0064200``), as docs/paper-notes.md's tables write them."""
    return np.format_float_positional(x, precision=digits, unique=False, fractional=False,
                                      trim="k")


def section(name: str, heading: str) -> str:
    """The text of one ``## heading`` section of a page, whitespace collapsed."""
    text = page(name)
    start = text.index(f"## {heading}")
    end = text.find(" ## ", start + 3)
    return text[start:end if end > 0 else None]


def assert_section_shows(heading: str, *claims: str) -> None:
    text = section("docs/paper-notes.md", heading)
    missing = [c for c in claims if c not in text]
    assert not missing, f"docs/paper-notes.md, '{heading}', should show: {missing}"


@pytest.fixture(scope="module")
def designs():
    """What `smartbeam design --json` prints for the main scenario, the conventional
    observer's case and the stated-noise case (the 'derived' column of the paper notes)."""
    import json

    from typer.testing import CliRunner

    from smartbeam_cli.cli import app

    def design(path):
        res = CliRunner().invoke(app, ["design", str(ROOT / "scenarios" / path), "--json"])
        assert res.exit_code == 0, res.output
        return json.loads(res.stdout)

    return {"main": design("fused_hosm.yaml"),
            "conventional": design("paper/conventional_fused.yaml"),
            "stated": design("paper/stated/hosm_fused.yaml")}


def test_the_paper_notes_derived_model_and_observers_are_what_design_prints(designs):
    d, plant = designs["main"], designs["main"]["plant"]
    assert_section_shows(
        "Discrete model (Eq. 2)",
        *(f"{row[0]:.6f}" for row in plant["Phi_tau"]),
        sig(plant["Gamma_tau"][0], 5) + ", " + ", ".join(sig(g, 5) for g in plant["Gamma_tau"][1:]),
        *(sig(abs(e), 5) for e in plant["E_tau"]))
    observer = d["observer"]
    assert_section_shows(
        "Measurement fusion (Eqs. 13, 14)",
        "weights are {:.4f} and {:.4f}".format(*designs["stated"]["observer_input"]["weights"]),
        f"the fused variance {designs['stated']['observer_input']['variance']:.6f} V^2")
    T = np.array(plant["T"])
    assert np.abs(T - np.eye(4)).max() < 1e-6
    assert_section_shows("Discrete model (Eq. 2), ZOH at tau = 0.01 s, observable canonical form",
                         "the identity to within 1e-6")
    assert_section_shows("Conventional observer (Section 4)",
                         *(f"| {k:.6f} |" for k in designs["conventional"]["observer"]["Ke"]),
                         f"Ke_2 = {plant['Phi_tau'][1][0]:.6f} - 0.73")
    assert_section_shows(
        "HOSM observer (Eqs. 5-8, Section 4)",
        f"(C E_tau = {sci(observer['C_E_tau'], 5)})",
        "invariant zeros " + ", ".join(f"{z:.5f}" for z in observer["invariant_zeros"]),
        *(f"| {g:.6f} |" for g in observer["Gl"]),
        "is [" + ", ".join(f"{g:.5f}".rstrip("0").rstrip(".") for g in observer["Gn"]) + "]",
        "E_tau = [" + ", ".join(sig(e, 5) if e < 0 else ("**+**" if i == 2 else "")
                                + sig(e, 5) for i, e in enumerate(plant["E_tau"])) + "]")
    assert_section_shows("Super-twisting (Eqs. 10-12) and the sufficient conditions (Eq. 11)",
                         f"Phi <= {observer['eq11_rate_bound_max']:.4f}")
    # The printed G_n's sign in element 3 would give G_l = (Phi - A22s I) E / (C E) with it.
    e = np.array(plant["E_tau"]) * [1, 1, -1, 1]
    gl = (np.array(plant["Phi_tau"]) - observer["A22s"] * np.eye(4)) @ (e / e[0])
    assert_section_shows("HOSM observer (Eqs. 5-8, Section 4)", f"element 2 of G_l would be "
                         f"about {gl[1]:.3f}, not {observer['Gl'][1]:.3f}")
    tau, w = plant["tau"], observer["W"]
    std = np.sqrt(designs["main"]["observer_input"]["variance"])
    assert_section_shows(
        "Disturbance estimate under noise (not in the paper)",
        f"C E_tau = {sci(observer['C_E_tau'])} the factor tau / |C E_tau| is "
        f"{tau / abs(observer['C_E_tau']):.1f}", f"the integral moves by up to tau W = {tau * w:g}",
        f"dead zone tau^2 W = {sci(tau**2 * w, 1)} V", f"(std about {sci(std)} V fused)",
        f"dhat moves by up to {w * tau**2 / abs(observer['C_E_tau']):.0f} V a sample")
    # Sensor I against the fused input: how much the fusion lowers the noise variance.
    from smartbeam_cli.scenario import load_scenario

    variances = [s.variance for s in load_scenario(ROOT / "scenarios" / "fused_hosm.yaml").sensors]
    sensor_i = designs["main"]["observer_input"]["variance"] / variances[0]
    assert_section_shows("Performance indices (Tables 3-5)",
                         f"only {100 * (1 - sensor_i):.0f} % in noise variance")


def test_the_paper_notes_design_arithmetic(designs):
    """The notes' own arithmetic, done here from the design's values and the paper's
    printed numbers: the continuous modes, the misprinted Eq. 13's variance, Eq. 11's
    amplitude bound, the DSMC's values, and what the printed Table 3 implies."""
    import yaml

    from smartbeam_cli.plant import paper_beam

    eig = np.linalg.eigvals(paper_beam().A)
    eig = sorted(eig[eig.imag > 0], key=lambda e: -abs(e))
    assert_section_shows(
        "Discrete model (Eq. 2)",
        " and ".join(f"{e.real:.4f} ± {e.imag:.{2}f}j" for e in eig) + " rad/s",
        " and ".join(f"{abs(e) / (2 * np.pi):.2f} Hz" for e in eig),
        "damping ratios " + " and ".join(f"{-e.real / abs(e):.4f}" for e in eig))
    # Eq. 13 as printed: weights -Ri/(Ri+Rj) on z^i and 1 + Ri/(Ri+Rj) on z^j.
    ri, rj = 0.01, 0.05
    w = ri / (ri + rj)
    assert_section_shows("Measurement fusion (Eqs. 13, 14)",
                         f"(for R = 0.01, 0.05: {w**2 * ri + (1 + w) ** 2 * rj:.4f} V^2)")
    observer, plant = designs["main"]["observer"], designs["main"]["plant"]
    bound, tau = observer["eq11_rate_bound_max"], plant["tau"]
    per_volt = abs(observer["C_E_tau"]) / tau * 2 * np.pi
    assert_section_shows(
        "Super-twisting (Eqs. 10-12) and the sufficient conditions (Eq. 11)",
        f"= {per_volt * 30.4:.3f} a at 30.4 Hz", f"**a <= {bound / (per_volt * 30.4):.3f} V**",
        f"({bound / (per_volt * 5.5):.2f} V at 5.5 Hz)")
    c = designs["main"]["controller"]
    cl = c["closed_loop_eigenvalues"]
    c_e = float(np.dot(c["c"], plant["E_tau"]))
    assert_section_shows(
        "Discrete sliding-mode controller (Eqs. 15-20, Section 4)",
        f"c Gamma_tau = {sig(c['c_Gamma_tau'], 5)}",
        "F = [" + ", ".join(sig(f, 6) for f in c["F"]) + "]", f"gamma = {c['gamma']:.6f}",
        f"{cl[0][0]:.5f} ± {cl[0][1]:.5f}j, {cl[2]:.2f} (= 1 - q tau), {cl[3]:.6f}",
        f"c E_tau = {sci(c_e, 3)}", f"= {c['feedforward_gain']:.7f} V/V")
    assert c["feedforward_gain"] == pytest.approx(-c_e / c["c_Gamma_tau"], rel=1e-12)
    # Table 3 read as sums over N samples of a Gaussian error: IAE^2 / (ISE 2 / pi) = N.
    values = yaml.safe_load((ROOT / "smartbeam_cli" / "data" / "paper_values.yaml").read_text())
    printed = values["table3"]["hosm"]
    cells = [printed[k] for k in ("sensor_I", "sensor_II", "fused")]
    n = [p["observer_iae"] ** 2 / (p["observer_ise"] * 2 / np.pi) for p in cells]
    per_sample = [p["observer_ise"] / 1000 for p in cells]
    r = [0.01, 0.05, 1 / (1 / 0.01 + 1 / 0.05)]  # the stated variances and their fusion
    std = np.sqrt(r)
    peak = [values[t][k]["max_abs_output"] for t in ("table4", "table5")
            for k in ("sensor_I", "sensor_II", "fused")]
    ratios = [s / p for s, p in zip(np.tile(std, 2), peak, strict=True)]
    assert_section_shows(
        "Performance indices (Tables 3-5)", "give N = {:.0f}, {:.0f} and {:.0f}".format(*n),
        f"would imply N = {min(n) * tau:.0f}-{max(n) * tau:.0f} samples",
        "implied by Table 3 is " + joined(per_sample[:2], ".4f", ", ")
        + f" and {per_sample[2]:.4f} V^2",
        f"plus {np.mean(np.subtract(per_sample, r)):.3f} V^2",
        f"i.e. {std[0]:.1f} and {std[1]:.2f} V standard deviation",
        f"are {min(ratios):.1f}-{max(ratios):.1f} times the printed maximum controlled outputs "
        f"({min(peak):.3f}-{max(peak):.3f} V)")


def test_the_paper_notes_noise_study_is_the_committed_reproductions():
    """The 'Noise-level study' and the stated-noise figures of the paper notes against
    results/paper/ (noise_study.csv, table3-5.csv, claims.json, beyond_the_paper.csv)."""
    import json

    study = pd.read_csv(PAPER / "noise_study.csv")

    def best(column):
        row = study.loc[study[column].idxmin()]
        return row["scale"], row[column]

    s3, r3 = best("geometric_mean_ratio_table3")
    s45, r45 = best("geometric_mean_ratio_closed_loop")
    s_all, r_all = best("geometric_mean_ratio")
    stated = study.loc[study["scale"] == 1.0, "geometric_mean_ratio"].item()
    heading = "Performance indices (Tables 3-5)"
    assert_section_shows(
        heading, f"closest at scale ~{s3:.2f} (ratio {r3:.1f})",
        f"closest at scale ~{sci(s45)} (ratio {r45:.1f}): about 1/{float(sig(1 / s45, 2)):.0f} "
        "of the stated noise", f"~{s3 / s45:.0f}x apart",
        f"the best scale is 10^{np.log10(s_all):.1f} (ratio {r_all:.1f})",
        f"at the stated covariances the ratio is {float(sig(stated, 2)):.0f}")
    ratio = {t: pd.read_csv(PAPER / f"table{t}.csv")["ratio"] for t in (4, 5)}
    t3 = pd.read_csv(PAPER / "table3.csv")
    ise = t3.loc[t3["metric"] == "observer_ise"]
    assert_section_shows(
        heading, f"within {ratio[4].min():.2f}-{ratio[4].max():.1f}x (Table 4) and "
        f"{ratio[5].min():.2f}-{ratio[5].max():.1f}x (Table 5)",
        f"its Table 3 values ({float(sig(ise['mean'].min(), 1))}-{ise['mean'].max():.2f} V^2)",
        f"the printed {ise['paper'].min():.0f}-{ise['paper'].max():.0f} V^2")
    claims = {c["key"]: c for c in json.loads((PAPER / "claims.json").read_text())["claims"]}
    hosm, at_shipped = study["claim_hosm_suppression"], claims["hosm_suppression"]["fraction"]
    assert_section_shows(
        heading, f"mixed at the shipped level ({100 * at_shipped:.0f} %)",
        f"it peaks at {100 * hosm.max():.1f} % near {sci(study.loc[hosm.idxmax(), 'scale'])}",
        f"falls to {100 * hosm.iloc[-1]:.0f} % at the stated ones")
    beyond = pd.read_csv(PAPER / "beyond_the_paper.csv").set_index(["noise", "observer",
                                                                      "controller"])
    ise_stated = beyond.loc[("stated", "HOSM", "DSMC"), "output_ise_mean"]
    assert_section_shows(heading, f"the HOSM/fused output ISE is {sci(ise_stated)} V^2 against "
                         "the printed 0.0175")
    # The disturbance estimate's error, as REPORT.md states it (generated from the study).
    import re

    report = (PAPER / "REPORT.md").read_text(encoding="utf-8")
    shipped, lowest = map(float, re.search(
        r"dhat \(fused input\) has an RMS error of (\S+) V .* goes from (\S+) V at scale 1e-06",
        report).groups())
    assert_section_shows("Disturbance estimate under noise (not in the paper)",
                         f"RMS error {shipped:.1f} V at the shipped noise",
                         f"{lowest:.2f} V even at 1e-6 of the stated covariances")


def test_the_paper_notes_physical_beam():
    """The 'physical beam' section of the paper notes: the finite-element frequencies
    against Table 1, the bare cantilever (analytic), the overhang's effect, the patches'
    modal gains (`smartbeam model --json`), the truncation's residual and the spillover
    runs (the scenarios' own seeds, ~3 s)."""
    import dataclasses
    import json

    from typer.testing import CliRunner

    import smartbeam as sb
    from smartbeam_cli.beam import Beam, assemble
    from smartbeam_cli.cli import app
    from smartbeam_cli.errors import SimulationError
    from tests.test_beam import BARE, EI, RHO_A, cantilever_roots, truncation_errors

    heading = "The physical beam (Section 2, Tables 1-2) against the printed model (Eq. 1)"
    physical = ROOT / "scenarios" / "physical"
    res = CliRunner().invoke(app, ["model", str(physical / "spillover_lqg.yaml"), "--json"])
    assert res.exit_code == 0, res.output
    plant = json.loads(res.stdout)["plant"]
    paper = plant["paper"]
    bare = cantilever_roots(2) ** 2 / (2 * np.pi * BARE.length**2) * np.sqrt(EI / RHO_A)
    fe = assemble()
    flush = [dataclasses.replace(p, length=BARE.length - p.position)
             if p.position + p.length > BARE.length else p for p in fe.patches]
    overhang = fe.frequencies_hz(1)[0] / assemble(Beam(), tuple(flush)).frequencies_hz(1)[0] - 1
    gains = plant["actuator_gains"]
    ratio = [m["smartbeam_hz"] / m["paper_hz"] for m in paper]
    from smartbeam_cli.plant import paper_beam

    eig = np.linalg.eigvals(paper_beam().A)
    eig = sorted(eig[eig.imag > 0], key=abs)
    assert_section_shows(
        heading, f"The ratios are {joined(ratio, '.2f', ' and ')}, as if the beam were "
        f"~{1 / np.mean(ratio) ** 2:.1f}x stiffer per unit mass",
        "The printed model's A has " + joined([abs(e) / (2 * np.pi) for e in eig], ".2f", " and ")
        + " Hz with damping " + joined([-e.real / abs(e) for e in eig], ".4f", " and "))
    assert_section_shows(
        heading,
        "{:.2f} and {:.2f} Hz against Table 1's 5.5 and 30.4 Hz".format(
            *(m["smartbeam_hz"] for m in paper)),
        "({:.1f} %, {:.1f} %; `smartbeam model`)".format(
            *(m["difference_percent"] for m in paper)),
        "The bare aluminium beam has {:.2f} and {:.2f} Hz".format(*bare),
        f"(it lowers the first frequency by {-100 * overhang:.1f} %)",
        f"modal gain on mode 1 is {sci(gains['disturbance'][0])} against "
        f"{sci(gains['disturbance'][1])} on mode 2 (the control patch at the root: "
        f"{sci(gains['control'][0])} and {sci(gains['control'][1])})")
    f = plant["frequencies_hz"]
    assert_section_shows(heading, f"whose modes 3-6 ({f[2]:.0f}-{f[5]:.0f} Hz) lie above the "
                         "50 Hz Nyquist frequency")
    err = truncation_errors()
    assert_section_shows(heading, f"({100 * min(err[2]):.0f}-{100 * max(err[2]):.0f} % with 2 "
                         f"modes, {100 * min(err[20]):.1f}-{100 * max(err[20]):.1f} % with 20")

    def attenuation(name, *overrides):
        return sb.run(physical / f"{name}.yaml", overrides=list(overrides)).metrics[
            "attenuation_db"]

    with pytest.raises(SimulationError, match="the run diverged"):
        attenuation("spillover_lqg", "controller.r=1e-5")
    assert_section_shows(
        heading, f"the loop attenuates the 6-mode beam by {attenuation('spillover_lqg'):.1f} dB "
        f"({attenuation('spillover_lqg', 'plant.modes=2'):.1f} dB on a 2-mode beam; designed on "
        f"all six: {attenuation('spillover_design_6_modes'):.1f} dB)",
        "while the 6-mode design keeps "
        f"{attenuation('spillover_design_6_modes', 'controller.r=1e-5'):.1f} dB")


def test_the_paper_notes_robustness_runs():
    """The HOSM + DSMC loop with a stuck sensor, and under converters and faults (the
    oracles' front end), against the LQR under the same front end (~2 s)."""
    import re

    import smartbeam as sb
    from smartbeam_cli.errors import SimulationError
    from tests.test_oracles import ADC, CONTROLLERS, FAULTS

    paper = ROOT / "scenarios" / "paper" / "hosm_fused.yaml"
    stuck = ["sensors.0.faults=[{kind: stuck, start: 3.0, duration: 2.0}]"]
    widest = "plant.state_bound=1e12"
    with pytest.raises(SimulationError, match="the run diverged"):
        sb.run(paper, overrides=stuck)
    y = sb.run(paper, overrides=[*stuck, widest]).result.y
    with pytest.raises(SimulationError, match="the run diverged") as diverged:
        sb.run(paper, overrides=[*ADC, *FAULTS, widest])
    when = re.search(r"\(t = (\S+) s\): observer \(state estimate\) exceeds the bound 1e\+12",
                     str(diverged.value)).group(1)
    x = sb.run(paper, overrides=[*ADC, *FAULTS, *CONTROLLERS["lqr"]]).result.x
    assert_section_shows("Discrete sliding-mode controller (Eqs. 15-20, Section 4)",
                         f"y reaching {sci(np.abs(y).max())} V by 10 s",
                         f"its state estimate passes that bound at {when} s",
                         f"keeps the state within {np.abs(x).max():.3f}")


@pytest.mark.extended
def test_the_paper_notes_uncertainty_study():
    """The paper notes' uncertainty study: the 2-mode beam's uncertain scenarios with
    their frequency spread set to 0 (1e-12), 1, 2, 5 and 10 %, 100 realisations a level
    (sb.run_many, the sweep's seeds; ~25 s)."""
    import smartbeam as sb

    spreads = [1e-12, 0.01, 0.02, 0.05, 0.1]
    medians, worse = {}, {}
    for name in ("uncertain_beam", "uncertain_beam_hosm"):
        runs = sb.run_many(ROOT / "scenarios" / "physical" / f"{name}.yaml", seeds=100,
                           grid={"plant.uncertainty.frequency": spreads})
        assert not runs["failed"].astype(bool).any()
        by = runs.groupby("plant.uncertainty.frequency")["attenuation_db"]
        medians[name] = by.median().to_numpy()
        worse[name] = by.apply(lambda db: 100 * (db < 0).mean()).to_numpy()
        assert np.all(np.diff(medians[name]) < 0)  # the wider the spread, the less it helps
    lqg, hosm = medians["uncertain_beam"], medians["uncertain_beam_hosm"]
    assert_section_shows(
        "The physical beam (Section 2, Tables 1-2) against the printed model (Eq. 1)",
        f"LQG {' / '.join(f'{m:.1f}' for m in lqg)} dB; HOSM + LQR "
        f"{' / '.join(f'{m:.1f}' for m in hosm)} dB, with {worse['uncertain_beam_hosm'][3]:.0f} "
        f"% and {worse['uncertain_beam_hosm'][4]:.0f} % of its realisations worse than the "
        f"open loop at 5 and 10 % (LQG: {worse['uncertain_beam'][3]:.0f} % and "
        f"{worse['uncertain_beam'][4]:.0f} %)")


def _last_run_table(heading: str) -> pd.DataFrame:
    """The first table under ``## heading`` in benchmarks/last_run.md."""
    import io

    text = (ROOT / "benchmarks" / "last_run.md").read_text(encoding="utf-8")
    lines = text[text.index(f"## {heading}"):].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    end = next((i for i in range(start, len(lines)) if not lines[i].startswith("|")),
               len(lines))
    body = [r for r in lines[start:end] if not set(r) <= set("|-: ")]
    table = pd.read_csv(io.StringIO("\n".join(r.strip("|") for r in body)), sep="|",
                        skipinitialspace=True, dtype=str).rename(columns=str.strip)
    table = table.apply(lambda column: column.str.strip())
    for name in table:
        numbers = pd.to_numeric(table[name].str.replace(",", ""), errors="coerce")
        if numbers.notna().all():
            table[name] = numbers
    return table


def test_the_benchmark_figures_the_docs_quote_are_the_last_runs():
    """Measured figures quoted in the docs are those of benchmarks/last_run.md, so that a
    new benchmark run that changes them fails here until the pages say the same."""
    tune = _last_run_table("tune")
    one = tune[tune["processes"] == 1]
    rate = one["trials/s"].astype(float)
    share = one["Optuna's share"].str.rstrip(" %").astype(float)
    assert_shows("docs/tune.md", f"in one process {rate.min():.1f}-{rate.max():.1f} trials/s, "
                 f"of which {share.min():.0f}-{share.max():.0f} % is Optuna's own time")
    jobs = tune[tune["candidates per batch"] == 8].set_index(["trials", "processes"])["trials/s"]
    assert_shows("docs/tune.md", f"256 trials, {jobs[(256, 2)]:.1f} trials/s with `--jobs 2` "
                 f"against {jobs[(256, 1)]:.1f} with one process; 64 trials, "
                 f"{jobs[(64, 2)]:.1f} against {jobs[(64, 1)]:.1f}")
    ns = _last_run_table("Exported C controller (bench_export.py)").set_index(
        ["loop", "precision"])["ns per sb_step"]
    hosm, lqg = ns[("HOSM + DSMC (the paper's)", "double")], ns[("LQG (Kalman + LQR)", "double")]
    assert_shows("docs/export.md", f"HOSM + DSMC loop took about {hosm:.0f} ns, and of the LQG "
                 f"(Kalman filter + LQR) about {lqg:.0f} ns")


def test_the_testing_pages_diverging_front_end():
    """docs/testing.md: the conventional observer + DSMC under the oracles' converters
    diverges on the main scenario, past the default bound and past the largest."""
    import re

    import smartbeam as sb
    from smartbeam_cli.errors import SimulationError
    from tests.test_oracles import ADC, OBSERVERS

    # A diverging loop amplifies rounding: when it passes a bound depends on the CPU
    # (3.22 and 3.67 s here, 3.42 and 3.87 s with OpenBLAS's Sandybridge kernels).
    for bound in ([], ["plant.state_bound=1e12"]):
        with pytest.raises(SimulationError, match="the run diverged") as diverged:
            sb.run(ROOT / "scenarios" / "fused_hosm.yaml",
                   overrides=[*OBSERVERS["luenberger"], *ADC, *bound])
        assert float(re.search(r"\(t = (\S+) s\)", str(diverged.value)).group(1)) < 4.0
    assert_shows("docs/testing.md", "passes the default bound and the largest a scenario may "
                 "set, 1e12, within 4 s")


def test_the_lqr_feed_forward_against_a_constant_drive():
    """docs/what-is-simulated.md: the LQR's one-step feed-forward against a persistent
    (constant) drive, on the LQG baseline, without and with it."""
    import smartbeam as sb

    db = [sb.run(ROOT / "scenarios" / "baselines" / "lqg_fused.yaml",
                 overrides=["excitation=[{kind: constant, amplitude: 0.4, duration: 10}]",
                            f"controller.feedforward={ff}"]).metrics["attenuation_db"]
          for ff in ("none", "measured")]
    assert db[1] < db[0]  # the feed-forward makes it worse
    assert_shows("docs/what-is-simulated.md", f"a constant 0.4 V drive gave {db[0]:.1f} dB "
                 f"without it and {db[1]:.1f} dB with the measured drive")


def test_a_quantised_sliding_mode_loop_amplifies_rounding():
    """docs/what-is-simulated.md: the HOSM + DSMC loop with 12-bit converters, run twice by
    the reference loop with the fusion weights changed by 1e-15 the second time."""
    import smartbeam as sb
    from smartbeam_cli.experiment import run

    exp = sb.load(ROOT / "scenarios" / "paper" / "hosm_fused.yaml",
                  ["sensors.0.adc={bits: 12, range: 0.05}",
                   "sensors.1.adc={bits: 12, range: 0.05}"])
    first, m1 = run(exp, 1, engine="reference")
    exp.loop.observer_input.weights = exp.loop.observer_input.weights * (1 + np.array(
        [1e-15, -1e-15]))
    second, m2 = run(exp, 1, engine="reference")
    state = np.linalg.norm(second.x[-1] - first.x[-1]) / np.linalg.norm(first.x[-1])
    # 1e-15 grew by thirteen orders of magnitude or more; how far depends on the CPU's
    # rounding (6 % here, 18 % with OPENBLAS_CORETYPE=Sandybridge).
    assert state > 0.01
    assert_shows("docs/what-is-simulated.md", "ends with states more than 1 % apart")
