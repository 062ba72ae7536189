"""The exported C controller in the loop (software in the loop) against the reference loop.

Every block combination of the engines' registry (tests/test_batch.py: every observer,
controller and input variant, and every hardware block with two observers) is exported,
compiled with the system C compiler under -Werror, and run as the loop's digital part:
fed the compiled engine's readings, the C step must give that engine's numbers bit for
bit (the same operations in the same order), and in the loop every recorded signal must
equal the reference loop's to 1e-12 of its size. A kind
registered without a C form fails here the moment it is registered.
"""

import shutil

import numpy as np
import pytest

from smartbeam_cli import export
from smartbeam_cli.batch import simulate_one
from smartbeam_cli.engine import simulate

from .test_batch import (
    COMBOS,
    CONTROLLER_SETS,
    HARDWARE,
    HARDWARE_OBSERVERS,
    INPUTS,
    OBSERVER_SETS,
    SIGNALS,
    assert_signals_agree,
    case_for,
    reference,
)

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")


def in_the_loop(case, seed=7, precision="double"):
    controller = export.compiled(case.loop, case.x_hat0, precision)
    return simulate(case.loop, case.disturbance, np.random.default_rng(seed), case.x0,
                    case.x_hat0, case.state_bound, case.segments, controller=controller)


#: Where the reference loop itself differs from the compiled engine by more than 1e-12: the
#: rate-limited vector Kalman filter amplifies the difference between numpy's (BLAS)
#: grouping of the 5 x 5 products and a left-to-right sum to 8.1e-12 of x here (the
#: compiled engine shows the same 8.1e-12); BLAS's grouping depends on the CPU, hence the
#: margin.
REFERENCE_RTOL = {("limits", "kalman_vector_walk"): 1e-10}


def replay(case, recorded):
    """The compiled C step fed the readings of a recorded run, sample by sample.

    Returns the step's outputs as the run's signals: the applied u(k) (its command of
    sample k - delay), and x_hat, u_command, s, y_meas, innovation and d_hat.
    """
    controller = export.compiled(case.loop, case.x_hat0)
    N, delay = len(case.disturbance), case.loop.actuation.delay
    out = {name: np.full(N, np.nan) for name in ("u", "u_command", "s", "y_meas",
                                                  "innovation", "d_hat")}
    out["x_hat"] = np.zeros((N, case.loop.model.n))
    for k in range(N):
        v = controller.step(recorded.z[k], case.disturbance[k])
        if k + delay < N:
            out["u"][k + delay] = v
        for name in ("x_hat", "u_command", "s", "y_meas", "innovation"):
            out[name][k] = getattr(controller, name)
        if k > 0:
            out["d_hat"][k - 1] = controller.d_hat
    out["u"][:delay] = 0.0
    return out


def assert_same_run(case, key=()):
    """The C step against the compiled engine (bit for bit) and the reference loop."""
    # Fed the compiled engine's own readings, the C step computes its numbers exactly: the
    # same operations in the same order (no BLAS on either side, no fused multiply-add).
    fast = simulate_one(case, seed=7)
    got = replay(case, fast)
    for name, value in got.items():
        expected = getattr(fast, name)
        if name == "d_hat":  # the last one needs the reading after the last sample
            value, expected = value[:-1], expected[:-1]
        np.testing.assert_array_equal(value, expected, err_msg=name)
    # In the loop, against the reference loop, whose products numpy groups its own way.
    ref = reference(case, seed=7)
    sil = in_the_loop(case)
    rtol = REFERENCE_RTOL.get(key, 1e-12)
    assert_signals_agree(ref, sil, rtol=rtol)
    np.testing.assert_allclose(sil.u_command, ref.u_command, rtol=0,
                               atol=rtol * np.max(np.abs(ref.u_command)))
    assert sil.saturation_fraction == ref.saturation_fraction
    if ref.rejected_fraction is not None:
        np.testing.assert_array_equal(sil.rejected_fraction, ref.rejected_fraction)


@pytest.mark.parametrize(("obs", "inp", "ctrl"), COMBOS)
def test_exported_controller_runs_the_reference_loop_on_every_block(obs, inp, ctrl):
    assert_same_run(case_for(*OBSERVER_SETS[obs], *INPUTS[inp], *CONTROLLER_SETS[ctrl]))


@pytest.mark.parametrize("obs", HARDWARE_OBSERVERS)
@pytest.mark.parametrize("hw", HARDWARE)
def test_exported_controller_runs_the_reference_loop_with_hardware(hw, obs):
    assert_same_run(case_for(*HARDWARE_OBSERVERS[obs], *HARDWARE[hw]), (hw, obs))


def test_the_signals_compared_are_every_recorded_signal():
    assert {"x", "x_hat", "u", "s", "d_hat", "innovation", "y_meas", "z"} <= set(SIGNALS)


# ------------------------------------------------------------------ smartbeam export

PAPER = "scenarios/paper/hosm_fused.yaml"
LQG = ["observer={kind: kalman}", "controller={kind: lqr, r: 1e-3}"]


def _cli(*args):
    from typer.testing import CliRunner

    from smartbeam_cli.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def test_export_c_writes_code_that_compiles_alone_and_a_report_of_its_check(tmp_path):
    import json
    import subprocess

    done = _cli("export", PAPER, "--out", tmp_path, "--json")
    assert done.exit_code == 0, done.output
    folder = tmp_path / "hosm_fused"
    doc = json.loads((folder / "export.json").read_text())
    assert sorted(p.name for p in folder.iterdir() if not p.name.startswith(".")) == [
        "export.json", "smartbeam_controller.c", "smartbeam_controller.h"]
    # Self-contained C99: compiles alone, without a warning, against <math.h> only.
    source = (folder / "smartbeam_controller.c").read_text()
    includes = {line for line in source.splitlines() if line.startswith("#include")}
    assert includes == {'#include "smartbeam_controller.h"', "#include <math.h>"}
    assert "malloc" not in source and "static double" not in source  # no global state
    subprocess.run(["cc", *export.CFLAGS, "-c", "smartbeam_controller.c", "-o", "x.o"],
                   cwd=folder, check=True)
    sil = doc["software_in_the_loop"]
    assert set(sil["max_relative_difference_from_reference"]) == set(export.SIL_SIGNALS)
    assert max(sil["max_relative_difference_from_reference"].values()) <= 1e-12
    assert sil["attenuation_db"] == pytest.approx(sil["reference_attenuation_db"], rel=1e-12)
    assert doc["time_per_step_ns"] > 0 and doc["fraction_of_sample_period"] < 1e-3
    # The paper's HOSM + DSMC: no gating, no limits, no delay, so no code for them.
    assert "SB_GATE" not in source and "SB_DELAY" not in source and "v_last -" not in source


def test_single_precision_uses_float_throughout_and_reports_its_difference(tmp_path):
    import json

    done = _cli("export", PAPER, "--out", tmp_path, "--precision", "single")
    assert done.exit_code == 0, done.output
    folder = tmp_path / "hosm_fused"
    source = (folder / "smartbeam_controller.c").read_text()
    assert "double" not in source.replace("(double)", "")
    sp = json.loads((folder / "export.json").read_text())["software_in_the_loop"][
        "single_precision"]
    # float's 24-bit mantissa: ~6e-8 relative per operation. The observer is stable, so
    # the loop stays within a small fraction of a dB and of the 0.2 V command's size.
    assert abs(sp["attenuation_difference_db"]) < 0.01
    assert 0 < sp["max_abs_u_difference_V"] < 1e-3


def test_the_limits_and_the_delay_are_in_the_code_only_when_the_scenario_has_them():
    case = case_for("controller.limits={u_max: 0.5, slew_rate: 50}", "loop.delay=2")
    code = export.c_code(case.loop, case.x_hat0)
    assert "#define SB_DELAY 2" in code.header
    assert "SB_MIN(SB_MAX(cmd, -0.5), 0.5)" in code.source
    assert "s->v_last - 0.5" in code.source  # 50 V/s over 0.01 s


def test_run_engine_c_gives_the_reference_runs_numbers(tmp_path):
    import json

    for engine in ("c", "reference"):
        done = _cli("run", PAPER, "--out", tmp_path / engine, "--engine", engine,
                    "--set", "loop.delay=1", "--set", "controller.limits={u_max: 0.1}")
        assert done.exit_code == 0, done.output
    c, ref = (json.loads((tmp_path / e / "hosm_fused" / "metrics.json").read_text())
              for e in ("c", "reference"))
    assert c["provenance"]["engine"] == "c"
    for name, value in ref["metrics"].items():
        assert c["metrics"][name] == pytest.approx(value, rel=1e-12, nan_ok=True), name


def test_no_compiler_is_one_line_exit_2_and_nothing_written(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler-xyz")
    done = _cli("export", PAPER, "--out", tmp_path)
    assert done.exit_code == 2
    assert "CC: no C compiler: 'no-such-compiler-xyz' is not an executable program" in done.output
    assert "Traceback" not in done.output and not list(tmp_path.iterdir())


def test_a_program_that_makes_no_library_is_not_taken_for_a_compiler(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "/bin/true")
    done = _cli("export", PAPER, "--out", tmp_path)
    assert done.exit_code == 2
    assert "CC: '/bin/true' exited with 0 but made no libsmartbeam_controller.so" in done.output
    monkeypatch.setenv("CC", "false")
    done = _cli("run", PAPER, "--engine", "c", "--out", tmp_path)
    assert done.exit_code == 2 and "CC: the exported code did not compile ('false' exited " \
        "with 1)" in done.output
    assert not list(tmp_path.iterdir())


def test_a_diverging_design_is_exported_with_exit_1_and_its_failure_checked_in_the_loop(
        tmp_path):
    import json

    done = _cli("export", PAPER, "--out", tmp_path, "--set", "controller.eps_tau=1e9")
    assert done.exit_code == 1
    sil = json.loads((tmp_path / "hosm_fused" / "export.json").read_text())[
        "software_in_the_loop"]
    assert "the run diverged" in sil["failed"] and sil["failed_alike"] is True


def test_precision_is_refused_where_it_means_nothing(tmp_path):
    done = _cli("export", PAPER, "--out", tmp_path, "--target", "json", "--precision", "single")
    assert done.exit_code == 2 and "--precision: applies to --target c only" in done.output


def test_a_non_finite_command_never_reaches_the_amplifier():
    """A NaN reading in a scenario without faults is not handled (documented): the state is
    lost, but the step returns 0 V and raises its fault flag."""
    case = case_for()
    controller = export.compiled(case.loop, case.x_hat0)
    assert controller.step(np.array([1e-3, 1e-3])) != 0 and not controller.fault
    assert controller.step(np.array([np.nan, 1e-3])) == 0.0 and controller.fault
    code = export.c_code(case.loop, case.x_hat0)
    assert "long" not in code.header  # no counter to overflow on a 32-bit target


def test_a_block_without_a_c_form_is_refused_naming_its_key(monkeypatch):
    from smartbeam_cli.errors import DesignError
    from smartbeam_cli.observers.hosm import HOSMObserver

    case = case_for()

    def none(self):
        raise NotImplementedError

    monkeypatch.setattr(HOSMObserver, "packing", none)
    with pytest.raises(DesignError, match="observer.kind: HOSMObserver has no C form"):
        export.c_code(case.loop, case.x_hat0)


# ---------------------------------------------------- python-control, MATLAB and JSON

def _matched(a, b):
    """Largest distance from each of ``a`` to its nearest in ``b`` (and back)."""
    a, b = np.asarray(a), np.asarray(b)
    d = np.abs(a[:, None] - b[None, :])
    return max(d.min(axis=1).max(), d.min(axis=0).max())


@pytest.mark.parametrize("overrides", [
    LQG,
    ["observer={kind: kalman, measurement: vector, disturbance: random_walk, "
     "disturbance_variance: 1e-4}", "controller={kind: lqr, r: 1e-3, feedforward: estimated}"],
    ["observer={kind: luenberger, poles: [0.3, 0.8, -0.3, -0.8]}",
     "controller={kind: lqr, r: 1e-3, feedforward: measured}"],
])
def test_python_control_closed_loop_has_smartbeams_poles_and_frequency_response(overrides):
    control = pytest.importorskip("control")
    from smartbeam_cli import frf

    case = case_for(*overrides)
    systems = export.to_control(case.loop)
    cl = systems["closed_loop"]
    assert cl.dt == case.loop.plant.tau
    assert cl.input_labels == ["d"] and cl.output_labels == ["y"]
    A = frf.linear_loop(case.loop)[0]
    assert _matched(control.poles(cl), np.linalg.eigvals(A)) < 1e-9
    f = np.linspace(0.5, 49.5, 40)
    expected = frf.analytic(case, f).response
    got = control.frequency_response(cl, 2 * np.pi * f).complex.ravel()
    assert np.max(np.abs(got - expected) / np.abs(expected)) < 1e-9
    # The plant alone: its open-loop poles are Phi's.
    assert _matched(control.poles(systems["plant"]), np.linalg.eigvals(case.loop.plant.Phi)
                    ) < 1e-12


def test_python_control_target_loads_with_its_own_loader(tmp_path):
    control = pytest.importorskip("control")
    import importlib.util

    written, doc = export.files(case_for(*LQG), 1, "python-control", scenario="lqg")
    for name, content in written.items():
        (tmp_path / name).write_bytes(content if isinstance(content, bytes)
                                      else content.encode())
    spec = importlib.util.spec_from_file_location("smartbeam_systems",
                                                  tmp_path / "smartbeam_systems.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    systems = module.load()
    direct = export.to_control(case_for(*LQG).loop)
    assert set(systems) == set(direct) == {"plant", "controller", "closed_loop"}
    for name in systems:
        np.testing.assert_array_equal(systems[name].A, direct[name].A)
        assert systems[name].input_labels == direct[name].input_labels
    assert control.poles(systems["closed_loop"]).size == 8


def test_a_sliding_mode_loop_exports_only_its_plant_as_a_linear_system():
    pytest.importorskip("control")
    assert set(export.to_control(case_for().loop)) == {"plant"}


def test_mat_and_json_hold_every_number_by_name():
    import io
    import json

    import scipy.io

    case = case_for("controller.limits={u_max: 0.5}")
    values = export.numbers(case.loop, case.x_hat0)
    written, _ = export.files(case, 1, "mat")
    mat = scipy.io.loadmat(io.BytesIO(written["controller.mat"]), squeeze_me=True)
    doc = json.loads(export.files(case, 1, "json")[0]["controller.json"])
    assert set(values) <= set(mat) and set(values) <= set(doc)
    for name, value in values.items():
        if isinstance(value, str | list):
            assert list(np.atleast_1d(mat[name])) == list(np.atleast_1d(value)), name
            assert doc[name] == value, name
            continue
        expected = np.asarray(value, float)
        np.testing.assert_array_equal(np.asarray(mat[name], float).reshape(expected.shape),
                                      expected, err_msg=name)
        # JSON has no infinity: an absent limit is null.
        got = np.asarray(doc[name] if doc[name] is not None else np.inf, float)
        np.testing.assert_array_equal(got.reshape(expected.shape), expected, err_msg=name)
    # What the engine simulates: the plant's matrices are the loop's own.
    np.testing.assert_array_equal(mat["plant_Phi"], case.loop.plant.Phi)
    assert mat["u_max"] == 0.5 and np.isinf(mat["slew_rate"])


# ------------------------------------------- the shipped scenarios, design models included

def _shipped_case(path):
    from smartbeam_cli.experiment import build, case, realisation
    from smartbeam_cli.scenario import load_scenario

    experiment = build(load_scenario(path))
    return case(realisation(experiment, experiment.scenario.seed))


DESIGN_MODEL_SCENARIOS = ["physical/spillover_design_6_modes.yaml",
                          "physical/uncertain_beam_hosm.yaml"]


@pytest.mark.parametrize("name", DESIGN_MODEL_SCENARIOS)
def test_a_controller_designed_on_another_model_runs_the_reference_loop(name):
    """A 6-mode beam under a 2-mode design model (estimate and plant of different sizes),
    and a drawn realisation of an uncertain beam under the nominal design."""
    from .conftest import SCENARIOS

    case = _shipped_case(SCENARIOS / name)
    assert case.loop.design is not None
    assert_same_run(case)


@pytest.mark.extended
def test_every_shipped_scenario_exports_and_runs_the_reference_loop():
    from smartbeam_cli.errors import SimulationError

    from .conftest import SCENARIOS

    ran = 0
    for path in sorted(SCENARIOS.rglob("*.yaml")):
        case = _shipped_case(path)
        try:
            reference(case, seed=7)
        except SimulationError:  # a loop that diverges (paper_model_on_beam) fails alike
            with pytest.raises(SimulationError):
                in_the_loop(case)
            continue
        assert_same_run(case)
        ran += 1
    assert ran >= 20


def test_a_loop_replayed_from_its_timeseries_csv_drifts_as_the_page_says(tmp_path):
    """docs/export.md: timeseries.csv holds 10 significant digits, so the paper's HOSM +
    DSMC (whose controller alone is unstable) replayed from it through the exported C step
    drifts from the recorded command, though the step itself is exact (above)."""
    import pandas as pd
    from typer.testing import CliRunner

    import smartbeam as sb
    from smartbeam_cli.cli import app
    from smartbeam_cli.experiment import case

    from .conftest import SCENARIOS
    from .doc_claims import assert_shows, sci

    paper = SCENARIOS / "paper" / "hosm_fused.yaml"
    done = CliRunner().invoke(app, ["run", str(paper), "--out", str(tmp_path)])
    assert done.exit_code == 0, done.output
    table = pd.read_csv(tmp_path / "hosm_fused" / "timeseries.csv")
    c = case(sb.load(paper))
    controller = export.compiled(c.loop, c.x_hat0)
    z = table[["z_sensor_I", "z_sensor_II"]].to_numpy()
    u = [controller.step(z[k], table["d"][k]) for k in range(200)]
    drift = np.abs(np.subtract(u, table["u"][:200])).max()
    assert 1e-9 < drift < 1e-4  # far beyond the 1e-10 of the printed digits
    assert_shows("docs/export.md", f"(the paper's HOSM + DSMC: {sci(drift)} V after 200 samples)")


def test_the_reference_loops_tolerances_are_the_ones_documented():
    from .doc_claims import assert_shows

    (key, rtol), = REFERENCE_RTOL.items()
    assert key == ("limits", "kalman_vector_walk")
    assert_shows("docs/export.md", "the reference loop's to 1e-12 of its size (one case, the "
                 f"rate-limited vector Kalman filter, to {rtol:.0e}:")
