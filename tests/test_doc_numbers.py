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

from tests.doc_claims import ROOT, assert_shows, sci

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
    import smartbeam_cli as sb

    db = sb.run(ROOT / "scenarios" / "fused_hosm.yaml").metrics["attenuation_db"]
    assert_shows("docs/metrics.md", f"reduces the output ISE by {db:.1f} dB",
                 f"HOSM/fused {db:+.1f} dB there")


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
