"""Start-up: what `smartbeam run` and `--help` import, and the pandas-free CSV writers.

Wall times are measured in benchmarks/bench_startup.py, never here; these tests pin the
causes: the heavy libraries a plain run must not load, and that the CSVs written
without pandas are the very text pandas writes.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from smartbeam_cli.cli import app
from smartbeam_cli.output import columns_csv, metrics_csv, metrics_frame

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("pandas", "numba", "matplotlib", "scipy.signal", "scipy.linalg", "scipy.stats")

PROBE = """
import json, sys
sys.argv = ["smartbeam", *sys.argv[1:]]
from smartbeam_cli.cli import main
try:
    main()
except SystemExit:
    pass
print(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)), file=sys.stderr)
"""


def _loaded(args, env) -> list[str]:
    """The heavy modules a fresh `smartbeam ARGS` process had imported when it ended."""
    proc = subprocess.run([sys.executable, "-c", PROBE.format(heavy=HEAVY), *args],
                          capture_output=True, text=True, env=env, cwd=ROOT)
    return json.loads(proc.stderr.strip().splitlines()[-1])


@pytest.fixture()
def env(tmp_path):
    return {**os.environ, "SMARTBEAM_CACHE_DIR": str(tmp_path / "cache")}


def test_a_plain_run_imports_no_heavy_library_once_scipy_results_are_cached(env, tmp_path):
    args = ["run", "scenarios/fused_hosm.yaml", "--out", str(tmp_path / "out")]
    first = _loaded(args, env)
    assert "scipy.signal" in first  # the cache was empty: the ZOH came from scipy
    assert "pandas" not in first and "numba" not in first
    assert _loaded(args, env) == []  # second run: everything from the cache
    assert (tmp_path / "out" / "fused_hosm" / "timeseries.csv").exists()


def test_help_imports_not_even_numpy(env):
    probe = PROBE.replace("{heavy!r}", "{heavy!r} + ('numpy',)")
    proc = subprocess.run([sys.executable, "-c", probe.format(heavy=HEAVY), "--help"],
                          capture_output=True, text=True, env=env, cwd=ROOT)
    assert "Usage" in proc.stdout
    assert json.loads(proc.stderr.strip().splitlines()[-1]) == []


def test_floating_point_state_is_the_callers_again_after_a_command(tmp_path):
    before = np.geterr()
    r = CliRunner().invoke(app, ["run", str(ROOT / "scenarios/fused_hosm.yaml"), "--out",
                                 str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert np.geterr() == before


def test_engine_choices_are_shown_and_enforced(tmp_path):
    r = CliRunner().invoke(app, ["run", "--help"], env={"COLUMNS": "200"})
    assert "auto|compiled|reference" in r.output
    r = CliRunner().invoke(app, ["run", str(ROOT / "scenarios/fused_hosm.yaml"), "--engine",
                                 "fast", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "'fast' is not one of" in r.output
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("with_nan", [False, True])
def test_columns_csv_is_the_text_pandas_writes(with_nan):
    rng = np.random.default_rng(3)
    cols = {"t": np.arange(7) * 0.01, "y": rng.normal(size=7) * 1e-3,
            "big": rng.normal(size=7) * 1e12, "z_sensor I": -np.zeros(7),
            "tiny": rng.normal(size=7) * 1e-300}
    if with_nan:
        cols["dhat"] = np.where(np.arange(7) % 3 == 0, np.nan, 1.5)
    expected = pd.DataFrame(cols).to_csv(index=False, float_format="%.10g")
    assert columns_csv(cols) == expected


def test_metrics_csv_is_the_text_pandas_writes():
    metrics = {"output_ise": 0.1 + 0.2, "attenuation_db": float("nan"), "n_samples": 1000.0,
               "max_abs_control": 1e-17, "observer_iae": 3.0, "saturation_fraction": None}
    assert metrics_csv(metrics) == metrics_frame(metrics).to_csv(index=False)
    # Where pandas would make a count a float to share a column with floats, it stays a count.
    assert "n_samples,1000,1," in metrics_csv({**metrics, "n_samples": 1000})


def test_a_command_is_built_alone_and_the_app_keeps_every_command(monkeypatch, capsys):
    """The console entry builds only the Click command that argv names (Typer introspects
    every command's signature at each start otherwise); help, no command and an unknown
    one keep them all, and main() gives the app its commands back."""
    from smartbeam_cli import cli

    every = [c.callback for c in cli.app.registered_commands]
    for argv, built in ((["smartbeam", "validate", "x.yaml"], ["validate"]),
                        (["smartbeam", "--help"], None), (["smartbeam"], None),
                        (["smartbeam", "rnu"], None)):
        monkeypatch.setattr(sys, "argv", argv)
        seen = []
        monkeypatch.setattr(cli, "app", _Spy(cli.app, seen))
        with pytest.raises(SystemExit):
            cli.main()
        names = [c.callback.__name__ for c in seen[0]]
        assert names == (built or [cb.__name__ for cb in every]), argv
        assert [c.callback for c in cli.app.registered_commands] == every
    capsys.readouterr()


class _Spy:
    """The Typer app, noting which commands it had when called."""

    def __init__(self, app, seen):
        self._app, self._seen = app, seen

    def __getattr__(self, name):
        return getattr(self._app, name)

    def __call__(self, *args, **kwargs):
        self._seen.append(list(self._app.registered_commands))
        return self._app(*args, **kwargs)
