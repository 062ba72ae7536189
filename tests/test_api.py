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
