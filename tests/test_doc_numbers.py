"""Numbers the docs quote that smartbeam computes, recomputed here (issue 28).

Each claim is the text a page shows, formatted here from its source: the committed
reproduction (``results/paper/``, itself checked by ``smartbeam reproduce --check`` and the
change detector), a run or a frequency response computed in the test, or the paper's
continuous model through numpy. When a number changes, the test names the page and the
text it should now show. Whitespace is collapsed, so a claim may wrap in the page.
"""

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "results" / "paper"


def page(name: str) -> str:
    return re.sub(r"\s+", " ", (ROOT / name).read_text(encoding="utf-8"))


def assert_shows(name: str, *claims: str) -> None:
    text = page(name)
    missing = [c for c in claims if c not in text]
    assert not missing, f"{name} should show: {missing}"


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


@pytest.mark.extended
def test_the_noise_free_frequency_response_at_the_modes_is_the_one_quoted(tmp_path):
    """The metrics page's noise-free `smartbeam frf` attenuation at the two modes, for the
    paper's HOSM and conventional fused loops (the CLI's --json, ~5 s each)."""
    import json

    from typer.testing import CliRunner

    from smartbeam_cli.cli import app

    modes = {}
    for name in ("hosm_fused", "conventional_fused"):
        res = CliRunner().invoke(app, ["frf", str(ROOT / "scenarios" / "paper" / f"{name}.yaml"),
                                       "--points", "8", "--json", "--out", str(tmp_path / name)])
        assert res.exit_code == 0, res.output
        modes[name] = [m["attenuation_db"] for m in json.loads(res.stdout)["modes"]]
    hosm, conventional = modes["hosm_fused"], modes["conventional_fused"]
    assert_shows("docs/metrics.md",
                 f"first mode {hosm[0]:.1f} dB (HOSM) and {conventional[0]:.1f} dB "
                 f"(conventional), at the second {hosm[1]:.1f} dB and {conventional[1]:.1f} dB")


def sci(x: float) -> str:
    """``x`` as the docs write it: two significant digits, ``-1.1e-4`` (no padded exponent)."""
    mantissa, exponent = f"{x:.1e}".split("e")
    return f"{mantissa}e{int(exponent)}"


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
