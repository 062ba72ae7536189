"""Subspace identification (smartbeam identify) against known systems and the paper's plant.

References: a known system's own eigenvalues and Markov parameters (noise-free data must
give them back exactly), scipy's zero-order hold (the continuous model discretised again),
the scenario's true modes and sensor variances (noisy data), and the loop designed on the
true model (a loop designed on the identified one must attenuate nearly as well).
"""

import dataclasses
import json

import numpy as np
import pytest
import scipy.signal

from smartbeam_cli.errors import DesignError
from smartbeam_cli.identify import Model, fit, moesp, parse_inputs
from tests.doc_claims import assert_shows, joined, sci

PAPER = "scenarios/paper/hosm_fused.yaml"


def known_system(seed=0, n=4, m=2, ny=2):
    """A random stable, lightly damped system of two modes, and noise-free data of it."""
    rng = np.random.default_rng(seed)
    poles = []
    for r, th in ((0.98, 0.35), (0.95, 1.4)):
        poles += [r * np.exp(1j * th), r * np.exp(-1j * th)]
    # A real block-diagonal A with those poles, in random coordinates.
    blocks = [np.array([[p.real, -p.imag], [p.imag, p.real]]) for p in poles[::2]]
    T = rng.standard_normal((n, n))
    A = np.linalg.solve(T, scipy.linalg.block_diag(*blocks) @ T)
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((ny, n))
    u = rng.standard_normal((3000, m))
    _, y, _ = scipy.signal.dlsim((A, B, C, np.zeros((ny, m)), 0.01), u)
    return A, B, C, u, y


def markov(A, B, C, count=20):
    return np.array([C @ np.linalg.matrix_power(A, k) @ B for k in range(count)])


def test_noise_free_data_give_the_system_back_exactly():
    import scipy.linalg  # noqa: F401  (block_diag above)

    A, B, C, u, y = known_system()
    model = moesp(u, y, 4, 0.01)
    assert np.max(np.abs(np.sort_complex(np.linalg.eigvals(model.A))
                         - np.sort_complex(np.linalg.eigvals(A)))) < 1e-8
    # Coordinates are arbitrary; the Markov parameters C A^k B are not.
    expected = markov(A, B, C)
    assert np.max(np.abs(markov(model.A, model.B, model.C) - expected)) < 1e-8 * np.max(
        np.abs(expected))
    assert np.max(np.abs(model.simulate(u, model.x0) - y)) < 1e-8 * np.max(np.abs(y))
    assert fit(y, model.simulate(u, model.x0))["nrmse_fit"] == pytest.approx([100, 100])
    # The order shows: four singular values, then nothing.
    sv = model.singular_values
    assert sv[3] > 1e-3 * sv[0] and sv[4] < 1e-12 * sv[0]


def test_a_feedthrough_is_estimated_when_asked():
    A, B, C, u, y = known_system(seed=1)
    D = np.array([[0.3, -0.2], [0.1, 0.5]])
    model = moesp(u, y + u @ D.T, 4, 0.01, feedthrough=True)
    np.testing.assert_allclose(model.D, D, atol=1e-8)
    assert np.max(np.abs(moesp(u, y, 4, 0.01).D)) == 0.0  # by default D = 0


def test_the_continuous_model_discretises_back_to_the_identified_one():
    A, B, C, u, y = known_system(seed=2)
    model = moesp(u, y, 4, 0.01)
    Ac, Bc = model.continuous()
    Ad, Bd, *_ = scipy.signal.cont2discrete((Ac, Bc, model.C, model.D), 0.01, method="zoh")
    np.testing.assert_allclose(Ad, model.A, atol=1e-10)
    np.testing.assert_allclose(Bd, model.B, atol=1e-10)
    # A negative real pole has no real logarithm: no continuous model.
    odd = dataclasses.replace(model, A=np.diag([-0.5, 0.3, 0.2, 0.1]))
    assert odd.continuous() is None


def test_modes_are_the_eigenvalues_frequencies_and_damping():
    wn, zeta, tau = 2 * np.pi * 5.0, 0.02, 0.01
    s = -zeta * wn + 1j * wn * np.sqrt(1 - zeta**2)
    z = np.exp(s * tau)
    A = np.array([[z.real, -z.imag], [z.imag, z.real]])
    model = Model(A, np.ones((2, 1)), np.ones((1, 2)), np.zeros((1, 1)), tau, np.zeros(2),
                  np.ones(2))
    (mode,) = model.modes()
    assert mode["frequency_hz"] == pytest.approx(5.0, rel=1e-12)
    assert mode["damping_ratio"] == pytest.approx(0.02, rel=1e-10)


# ----------------------------------------------------- the paper's plant, from smartbeam

RECORD = ["excitation=[{kind: random, rms: 0.4, band: [0.5, 45], duration: 60, seed: 5}]",
          "loop.control_drive=[{kind: random, rms: 0.4, band: [0.5, 45], duration: 60}]",
          "controller={kind: none}"]


@pytest.fixture(scope="module")
def record():
    """60 s of the paper's beam with both actuators driven by independent noise
    (``loop.control_drive``), read by the shipped sensors with their noise: a smartbeam
    run, as ``smartbeam run`` makes it."""
    import smartbeam as sb

    run = sb.run(PAPER, overrides=RECORD)
    return run.experiment, run.result


def test_the_papers_plant_is_identified_from_noisy_smartbeam_data(record):
    ex, r = record
    u, y = np.column_stack([r.u, r.d]), r.z
    model = moesp(u, y, 4, ex.loop.plant.tau)
    # The true modes from the scenario's own plant.
    s = np.log(np.linalg.eigvals(ex.loop.plant.Phi)) / ex.loop.plant.tau
    s = np.sort_complex(s[s.imag > 0])
    true = [(abs(v) / (2 * np.pi), -v.real / abs(v)) for v in s]
    found = [(m["frequency_hz"], m["damping_ratio"]) for m in model.modes()]
    for (f, z), (f0, z0) in zip(found, true, strict=True):
        assert f == pytest.approx(f0, rel=0.005)
        assert z == pytest.approx(z0, rel=0.2)
    # A wrong order shows in the singular values: four above the noise floor, then flat.
    sv = model.singular_values
    assert sv[3] / sv[4] > 10 and sv[4] / sv[8] < 1.5
    # The residuals are the sensors' noise: their variance is the scenario's.
    resid = (y - model.simulate(u, model.x0)).var(axis=0)
    np.testing.assert_allclose(resid, ex.loop.sensors.variances, rtol=0.1)
    (f, z), (f0, z0) = zip(*found, strict=True), zip(*true, strict=True)
    assert_shows(
        "docs/identify.md",
        f"(measured: {joined(f, '.4f')} Hz against {joined(f0, '.4f')} Hz, damping "
        f"{joined(z, '.3g')} against {joined(z0, '.3g')})",
        f"({' and '.join(sci(v, 3) for v in resid)} V^2 against "
        f"{' and '.join(sci(v, 3) for v in ex.loop.sensors.variances)})")


def test_a_loop_designed_on_the_identified_model_works_on_the_true_plant(record):
    """An LQG designed on the identified model attenuates within 1 dB of the one designed
    on the true model (docs/identify.md quotes both).

    The paper's HOSM + DSMC (its c in the canonical coordinates) is far more sensitive to
    the identified model (docs/identify.md quotes both); it must still attenuate. Noise-free
    data (the record's true output) give the true model back, and the HOSM loop's
    attenuation with it.
    """
    import smartbeam as sb

    _, r = record
    u = np.column_stack([r.u, r.d])
    design = _design_model(u, r.z)
    lqg = ["observer={kind: kalman}", "controller={kind: lqr, r: 1e-3}"]
    true = sb.run(PAPER, overrides=lqg).metrics["attenuation_db"]
    ident = sb.run(PAPER, overrides=[*lqg, design]).metrics["attenuation_db"]
    assert abs(ident - true) < 1.0, (true, ident)
    hosm_true = sb.run(PAPER).metrics["attenuation_db"]
    hosm = sb.run(PAPER, overrides=[design]).metrics["attenuation_db"]
    assert hosm > 1.0
    exact = sb.run(PAPER, overrides=[_design_model(u, r.y[:, None])]).metrics["attenuation_db"]
    assert exact == pytest.approx(hosm_true, abs=1e-6)
    assert_shows("docs/identify.md", f"of the one designed on the true model ({ident:.2f} "
                 f"against {true:.2f} dB)", f"{hosm:.2f} dB against {hosm_true:.2f} dB on this "
                 f"record", f"though noise-free data give {exact:.4f} dB exactly")


def _design_model(u, y):
    """The override that designs the loop on the model identified from (u, y)."""
    import yaml

    from smartbeam_cli.identify import model_yaml, study

    outputs = [f"y{i}" for i in range(y.shape[1])]
    model, doc = study(u, y, 0.01, 4, [("u", "u"), ("d", "d")], outputs)
    plant = yaml.safe_load(model_yaml(model, doc, "record.csv"))["plant"]
    return "design_model=" + json.dumps({k: v for k, v in plant.items() if k != "tau"})


# ------------------------------------------------------------------- the command

def _cli(*args):
    from typer.testing import CliRunner

    from smartbeam_cli.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def test_identify_writes_a_plant_block_a_scenario_runs(record, tmp_path):
    import smartbeam as sb

    _, r = record
    r.to_pandas().to_csv(tmp_path / "rec.csv", index=False)
    done = _cli("identify", tmp_path / "rec.csv", "--input", "u", "--input", "d",
                "--output", "z_sensor_I", "--output", "z_sensor_II", "--order", 4,
                "--out", tmp_path / "out", "--json")
    assert done.exit_code == 0, done.output
    folder = tmp_path / "out" / "identify-rec"
    assert {"model.yaml", "identify.json", "fig_frf.png", "fig_singular_values.png",
            "fig_validation.png"} <= {p.name for p in folder.iterdir()}
    doc = json.loads((folder / "identify.json").read_text())
    assert doc["tau"] == 0.01 and doc["samples"] == {"estimation": 4200, "validation": 1800}
    assert min(doc["fit_validation"]["vaf"]) > 80
    # model.yaml is a plant block as is: a scenario runs on it.
    text = (folder / "model.yaml").read_text()
    run = sb.run(PAPER, overrides=[f"plant={json.dumps(_plant(text))}"])
    assert np.isfinite(run.metrics["attenuation_db"])
    # Its comment: the second sensor's row differs from the first's only by the noise.
    import re

    off = re.search(r"# z_sensor_II: row .* \((\S+) from the first", text).group(1)
    assert float(off) < 0.01
    assert_shows("docs/identify.md", f"only by the noise: {off} above")


def _plant(text):
    import yaml

    return yaml.safe_load(text)["plant"]


@pytest.mark.parametrize(("rows", "args", "message"), [
    ("t,u,y\n0,1,2\n0.01,x,3\n", ["--input", "u", "--output", "y"],
     "line 3: u = 'x' is not a finite number"),
    ("t,u,y\n0,1,2\n", ["--input", "u", "--output", "nope"], "has no column 'nope'"),
    ("t,u,y\n0,1,2\n0.01,1,2\n0.02,1,2\n0.04,1,2\n0.05,1,2\n",
     ["--input", "u", "--output", "y"], "line 5: samples are not evenly spaced"),
    ("t,u,y\n" + "".join(f"{k / 100},1,{k}\n" for k in range(400)),
     ["--input", "u", "--output", "y"], "--input: the input 'u' is constant: it excites "
     "nothing (a smartbeam run has u = 0 without a controller"),
    ("t,u,y\n" + "".join(f"{k / 100},{k % 7},1\n" for k in range(400)),
     ["--input", "u", "--output", "y"], "--output: the output 'y' is constant"),
    ("t,u,y\n" + "".join(f"{k / 100},{k % 7},{k % 5}\n" for k in range(400)),
     ["--input", "u", "--output", "u"], "--output: the column 'u' is both an input and an output"),
    ("t,u,d,y\n" + "".join(f"{k / 100},{k % 7},{2 * (k % 7)},{k % 5}\n" for k in range(400)),
     ["--input", "u", "--input", "d", "--output", "y"], "--input: the inputs are collinear"),
    ("t,u,y,y\n0,1,2,3\n0.01,2,3,4\n", ["--input", "u", "--output", "y"],
     "DATA: line 1: the column 'y' appears twice"),
    ("t,u,d,w,y\n0,1,2,3,4\n", ["--input", "u", "--input", "d", "--input", "w", "--output",
                                 "y"], "--input: a plant has 2 inputs"),
    ("t,u,y\n0,1,2\n", ["--input", "u", "--output", "y"], "DATA: needs at least two rows"),
    ("t,u,y\n0,1,2\n0.01,2,3\n", ["--input", "w=u", "--output", "y"],
     "--input: role must be one of ('u', 'd')"),
    ("t,u,y\n" + "".join(f"{k / 100},{k % 7},{k}\n" for k in range(30)),
     ["--input", "u", "--output", "y"],
     "--order: the estimation part (21 of 30 samples): 21 samples are too few for a "
     "horizon of 20"),
    # --tau beside a time column that says otherwise: not silently the one or the other.
    ("t,u,y\n" + "".join(f"{k / 1000},{k % 7},{k % 5}\n" for k in range(400)),
     ["--input", "u", "--output", "y", "--tau", "0.01"],
     "--tau: 0.01 s, but the time column 't' steps by 0.001 s: give one of the two"),
])
def test_bad_data_is_one_line_naming_file_key_and_line_exit_2(tmp_path, rows, args, message):
    path = tmp_path / "data.csv"
    path.write_text(rows)
    done = _cli("identify", path, *args, "--order", 2, "--out", tmp_path / "out")
    assert done.exit_code == 2, done.output
    assert message in done.output and done.output.startswith(f"error: {path}: ")
    assert done.output.count(str(path)) == 1 and len(done.output.strip().splitlines()) == 1
    assert "Traceback" not in done.output and not (tmp_path / "out").exists()


def test_tau_beside_an_agreeing_or_no_time_column_is_taken(tmp_path):
    """--tau with a time column that steps by it, or with no time column at all, runs."""
    body = "".join(f"{k % 7},{(k * 3) % 11}\n" for k in range(400))
    (tmp_path / "timed.csv").write_text("t,u,y\n" + "".join(
        f"{k / 100},{line}" for k, line in enumerate(body.splitlines(keepends=True))))
    (tmp_path / "bare.csv").write_text("u,y\n" + body)
    for name in ("timed", "bare"):
        done = _cli("identify", tmp_path / f"{name}.csv", "--input", "u", "--output", "y",
                    "--order", 2, "--tau", 0.01, "--out", tmp_path / name, "--json")
        assert done.exit_code == 0, done.output
        assert json.loads(done.stdout)["tau"] == 0.01


def test_input_roles():
    assert parse_inputs(["a", "b"]) == [("a", "u"), ("b", "d")]
    assert parse_inputs(["d", "x"]) == [("d", "d"), ("x", "u")]
    assert parse_inputs(["d=force", "u=volts"]) == [("force", "d"), ("volts", "u")]
    with pytest.raises(DesignError, match="given twice"):
        parse_inputs(["u=a", "u=b"])


def test_short_records_tiny_units_and_no_validation_part_work(tmp_path):
    """A 15 s record (fewer samples than a Welch segment), outputs of 1e-200 V and the
    whole record for estimation: identified, with the figures."""
    A, B, C, u, y = known_system(seed=3)
    import pandas as pd

    for name, rows, scale, validation in (("short", 1300, 1.0, "0.3"),
                                          ("tiny", 3000, 1e-200, "0")):
        frame = pd.DataFrame({"t": np.arange(rows) * 0.01, "u": u[:rows, 0], "d": u[:rows, 1],
                              "y1": scale * y[:rows, 0], "y2": scale * y[:rows, 1]})
        frame.to_csv(tmp_path / f"{name}.csv", index=False, float_format="%.17g")
        done = _cli("identify", tmp_path / f"{name}.csv", "--input", "u", "--input", "d",
                    "--output", "y1", "--output", "y2", "--order", 4, "--validation",
                    validation, "--out", tmp_path / "out", "--json")
        assert done.exit_code == 0, done.output
        doc = json.loads(done.output)
        found = sorted(m["frequency_hz"] for m in doc["modes"])
        true = sorted(abs(np.log(z)) / (2 * np.pi * 0.01)
                      for z in np.linalg.eigvals(A) if z.imag > 0)
        np.testing.assert_allclose(found, true, rtol=1e-6)
        assert "fig_frf.png" in doc["files"]


def test_the_control_drive_is_the_applied_input_and_the_plant_responds_to_both(record):
    """The record's u is the drive alone (no controller), and y is the plant's response to
    u and d together, computed here by scipy's dlsim from the plant's matrices."""
    ex, r = record
    p = ex.loop.plant
    np.testing.assert_array_equal(r.u, ex.control_drive)
    assert np.std(r.u) == pytest.approx(0.4, rel=1e-9)  # its own rms, exactly
    assert abs(np.corrcoef(r.u, r.d)[0, 1]) < 0.05  # its own stream, not the excitation's
    _, y, _ = scipy.signal.dlsim((p.Phi, np.hstack([p.Gamma, p.E_d]), p.C, np.zeros((1, 2)),
                                  p.tau), np.column_stack([r.u, r.d]))
    np.testing.assert_allclose(r.y, y[:, 0], rtol=0, atol=1e-12 * np.max(np.abs(y)))


def test_the_control_drive_runs_in_the_reference_loop_only():
    import smartbeam as sb
    from smartbeam_cli.errors import SmartbeamError

    long = [RECORD[0].replace("duration: 60", "duration: 100"),
            RECORD[1].replace("duration: 60", "duration: 100"), RECORD[2]]
    assert sb.run(PAPER, overrides=long).engine == "reference"  # 10,000 samples: still
    with pytest.raises(SmartbeamError, match="--engine: loop.control_drive runs in the "
                                             "reference loop only"):
        sb.run(PAPER, overrides=RECORD, engine="compiled")
    with pytest.raises(SmartbeamError, match="loop.control_drive: lasts 5000 samples, the "
                                             "excitation 6000"):
        sb.load(PAPER, overrides=[RECORD[0], RECORD[1].replace("60}", "50}"), RECORD[2]])
    with pytest.raises(SmartbeamError, match=r"loop.control_drive.0.band"):
        sb.load(PAPER, overrides=[RECORD[0], RECORD[1].replace("[0.5, 45]", "[0.5, 60]"),
                                  RECORD[2]])


# ----------------------------------------------------- identify --frf: a modal fit

def _true_modes(plant):
    s = np.log(np.linalg.eigvals(plant.Phi)) / plant.tau
    return sorted((abs(v) / (2 * np.pi), -v.real / abs(v)) for v in s if v.imag > 0)


def test_the_modal_fit_gives_an_exact_discrete_response_back():
    from smartbeam_cli import frf
    from smartbeam_cli.experiment import build, case
    from smartbeam_cli.identify import modal_fit
    from smartbeam_cli.scenario import load_scenario

    c = case(build(load_scenario(PAPER)))
    f = np.geomspace(1, 45, 120)
    h = frf.analytic(frf.open_loop_case(c), f).response
    doc = modal_fit(f, h, 2, tau=0.01)
    got = [(m["frequency_hz"], m["damping_ratio"]) for m in doc["modes"]]
    np.testing.assert_allclose(got, _true_modes(c.loop.plant), rtol=1e-9)
    assert doc["relative_rms_error"] < 1e-12
    # Fitted as if it were continuous, the same response gives biased damping ratios.
    biased = [m["damping_ratio"] for m in modal_fit(f, h, 2)["modes"]]
    assert abs(biased[1] / got[1][1] - 1) > 0.05
    assert_shows("docs/identify.md", f"(measured: {joined(biased, '.2g')} from an exact response)")


def test_the_modal_fit_gives_an_exact_continuous_response_back():
    from smartbeam_cli.identify import modal_fit

    f = np.linspace(0.5, 60, 300)
    s = 2j * np.pi * f
    h = sum(g / (s**2 + 2 * z * (2 * np.pi * fn) * s + (2 * np.pi * fn) ** 2)
            for g, fn, z in ((3.0, 4.0, 0.03), (-1.5, 22.0, 0.005)))
    doc = modal_fit(f, h, 2)
    got = [(m["frequency_hz"], m["damping_ratio"]) for m in doc["modes"]]
    np.testing.assert_allclose(got, [(4.0, 0.03), (22.0, 0.005)], rtol=1e-9)


def test_identify_frf_fits_smartbeams_own_noisy_h1(tmp_path):
    """smartbeam frf --method random (H1 of a random drive, with the sensor noise), then
    identify --frf: the modes within 0.5 % and their damping within 20 %."""
    from smartbeam_cli.experiment import build
    from smartbeam_cli.scenario import load_scenario

    done = _cli("frf", PAPER, "--method", "random", "--out", tmp_path / "frf")
    assert done.exit_code == 0, done.output
    done = _cli("identify", "--frf", tmp_path / "frf" / "frf.csv", "--modes", 2, "--tau", 0.01,
                "--out", tmp_path / "out", "--json")
    assert done.exit_code == 0, done.output
    doc = json.loads(done.output)
    true = _true_modes(build(load_scenario(PAPER)).loop.plant)
    for m, (f0, z0) in zip(doc["modes"], true, strict=True):
        assert m["frequency_hz"] == pytest.approx(f0, rel=0.005)
        assert m["damping_ratio"] == pytest.approx(z0, rel=0.2)
    assert {"frf_fit.json", "fig_frf_fit.png"} <= set(doc["files"])
    f, z = zip(*[(m["frequency_hz"], m["damping_ratio"]) for m in doc["modes"]], strict=True)
    f0, z0 = zip(*true, strict=True)
    assert_shows("docs/identify.md", f"gives {joined(f, '.4f')} Hz and damping "
                 f"{joined(z, '.3g')} against {joined(f0, '.4f')} Hz and {joined(z0, '.3g')}")


@pytest.mark.parametrize(("args", "message"), [
    (["--modes", 2], "a record needs --input, --output, --order"),
    (["--frf", "{f}"], "--modes: give the number of modes to fit"),
    (["--frf", "{f}", "--modes", 40], "--modes: 5 frequencies are too few for 40 modes"),
    (["--frf", "{f}", "--modes", 1, "--tau", 0.1], "--tau: the frequencies reach 9 Hz, at or "
     "above the Nyquist frequency 5 Hz"),
])
def test_bad_frf_input_is_one_line_exit_2(tmp_path, args, message):
    path = tmp_path / "frf.csv"
    path.write_text("frequency_hz,open_loop_magnitude_db,open_loop_phase_deg\n"
                    + "".join(f"{k},{-k},{-10 * k}\n" for k in (1, 3, 5, 7, 9)))
    args = [str(a).replace("{f}", str(path)) for a in args]
    extra = [] if "--frf" in args else [path]
    done = _cli("identify", *extra, *args, "--out", tmp_path / "out")
    assert "give either" in _cli("identify", "--modes", 2).output
    assert done.exit_code == 2, done.output
    assert message in done.output and "Traceback" not in done.output
    assert not (tmp_path / "out").exists()


@pytest.mark.extended
def test_the_records_the_identify_page_quotes():
    """docs/identify.md's measured claims beyond the one record, over five other records
    (40-200 s, drives of 0.2 and 0.4 V rms): an LQG designed on each identified model
    attenuates within 1 dB of the one designed on the true model, while the paper's HOSM +
    DSMC spreads over the quoted range, worse than the open loop on some; and a
    closed-loop record (the paper's loop running, no separate drive) gives biased modes
    (~15 s)."""
    import smartbeam as sb

    def record(duration, rms, seed, control_drive=True):
        segment = f"[{{kind: random, rms: {rms}, band: [0.5, 45], duration: {duration}"
        overrides = [f"excitation={segment}, seed: {seed}}}]"]
        if control_drive:
            overrides += [f"loop.control_drive={segment}}}]", "controller={kind: none}"]
        run = sb.run(PAPER, overrides=overrides)
        return np.column_stack([run.result.u, run.result.d]), run.result.z

    def attenuation(overrides):
        return sb.run(PAPER, overrides=overrides).metrics["attenuation_db"]

    lqg = ["observer={kind: kalman}", "controller={kind: lqr, r: 1e-3}"]
    lqg_true = attenuation(lqg)
    hosm = []
    for r in ((40, 0.4, 1), (100, 0.4, 2), (200, 0.4, 3), (60, 0.2, 4), (120, 0.2, 5)):
        design = _design_model(*record(*r))
        assert abs(attenuation([*lqg, design]) - lqg_true) < 1.0, r
        hosm.append(attenuation([design]))
    worse = sum(db < 0 for db in hosm)
    u, y = record(60, 0.4, 5, control_drive=False)
    closed = sorted(m["frequency_hz"] for m in moesp(u, y, 4, 0.01).modes())
    for true in (5.5411, 30.3894):  # none of the beam's modes is found
        assert min(abs(f / true - 1) for f in closed) > 0.02, closed
    assert_shows("docs/identify.md",
                 f"but from {min(hosm):.1f} to {max(hosm):.1f} dB on five others",
                 f"worse than the open loop on {worse} of them",
                 f"(measured: the paper's loop, driven by 60 s of random disturbance, gave an "
                 f"order-4 model with modes at {joined(closed, '.1f', ', ')} Hz, none of them the "
                 "beam's)")


# ----------------------------------------- what the identified model reports (mutation run)

def _model(A, B, C, D, tau=0.01):
    A = np.atleast_2d(np.asarray(A, dtype=float))
    return Model(A=A, B=np.asarray(B, float), C=np.asarray(C, float), D=np.asarray(D, float),
                 tau=tau, x0=np.zeros(len(A)), singular_values=np.ones(len(A)))


def test_fit_percentages_follow_their_definitions():
    """NRMSE fit and VAF of each output, computed here from their definitions, for
    outputs of very different scales (one with an offset, one of 1e-200 V, which must
    not underflow) and a model output given flat for a single output; a constant output
    has no fit (None), without a numpy warning."""
    import warnings

    k = np.arange(300)
    y = np.column_stack([3e-6 * np.sin(k / 7), 50 + np.cos(k / 5), 1e-200 * np.sin(k / 3)])
    y_model = y + np.random.default_rng(3).normal(size=y.shape) * [1e-6, 0.3, 4e-201]
    got = fit(y, y_model)
    for j, unit in enumerate([1e-6, 1.0, 1e-200]):  # both are ratios: any unit will do
        e, dev = (y[:, j] - y_model[:, j]) / unit, (y[:, j] - y[:, j].mean()) / unit
        nrmse = 100 * (1 - np.sqrt(np.sum(e ** 2)) / np.sqrt(np.sum(dev ** 2)))
        vaf = 100 * (1 - np.var(e) / np.var(dev))
        assert got["nrmse_fit"][j] == pytest.approx(nrmse, rel=1e-10)
        assert got["vaf"][j] == pytest.approx(vaf, rel=1e-10)
    assert 0 < got["nrmse_fit"][1] < got["vaf"][1] < 100  # a noisy fit: both below 100 %
    alone = fit(y[:, 1], y_model[:, 1])  # one output, given flat
    assert alone["nrmse_fit"] == pytest.approx([got["nrmse_fit"][1]], rel=1e-12)
    assert alone["vaf"] == pytest.approx([got["vaf"][1]], rel=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        flat = fit(np.column_stack([y[:, 1], np.full(300, 2.0)]),
                   np.column_stack([y_model[:, 1], np.full(300, 2.1)]))
    assert flat["nrmse_fit"][1] is None and flat["vaf"][1] is None
    with warnings.catch_warnings():  # a constant output fitted exactly: 0 / 0, no warning
        warnings.simplefilter("error")
        exact = fit(np.full(300, 2.0), np.full(300, 2.0))
    assert exact == {"nrmse_fit": [None], "vaf": [None]}
    assert flat["nrmse_fit"][0] == pytest.approx(got["nrmse_fit"][1], rel=1e-12)


def test_the_models_frequency_response_is_scipys():
    """C (zI - A)^-1 B + D on the unit circle, z = exp(2 pi j f tau), against
    scipy.signal.dfreqresp of each input-output pair (a two-input, two-output model
    with a direct term)."""
    rng = np.random.default_rng(5)
    A = np.array([[0.95, 0.2, 0.0], [-0.2, 0.95, 0.0], [0.0, 0.0, 0.6]])
    B, C, D = rng.normal(size=(3, 2)), rng.normal(size=(2, 3)), rng.normal(size=(2, 2))
    model = _model(A, B, C, D, tau=0.002)
    f = np.array([0.3, 5.0, 31.0, 120.0, 249.0])
    H = model.response(f)
    assert H.shape == (5, 2, 2)
    for i in range(2):
        for j in range(2):
            _, h = scipy.signal.dfreqresp((A, B[:, [j]], C[[i]], D[[i]][:, [j]], 0.002),
                                          w=2 * np.pi * f * 0.002)
            np.testing.assert_allclose(H[:, i, j], h, rtol=1e-11, atol=1e-13)


def test_the_models_modes_one_per_pair_and_each_real_pole():
    """A 5 Hz pair of damping 0.02, a slow real pole (s = -0.5 rad/s: damping 1) and an
    integrator (z = 1: frequency 0, no damping), discretised exactly: each pair once
    (its upper half), each real pole, lowest frequency first."""
    tau, wn, zeta = 0.01, 2 * np.pi * 5.0, 0.02
    s = -zeta * wn + 1j * wn * np.sqrt(1 - zeta**2)
    z = np.exp(s * tau)
    A = np.zeros((4, 4))
    A[:2, :2] = [[z.real, -z.imag], [z.imag, z.real]]
    A[2, 2], A[3, 3] = np.exp(-0.5 * tau), 1.0
    modes = _model(A, np.ones((4, 1)), np.ones((1, 4)), np.zeros((1, 1)), tau).modes()
    assert [m["frequency_hz"] for m in modes] == pytest.approx([0.0, 0.5 / (2 * np.pi), 5.0],
                                                               rel=1e-12, abs=1e-12)
    assert np.isnan(modes[0]["damping_ratio"])
    assert modes[1]["damping_ratio"] == pytest.approx(1.0, rel=1e-12)
    assert modes[2]["damping_ratio"] == pytest.approx(zeta, rel=1e-10)
    assert modes[2]["eigenvalue"] == pytest.approx([z.real, z.imag], rel=1e-12)


@pytest.mark.parametrize(("eigenvalues", "real"), [
    ((0.5, 0.8), True), ((0.0, 0.5), False), ((-0.3, 0.5), False), ((1.0, 0.5), False)])
def test_the_continuous_equivalent_exists_where_a_real_logarithm_does(eigenvalues, real):
    """Real poles in (0, 1): the zero-order-hold equivalent, which scipy's cont2discrete
    takes back to (A, B); a pole at 0 or on the negative real axis (no real logarithm)
    or at 1 (an integrator): none."""
    A, B = np.diag(eigenvalues), np.array([[1.0], [2.0]])
    got = _model(A, B, np.ones((1, 2)), np.zeros((1, 1)), tau=0.01).continuous()
    if not real:
        assert got is None
        return
    Ac, Bc = got
    np.testing.assert_allclose(Ac, np.diag(np.log(eigenvalues)) / 0.01, rtol=1e-12)
    Ad, Bd, *_ = scipy.signal.cont2discrete((Ac, Bc, np.ones((1, 2)), np.zeros((1, 1))),
                                            0.01, method="zoh")
    np.testing.assert_allclose(Ad, A, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Bd, B, rtol=1e-12)


def _first_order_record(N, seed=11):
    """u (N, 1) and the output of x+ = 0.9 x + 0.5 u, y = 2 x, from rest."""
    u = np.random.default_rng(seed).normal(size=(N, 1))
    x, y = 0.0, np.empty((N, 1))
    for k in range(N):
        y[k, 0] = 2 * x
        x = 0.9 * x + 0.5 * u[k, 0]
    return u, y


@pytest.mark.parametrize(("horizon", "shortest"), [(None, 119), (5, 29)])
def test_the_shortest_record_a_horizon_takes_and_a_first_order_model(horizon, shortest):
    """MOESP with horizon s needs N >= 2 s (m + l) + 2 s - 1 samples (one input, one
    output: 119 at the default s = 20, 29 at s = 5); at exactly that many a first-order
    system is identified (its pole 0.9 and its frequency response), one fewer is refused
    naming the need and the option to change."""
    u, y = _first_order_record(shortest)
    model = moesp(u, y, order=1, tau=0.01, horizon=horizon)
    assert np.linalg.eigvals(model.A) == pytest.approx([0.9], rel=1e-8)
    f = np.array([0.5, 10.0, 40.0])
    want = 2 * 0.5 / (np.exp(2j * np.pi * f * 0.01) - 0.9)
    np.testing.assert_allclose(model.response(f)[:, 0, 0], want, rtol=1e-7)
    with pytest.raises(DesignError, match=f"{shortest - 1} samples are too few .*need at "
                                          f"least {shortest};") as err:
        moesp(*_first_order_record(shortest - 1), order=1, tau=0.01, horizon=horizon)
    assert err.value.key == ("--order" if horizon is None else "--horizon")


@pytest.mark.parametrize(("order", "horizon", "message"), [
    (0, None, "must be at least 1, got 0"), (2, 2, "must exceed the order 2, got 2")])
def test_an_order_below_one_or_a_horizon_not_above_it_is_refused(order, horizon, message):
    u, y = _first_order_record(400)
    with pytest.raises(DesignError, match=message):
        moesp(u, y, order=order, tau=0.01, horizon=horizon)


def test_the_model_simulates_from_the_state_it_is_given():
    """Model.simulate from x0 (and from rest by default) against the plain recurrence."""
    A = np.array([[0.9, 0.3], [-0.3, 0.9]])
    B, C, D = np.array([[1.0], [0.5]]), np.array([[1.0, -2.0]]), np.array([[0.25]])
    model = _model(A, B, C, D)
    u = np.random.default_rng(2).normal(size=(50, 1))
    for x0 in (np.array([3.0, -1.0]), None):
        x, want = np.zeros(2) if x0 is None else x0.copy(), []
        for k in range(50):
            want.append(C @ x + D @ u[k])
            x = A @ x + B @ u[k]
        got = model.simulate(u) if x0 is None else model.simulate(u, x0)
        np.testing.assert_allclose(got, np.array(want), rtol=1e-12, atol=1e-12)


def test_a_small_signal_is_not_a_constant_one_and_a_constant_one_is_named():
    """A millivolt input (and output) identifies the same system as a volt one: only a
    signal with no deviation at all is refused, under the option that gives it."""
    u, y = _first_order_record(400)
    small = moesp(1e-3 * u, 1e-3 * y, order=1, tau=0.01)
    assert np.linalg.eigvals(small.A) == pytest.approx([0.9], rel=1e-8)
    f = np.array([1.0, 20.0])
    np.testing.assert_allclose(small.response(f), moesp(u, y, order=1, tau=0.01).response(f),
                               rtol=1e-7)
    for args, key in (((np.ones_like(u), y), "--input"), ((u, np.full_like(y, 3.0)), "--output")):
        with pytest.raises(DesignError, match="is constant") as err:
            moesp(*args, order=1, tau=0.01)
        assert err.value.key == key


def test_the_default_horizon_is_twice_the_order_from_order_eleven():
    """The default horizon is max(2 n, 20): 22 block rows at order 11, which needs
    2 * 22 * (1 + 1) + 2 * 22 - 1 = 131 samples of one input and one output."""
    with pytest.raises(DesignError, match="130 samples are too few for a horizon of 22 block "
                                          "rows .need at least 131;"):
        moesp(*_first_order_record(130), order=11, tau=0.01)
