"""The Python API: README's example runs, and its numbers are the CLI's."""

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

import smartbeam_cli as sb
from smartbeam_cli.cli import app
from smartbeam_cli.errors import ScenarioError, SimulationError

from .conftest import ROOT

MAIN = ROOT / "scenarios" / "fused_hosm.yaml"


def test_readme_example_runs(tmp_path, monkeypatch):
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Python API"):text.index("## Exit codes")]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(ROOT)
    code = code.replace('"run.png"', repr(str(tmp_path / "run.png")))
    namespace = {}
    exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - our own README
    assert (tmp_path / "run.png").stat().st_size > 10_000
    table = namespace["table"]
    assert len(table) == 3 * 2 * 50 and set(table["loop.delay"]) == {0, 1}


def test_run_gives_the_numbers_of_smartbeam_run(tmp_path):
    res = CliRunner().invoke(app, ["run", str(MAIN), "--out", str(tmp_path), "--json",
                                   "--seed", "5", "--set", "observer.lam=12"])
    cli = json.loads(res.stdout)["metrics"]
    api = sb.run(MAIN, seed=5, overrides=["observer.lam=12"]).metrics
    for name, value in cli.items():
        if value is None:
            assert np.isnan(api[name]), name
        else:
            assert api[name] == pytest.approx(value, rel=1e-12, abs=1e-300), name


def test_a_scenario_as_path_mapping_or_text_is_the_same_run():
    text = MAIN.read_text()
    mapping = sb.load(MAIN).scenario.model_dump(mode="json")
    runs = [sb.run(s, seed=2).metrics["output_ise"] for s in (MAIN, str(MAIN), mapping, text)]
    assert runs[1:] == [runs[0]] * 3


def test_run_many_pairs_seeds_and_equals_single_runs():
    table = sb.run_many(MAIN, seeds=[4, 9], grid={"observer.lam": [10, 14]})
    assert list(table["seed"]) == [4, 9, 4, 9] and list(table["observer.lam"]) == [10, 10, 14, 14]
    one = sb.run(MAIN, seed=9, engine="compiled", overrides=["observer.lam=10"]).metrics
    assert table.output_ise[1] == pytest.approx(one["output_ise"], rel=1e-12)


def test_errors_are_the_clis():
    with pytest.raises(ScenarioError, match=r"observer.lamda.*did you mean 'lam'"):
        sb.load(MAIN, ["observer.lamda=3"])
    with pytest.raises(SimulationError, match="exceeds the bound"):
        sb.run(MAIN, overrides=["plant.state_bound=1e-3"])
    failed = sb.run_many(MAIN, seeds=[1], grid={"plant.state_bound": [1e9, 1e-3]})
    assert failed.failed[0] == "" and "exceeds the bound" in failed.failed[1]
    assert np.isnan(failed.output_ise[1])


# --------------------------------------------------------------------- fails like a library

@pytest.mark.parametrize(("call", "words"), [
    (lambda sb, m: sb.run(m, seed="abc"), "seed: must be an integer"),
    (lambda sb, m: sb.run(m, seed=float("nan")), "seed: must be an integer"),
    (lambda sb, m: sb.run(m, seed=1.7), "got 1.7 (float)"),  # never silently 1
    (lambda sb, m: sb.run(m, seed=True), "got True (bool)"),
    (lambda sb, m: sb.run_many(m, seeds=[-1]), "seeds: must be an integer in [0, 2^64)"),
    (lambda sb, m: sb.run_many(m, seeds=[2**64]), "seeds: must be an integer in [0, 2^64)"),
    (lambda sb, m: sb.run_many(m, seeds=1.5), "a count or a list of integer seeds"),
    (lambda sb, m: sb.run_many(m, seeds=10**9), "from 1 to 1,000,000 realisations"),
    (lambda sb, m: sb.load(m, overrides=5), "overrides: must be a list"),
    (lambda sb, m: sb.load(m, overrides="observer.lam=3"), "not one string"),
    (lambda sb, m: sb.load("missing.yaml"), "missing.yaml: no such file"),
    (lambda sb, m: sb.load(42), "must be a path, a mapping"),
    (lambda sb, m: sb.run_many(m, seeds=2, grid={"observer.lam": 10}), "write [10] for one"),
    (lambda sb, m: sb.run_many(m, seeds=2, grid={"observer.lam": []}), "has no values"),
    (lambda sb, m: sb.run_many(m, seeds=2, grid={"observer.lam": list(range(1000)),
                                                 "observer.W": list(range(1000))}),
     "exceed the limits"),
    (lambda sb, m: sb.load(_nested(200)), "nested deeper than the limit"),
    (lambda sb, m: sb.run_many(m, seeds=2, grid={"seed": [1, 2]}), "a column of run_many"),
])
def test_the_api_raises_smartbeam_errors_never_raw_ones(call, words):
    import smartbeam_cli.api as sb
    from smartbeam_cli.errors import SmartbeamError

    with pytest.raises(SmartbeamError) as err:
        call(sb, str(MAIN))
    assert words in err.value.one_line()


def _nested(depth):
    node = {"leaf": 1}
    for _ in range(depth):
        node = {"a": node}
    return node


def test_the_api_takes_none_overrides_and_numpy_grid_values(monkeypatch):
    import numpy as np

    import smartbeam_cli.api as sb
    from smartbeam_cli.errors import SmartbeamError

    main = MAIN
    assert sb.load(main, overrides=None).scenario.observer.lam == 14
    table = sb.run_many(main, seeds=np.int64(2), grid={"observer.lam": np.linspace(10, 14, 2)})
    assert list(table["observer.lam"].unique()) == [10.0, 14.0] and len(table) == 4
    # A run the memory estimate refuses is refused before it runs, as the CLI does.
    monkeypatch.setenv("SMARTBEAM_MAX_MEMORY_GB", "0.1")
    with pytest.raises(SmartbeamError, match="would need about"):
        sb.run(main, overrides=["excitation.0.duration=2000"])


# ----------------------------------------------------------- import smartbeam, natively

def test_import_smartbeam_lists_and_gives_the_apis_names():
    import smartbeam
    import smartbeam_cli.api
    import smartbeam_cli.errors

    public = [n for n in dir(smartbeam) if not n.startswith("_")]
    assert set(smartbeam.__all__) - {"__version__"} == set(public)  # tab completion
    for name in ("load", "run", "run_many", "tune", "Run", "Tuned"):
        assert getattr(smartbeam, name) is getattr(smartbeam_cli.api, name)
    assert smartbeam.SimulationError is smartbeam_cli.errors.SimulationError
    assert smartbeam.__version__ == sb.__version__
    assert "run" in dir(sb) and "load" in dir(sb)  # smartbeam_cli lists its lazy names too
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        smartbeam.nope  # noqa: B018


@pytest.mark.parametrize("overrides", [
    {"observer.lam": 12, "sensors.1.variance": 2e-5},
    {"observer": {"lam": 12}, "sensors": {"1": {"variance": 2e-5}}},
    {"observer.lam": np.float64(12.0), "sensors.1": {"variance": 2e-5}},
])
def test_mapping_overrides_are_the_set_strings(overrides):
    want = sb.load(MAIN, ["observer.lam=12", "sensors.1.variance=2e-5"]).scenario
    got = sb.load(MAIN, overrides).scenario
    assert got == want and got.observer.lam == 12 and got.sensors[1].variance == 2e-5
    assert got.observer.W == sb.load(MAIN).scenario.observer.W  # the others kept


def test_mapping_overrides_keep_types_and_errors_name_the_argument():
    from smartbeam_cli.errors import SmartbeamError

    # Values go in as JSON, not as YAML text: the string "123" stays a string (YAML
    # would read 123, a number, which a name refuses).
    assert sb.load(MAIN, {"name": "123"}).scenario.name == "123"
    with pytest.raises(SmartbeamError):
        sb.load(MAIN, ["name=123"])
    with pytest.raises(SmartbeamError) as err:
        sb.load(MAIN, {"observer": {"lamx": 3}})
    line = err.value.one_line()
    assert "--set" not in line and "observer.lamx (from overrides): unknown key" in line
    with pytest.raises(SmartbeamError, match=r"^overrides: sensors.5: index 5 out of range"):
        sb.load(MAIN, {"sensors.5.variance": 1.0})
    with pytest.raises(SmartbeamError, match="overrides: each key must be a dotted path"):
        sb.load(MAIN, {"observer.lam=3": 1})
    with pytest.raises(SmartbeamError, match="overrides: observer.lam: .* is not a number"):
        sb.load(MAIN, {"observer.lam": object()})


def test_run_design_is_numpy_and_its_eigenvalues_complex():
    from scipy.linalg import expm

    from smartbeam_cli.plant import paper_beam

    r = sb.run(MAIN)
    design = r.design
    Phi = design["plant"]["Phi_tau"]
    assert isinstance(Phi, np.ndarray) and Phi.shape == (4, 4)
    eig = design["plant"]["open_loop_eigenvalues"]
    assert eig.dtype == complex and eig.shape == (4,)
    # Similar to e^{A tau} of the paper's continuous model (scipy's expm here): the same
    # eigenvalues, two complex pairs.
    expected = np.linalg.eigvals(expm(paper_beam().A * 0.01))
    np.testing.assert_allclose(np.sort_complex(eig), np.sort_complex(expected), rtol=1e-10)
    assert np.sum(np.abs(eig.imag) > 0.1) == 4
    assert isinstance(design["checks"], list) and isinstance(design["checks"][0], dict)


def test_the_design_by_name_without_running():
    """sb.design: the designed loop without a run; sections by attribute or key (the same
    arrays), tab completion lists them, its repr is one line, a wrong name says which
    exist. The controller's closed-loop eigenvalues are those of Phi + Gamma F (u = F x
    plus the switching term), computed here with numpy."""
    d = sb.design(MAIN, {"observer.lam": 12})
    assert isinstance(d, sb.Design) and d.plant.Phi_tau is d["plant"]["Phi_tau"]
    assert {"plant", "observer", "controller", "checks"} <= set(dir(d))
    assert "Phi_tau" in dir(d.plant) and "\n" not in repr(d) and "array(4, 4)" in repr(d.plant)
    with pytest.raises(AttributeError, match="design.plant has no 'Phi'; it has tau, Phi_tau"):
        _ = d.plant.Phi
    with pytest.raises(KeyError, match="design has no 'nope'; it has scenario, plant"):
        _ = d["nope"]
    # Read only: no assignment, no writeable array; to_dict gives copies to change.
    with pytest.raises(AttributeError, match="read only"):
        d.plant.tau = 5
    with pytest.raises(ValueError, match="read-only"):
        d.plant.Phi_tau[0, 0] = 1.0
    plain = d.to_dict()
    plain["plant"]["Phi_tau"][0, 0] = 1.0
    assert d.plant.Phi_tau[0, 0] != 1.0 and d.plant is d.plant
    assert d == sb.design(MAIN, {"observer.lam": 12}) and d != sb.design(MAIN)
    for folder in (MAIN.parent, str(MAIN.parent)):
        with pytest.raises(ScenarioError, match="is a directory"):
            sb.design(folder)
    p, c = d.plant, d.controller
    expected = np.linalg.eigvals(p.Phi_tau + np.outer(p.Gamma_tau, c.F))
    np.testing.assert_allclose(np.sort_complex(c.closed_loop_eigenvalues),
                               np.sort_complex(expected), rtol=1e-9, atol=1e-12)
    assert float(d.observer_input.weights.sum()) == pytest.approx(1.0, abs=1e-12)
    assert (d.observer.lam, d.observer.W) == (12.0, 4.0)  # the override, and the shipped W
    r = sb.run(MAIN, overrides={"observer.lam": 12})
    np.testing.assert_array_equal(r.design.observer.Gl, d.observer.Gl)


def test_a_runs_repr_is_one_informative_line():
    r = sb.run(MAIN, seed=5)
    text = repr(r)
    assert "\n" not in text and len(text) < 200
    assert text.startswith("Run('fused_hosm', seed=5, engine='reference', 1000 samples")
    assert f"attenuation_db={r.metrics['attenuation_db']:.4g}" in text
    html = r._repr_html_()
    assert "<table>" in html and "fused_hosm" in html


def test_import_smartbeam_loads_nothing_heavy():
    import subprocess
    import sys

    code = "import smartbeam, sys; print(sorted(m for m in ('numpy', 'scipy', 'pydantic') " \
           "if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT).stdout
    assert out.strip() == "[]"
