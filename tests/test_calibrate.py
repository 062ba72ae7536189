"""Finite-element model updating (smartbeam calibrate) against known answers.

References: a bare uniform cantilever's frequencies scale as t sqrt(E / rho) (Euler-
Bernoulli, analytic: a target 10 % higher needs E x 1.21 exactly); a known perturbation
of the paper's beam (thickness + 10 %, its frequencies computed, then calibrated back); the
bounds; and a pair the targets cannot tell apart.
"""

import json

import numpy as np
import pytest

from smartbeam_cli.calibrate import Free, calibrate, frequencies, parse_free, with_values
from smartbeam_cli.errors import DesignError
from smartbeam_cli.scenario import load_scenario
from tests.doc_claims import assert_shows, joined

BEAM = "scenarios/physical/spillover_lqg.yaml"


def plant(*overrides):
    return load_scenario(BEAM, list(overrides)).plant


def test_a_bare_beams_modulus_follows_the_square_of_the_frequency():
    bare = plant("plant.patches=[]")
    f0 = frequencies(bare, 3)
    doc = calibrate(bare, 1.1 * f0, [parse_free("plant.beam.youngs_modulus", bare)])
    (p,) = doc["parameters"]
    # The finite-element frequencies themselves are accurate to ~1e-8 (eigh on a stiff
    # pencil: 1.21 E gives 1.10000001 f for the first mode).
    assert p["estimate"] == pytest.approx(1.21 * 71e9, rel=1e-7)
    assert max(abs(f["residual_percent"]) for f in doc["frequencies"]) < 1e-5
    assert not doc["warnings"]


def test_a_known_change_of_thickness_is_recovered():
    beam = plant()
    target = frequencies(with_values(beam, {"plant.beam.thickness": 0.0011}), 2)
    doc = calibrate(beam, target, [parse_free("plant.beam.thickness", beam)])
    assert doc["parameters"][0]["estimate"] == pytest.approx(0.0011, rel=1e-7)
    assert doc["parameters"][0]["change_percent"] == pytest.approx(10.0, rel=1e-6)
    # Standard error to first order: sigma / |d ln f / d ln t|, the sensitivity computed
    # here by a central difference of the model itself.
    h = 1e-3
    up, down = (frequencies(with_values(beam, {"plant.beam.thickness": 0.0011 * np.exp(s)}),
                            2) for s in (h, -h))
    S = (np.log(up) - np.log(down)) / (2 * h)  # d ln f_i / d ln t
    J = S * target / target  # residuals are relative: J_i = (f_i / F_i) S_i = S_i here
    expected = 0.0011 * 0.01 / np.sqrt(np.sum(J**2))
    assert doc["parameters"][0]["standard_error"] == pytest.approx(expected, rel=1e-2)


def test_the_bounds_hold_and_a_parameter_at_one_is_reported():
    beam = plant()
    target = frequencies(with_values(beam, {"plant.beam.thickness": 0.0013}), 2)
    doc = calibrate(beam, target, [Free("plant.beam.thickness", 0.001, 0.0009, 0.0012)])
    (p,) = doc["parameters"]
    assert p["estimate"] == pytest.approx(0.0012, rel=1e-9) and p["at_bound"]
    assert any("stopped at a bound" in w for w in doc["warnings"])


def test_thickness_and_modulus_cannot_be_told_apart_and_are_reported_so():
    bare = plant("plant.patches=[]")
    target = 1.05 * frequencies(bare, 2)
    doc = calibrate(bare, target, [parse_free("plant.beam.thickness", bare),
                                   parse_free("plant.beam.youngs_modulus", bare)])
    # On a bare beam f ~ t sqrt(E): the two columns of J are proportional (to the
    # finite differences' accuracy, ~1e-3 here).
    assert not doc["condition_number"] < 1e4
    assert any("cannot tell the free parameters apart" in w for w in doc["warnings"])
    assert any("thickness and plant.beam.youngs_modulus cannot be told apart" in w
               for w in doc["warnings"])
    # Whatever pair it settles on, the combination t sqrt(E) is the one the targets fix.
    t, E = (p["estimate"] for p in doc["parameters"])
    assert t * np.sqrt(E) == pytest.approx(0.001 * np.sqrt(71e9) * 1.05, rel=1e-6)


def test_every_patch_at_once_and_bad_keys():
    beam = plant()
    free = parse_free("plant.patches.*.youngs_modulus", beam)
    assert free.start == 47.62e9 and (free.low, free.high) == (0.5 * 47.62e9, 2 * 47.62e9)
    changed = with_values(beam, {"plant.patches.*.youngs_modulus": 50e9})
    assert all(q.youngs_modulus == 50e9 for q in changed.patches)
    for key, message in (("plant.patches.0.d31", "only a positive quantity can be freed"),
                         ("plant.beam.nope", "'nope' is not a numeric key"),
                         ("plant.patches.9.length", "no patch 9"),
                         ("plant.patches.0.role", "'role' is not a numeric key"),
                         ("observer.lam", "must be plant.beam.<key>"),
                         ("plant.beam.thickness=2:3", "bounds must satisfy 0 < LOW <= 0.001"),
                         ("plant.beam.thickness=a:b", "bounds must look like LOW:HIGH")):
        with pytest.raises(DesignError, match=message):
            parse_free(key, beam)


def _cli(*args):
    from typer.testing import CliRunner

    from smartbeam_cli.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def test_calibrate_writes_a_scenario_whose_model_has_the_target_modes(tmp_path):
    done = _cli("calibrate", BEAM, "--free", "plant.beam.thickness", "--target-frequencies",
                "5.54,30.39", "--target-damping", "0.02,0.002", "--out", tmp_path)
    assert done.exit_code == 0, done.output
    folder = tmp_path / "spillover_lqg_calibrated"
    doc = json.loads((folder / "calibrate.json").read_text())
    # One parameter for two modes: the least-squares compromise, both within 0.2 %.
    worst = max(abs(f["residual_percent"]) for f in doc["frequencies"])
    assert worst < 0.2
    before = [f["before_hz"] for f in doc["frequencies"]]
    below = [100 * (1 - f["before_hz"] / f["target_hz"]) for f in doc["frequencies"]]
    assert_shows("docs/identify.md",
                 f"first two modes {joined(below, '.1f', ' and ')} % below the identified ones "
                 f"({joined(before, '.2f')} Hz against 5.54 / 30.39 Hz)",
                 f"the thickness alone ({doc['parameters'][0]['change_percent']:+.1f} %) "
                 f"explains both identified modes within {worst:.2f} %")
    sc = load_scenario(folder / "calibrated.yaml")
    assert sc.plant.damping == [0.02, 0.002]
    got = frequencies(sc.plant, 2)
    np.testing.assert_allclose(got, [f["after_hz"] for f in doc["frequencies"]], rtol=1e-12)
    assert sc.name == "spillover_lqg_calibrated"


def test_calibrate_takes_its_targets_from_identify(tmp_path):
    (tmp_path / "identify.json").write_text(json.dumps({"modes": [
        {"frequency_hz": 5.0, "damping_ratio": 0.02}, {"frequency_hz": 27.5,
                                                        "damping_ratio": 0.003}]}))
    done = _cli("calibrate", BEAM, "--free", "plant.beam.thickness", "--targets",
                tmp_path / "identify.json", "--out", tmp_path, "--json")
    assert done.exit_code == 0, done.output
    doc = json.loads(done.output)
    assert doc["targets_hz"] == [5.0, 27.5] and doc["target_damping"] == [0.02, 0.003]


@pytest.mark.parametrize(("args", "message"), [
    (["--free", "plant.beam.thickness"], "give the targets"),
    (["--free", "plant.beam.thickness", "--target-frequencies", "5,x"],
     "--target-frequencies: must be numbers separated by commas"),
    (["--free", "plant.beam.thickness", "--target-frequencies", "5,30",
      "--target-damping", "0.02"], "--target-damping: must be 2 damping ratios"),
    (["--free", "plant.beam.thickness", "--target-frequencies", "5,-30"],
     "must be finite frequencies > 0"),
])
def test_bad_calibration_input_is_one_line_exit_2(tmp_path, args, message):
    done = _cli("calibrate", BEAM, *args, "--out", tmp_path)
    assert done.exit_code == 2, done.output
    assert message in done.output and "Traceback" not in done.output
    assert not list(tmp_path.iterdir())


def test_a_matrix_plant_is_refused(tmp_path):
    done = _cli("calibrate", "scenarios/paper/hosm_fused.yaml", "--free",
                "plant.beam.thickness", "--target-frequencies", "5,30", "--out", tmp_path)
    assert done.exit_code == 2 and "plant.model: calibrate updates a finite-element beam" \
        in done.output


def test_targets_must_increase_and_keys_must_not_overlap():
    beam = plant()
    with pytest.raises(DesignError, match="must increase"):
        calibrate(beam, [30.39, 5.54], [parse_free("plant.beam.thickness", beam)])
    with pytest.raises(DesignError, match="set the same quantity"):
        calibrate(beam, [5.54, 30.39], [parse_free("plant.patches.0.youngs_modulus", beam),
                                        parse_free("plant.patches.*.youngs_modulus", beam)])


def test_an_unreachable_target_stops_at_the_bound_and_says_so():
    beam = plant()
    doc = calibrate(beam, [1e9], [parse_free("plant.beam.thickness", beam)])
    assert doc["parameters"][0]["at_bound"] and any("bound" in w for w in doc["warnings"])


def test_calibrate_json_is_strict_and_the_old_drive_is_pointed_out(tmp_path):
    done = _cli("calibrate", BEAM, "--free", "plant.beam.thickness=0.001:0.001",
                "--target-frequencies", "5.54,30.39", "--out", tmp_path, "--json")
    assert done.exit_code == 0, done.output
    text = (tmp_path / "spillover_lqg_calibrated" / "calibrate.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    doc = json.loads(text)
    assert any("excitation.0 drives the uncalibrated beam's mode 1" in w
               for w in doc["warnings"])


@pytest.mark.parametrize(("content", "message"), [
    ("not json", "not an identify.json"),
    ('{"modes": []}', "has no oscillating mode"),
    ('{"modes": [{"frequency_hz": 0, "damping_ratio": 1.0}]}', "has no oscillating mode"),
])
def test_bad_targets_files_are_named(tmp_path, content, message):
    path = tmp_path / "identify.json"
    path.write_text(content)
    done = _cli("calibrate", BEAM, "--free", "plant.beam.thickness", "--targets", path,
                "--out", tmp_path / "out")
    assert done.exit_code == 2, done.output
    assert done.output.startswith(f"error: {path}: --targets: {message}")


def test_the_mesh_the_scenario_gives_is_the_one_calibrated():
    """frequencies() builds the scenario's own mesh (plant.elements), as the experiment's
    finite-element model does."""
    from smartbeam_cli.experiment import fe_model

    coarse = plant("plant.elements=8")
    np.testing.assert_array_equal(frequencies(coarse, 3), fe_model(coarse).frequencies_hz(3))
    assert not np.allclose(frequencies(coarse, 3), frequencies(plant(), 3), rtol=1e-6)


@pytest.mark.parametrize(("targets", "message"), [
    ([0.0, 30.0], "must be finite frequencies > 0"),
    ([5.54, 5.54], "must increase"),
])
def test_zero_and_repeated_targets_are_refused_naming_the_option(targets, message):
    beam = plant()
    with pytest.raises(DesignError, match=message) as info:
        calibrate(beam, targets, [parse_free("plant.beam.thickness", beam)])
    assert info.value.key == "--target-frequencies"


def test_the_keys_of_free_parameter_errors():
    beam = plant()
    for key in ("plant.beam.nope", "plant.patches.9.length", "plant.patches.*.role"):
        with pytest.raises(DesignError) as info:
            parse_free(key, beam)
        assert info.value.key == f"--free {key}"
    with pytest.raises(DesignError) as info:
        with_values(beam, {"plant.patches.9.length": 0.1})
    assert info.value.key == "--free plant.patches.9.length"


def test_the_condition_number_is_that_of_the_dimensionless_jacobian():
    """cond(J^T J) and the correlation, J_ij = d r_i / d ln p_j with r_i = f_i / F_i - 1,
    computed here by central differences of the model (the thickness and the density; a
    coarse mesh keeps it quick)."""
    beam = plant("plant.elements=15")
    keys = ("plant.beam.thickness", "plant.beam.density")
    target = frequencies(beam, 2) * np.array([1.02, 1.03])
    doc = calibrate(beam, target, [parse_free(k, beam) for k in keys])
    p = {d["key"]: d["estimate"] for d in doc["parameters"]}
    h, J = 1e-2, np.zeros((2, 2))  # calibrate's own step is 1e-3
    for j, key in enumerate(keys):
        up = frequencies(with_values(beam, {**p, key: p[key] * np.exp(h)}), 2)
        down = frequencies(with_values(beam, {**p, key: p[key] * np.exp(-h)}), 2)
        J[:, j] = (up - down) / (2 * h) / target
    assert doc["condition_number"] == pytest.approx(np.linalg.cond(J.T @ J), rel=1e-3)
    cov = np.linalg.inv(J.T @ J)
    corr = cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1])
    assert doc["correlation"][0][1] == pytest.approx(corr, rel=1e-3)
    # Told apart by the conditioning (909 < 1e4), not by their correlation (0.992 > 0.99).
    assert doc["warnings"] == [f"{keys[0]} and {keys[1]} cannot be told apart (correlation "
                               f"{doc['correlation'][0][1]:+.4f})"]
