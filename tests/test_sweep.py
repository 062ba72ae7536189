"""smartbeam sweep: grid parsing, batching per structure, resume, parallel workers."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from smartbeam_cli import sweep as sweep_mod
from smartbeam_cli.batch import METRICS
from smartbeam_cli.cli import app
from smartbeam_cli.errors import ScenarioError
from smartbeam_cli.stats import mean_ci
from smartbeam_cli.sweep import parse_grid, plan_sweep, realisation_seeds, run_sweep

SCENARIO = "scenarios/paper/hosm_fused.yaml"
runner = CliRunner()
#: sweep.csv and summary.csv hold %.10g text: a value read back lies within half a unit of
#: its 10th significant digit of the double written, at most 5e-10 relative (6e-10 leaves
#: room for the parse's last ulp). Comparisons of numbers go through sweep.parquet (full
#: doubles) instead, and each CSV value is checked against it at this precision.
CSV_REL = 6e-10
#: The sweep runs the compiled engine, ``smartbeam run`` the reference loop at these
#: lengths: they agree to ~5e-13 relative (README, "Engine"); 1e-10 leaves 200x room, and
#: 1e-10 dB absolute for attenuations near 0 dB.
ENGINE_REL = 1e-10


def assert_csv_is_parquet(csv: pd.DataFrame, parquet: pd.DataFrame, columns):
    for name in columns:
        a, b = csv[name].to_numpy(float), parquet[name].to_numpy(float)
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        ok = ~np.isnan(b)
        np.testing.assert_allclose(a[ok], b[ok], rtol=CSV_REL, atol=0, err_msg=name)


@pytest.mark.parametrize(("item", "key", "values"), [
    ("observer.lam=10,14,20", "observer.lam", (10, 14, 20)),
    ("fusion.sensor=sensor_I,sensor_II", "fusion.sensor", ("sensor_I", "sensor_II")),
    ("fusion.enabled=true,false", "fusion.enabled", (True, False)),
    ("observer.W=2.5", "observer.W", (2.5,)),
    ("controller.q_tau=0:0.1:3", "controller.q_tau", (0.0, 0.05, 0.1)),
    ("sensors.0.variance=1e-4:1e-2:3:log", "sensors.0.variance", (1e-4, 1e-3, 1e-2)),
    (" observer.lam = 1:2:1", "observer.lam", (1.0,)),
    ("observer.poles=[0.3, 0.8, -0.3, -0.8],[0.1,0.2,0.3,0.4]", "observer.poles",
     ([0.3, 0.8, -0.3, -0.8], [0.1, 0.2, 0.3, 0.4])),
    ("sensors.0={name: a, variance: 1e-5},{name: b, variance: 2}", "sensors.0",
     ({"name": "a", "variance": "1e-5"}, {"name": "b", "variance": 2})),
])
def test_grid_forms(item, key, values):
    axis = parse_grid(item)
    assert axis.key == key
    if isinstance(values[0], float):
        assert axis.values == pytest.approx(values)
    else:
        assert axis.values == values


@pytest.mark.parametrize(("item", "match"), [
    ("observer.lam", "must look like"),
    ("=1,2", "must look like"),
    ("observer.lam=", "must look like"),
    ("observer.lam=1,,2", "empty value"),
    ("observer.lam=1:2", "START:STOP:NUM"),
    ("observer.lam=1:2:3:lin", "START:STOP:NUM"),
    ("observer.lam=a:2:3", "must be numbers"),
    ("observer.lam=1:inf:3", "must be finite"),
    ("observer.lam=1:2:0", "whole number >= 1"),
    ("observer.lam=1:2:2.5", "whole number >= 1"),
    ("observer.lam=0:2:3:log", "START and STOP > 0"),
    ("observer.lam=[1,2", "not a comma-separated list of YAML values"),
    ("observer.poles=[1,2],,[3,4]", "not a comma-separated list"),
])
def test_bad_grid_items_are_refused(item, match):
    with pytest.raises(ScenarioError, match=match) as err:
        parse_grid(item)
    assert err.value.one_line().startswith("--grid")


def test_bad_points_are_refused_before_anything_runs():
    with pytest.raises(ScenarioError, match=r"at grid point sensors.0.variance=-1.*greater than 0"):
        plan_sweep(SCENARIO, ["sensors.0.variance=0.1,-1"])
    with pytest.raises(ScenarioError, match="swept twice"):
        plan_sweep(SCENARIO, ["observer.lam=1,2", "observer.lam=3"])
    with pytest.raises(ScenarioError, match="unknown key"):
        plan_sweep(SCENARIO, ["observer.lamda=1,2"])


def test_realisation_seeds_are_distinct_even_for_large_studies():
    # With 32-bit seeds, 10^5 realisations repeat some seed with probability ~0.69.
    assert len(np.unique(np.random.SeedSequence(1).generate_state(100_000))) < 100_000
    seeds = realisation_seeds(1, 100_000)
    assert len(set(seeds)) == 100_000 and max(seeds) > 2**32


def test_realisation_seeds_are_reproducible_and_distinct():
    a = realisation_seeds(1, 100)
    assert a == realisation_seeds(1, 100) and len(set(a)) == 100
    assert a[:10] == realisation_seeds(1, 10)  # a longer study extends a shorter one
    assert a != realisation_seeds(2, 100)


def sweep_cli(tmp_path, *args):
    r = runner.invoke(app, ["sweep", SCENARIO, "--out", str(tmp_path), *args])
    return r, (pd.read_csv(tmp_path / "sweep.csv") if (tmp_path / "sweep.csv").exists()
               else None)


def test_each_row_is_the_run_command_with_that_seed_and_point(tmp_path):
    # Two structures in one sweep (fused: 2-sensor fusion, sensor_II alone) plus a
    # numeric axis: rows must equal `smartbeam run --seed S --set ...` one by one.
    r, table = sweep_cli(tmp_path / "s", "--grid", "fusion.enabled=true,false",
                         "--grid", "observer.lam=10,14", "--seeds", "3",
                         "--set", "fusion.sensor=sensor_II")
    assert r.exit_code == 0, r.output
    assert len(table) == 4 * 3 and (table.status == "ok").all()
    parquet = pd.read_parquet(tmp_path / "s" / "sweep.parquet")
    assert_csv_is_parquet(table, parquet, METRICS)
    for _, row in parquet.iloc[[0, 5, 11]].iterrows():
        out = tmp_path / f"run{row.point}-{row.realisation}"
        rr = runner.invoke(app, ["run", SCENARIO, "--out", str(out), "--seed", str(row.seed),
                                 "--set", "fusion.sensor=sensor_II",
                                 "--set", f"fusion.enabled={str(row['fusion.enabled']).lower()}",
                                 "--set", f"observer.lam={row['observer.lam']}"])
        assert rr.exit_code == 0, rr.output
        metrics = json.loads((out / "hosm_fused" / "metrics.json").read_text())["metrics"]
        for name in ("observer_ise", "output_ise", "max_abs_control", "attenuation_db",
                     "open_loop_output_ise", "segment_0_attenuation_db",
                     "segment_1_attenuation_db"):
            assert row[name] == pytest.approx(metrics[name], rel=ENGINE_REL, abs=1e-10)


def test_summary_is_mean_and_ci_of_the_rows(tmp_path):
    r, table = sweep_cli(tmp_path, "--grid", "observer.lam=10,14", "--seeds", "5")
    assert r.exit_code == 0, r.output
    summary = pd.read_csv(tmp_path / "summary.csv")
    rows = pd.read_parquet(tmp_path / "sweep.parquet")  # full doubles, not %.10g text
    for point, group in rows.groupby("point"):
        ci = mean_ci(group.output_ise)
        s = summary[summary.point == point].iloc[0]
        assert s.output_ise_mean == pytest.approx(ci.mean, rel=CSV_REL)
        assert s.output_ise_ci_low == pytest.approx(ci.low, rel=CSV_REL)
        assert s.runs == 5 and s.failed == 0
        att = mean_ci(group.segment_1_attenuation_db)
        assert s.segment_1_attenuation_db_mean == pytest.approx(att.mean, rel=CSV_REL)


def test_failed_points_and_runs_are_reported_and_the_rest_kept(tmp_path):
    # q_tau = 1.5 breaks the design (1 - q_tau > 0); state_bound 1e-3 stops runs.
    r, table = sweep_cli(tmp_path, "--grid", "controller.q_tau=0.01,1.5",
                         "--grid", "plant.state_bound=1e9,1e-3", "--seeds", "2")
    assert r.exit_code == 1  # a partial sweep: the input was fine, some runs failed
    assert "runs failed" in r.output
    ok = table[(table["controller.q_tau"] == 0.01) & (table["plant.state_bound"] == 1e9)]
    assert (ok.status == "ok").all() and ok.output_ise.notna().all()
    design = table[table["controller.q_tau"] == 1.5]
    assert (design.status == "failed").all()
    assert design.message.str.contains("1 - q_tau must be > 0").all()
    bound = table[(table["controller.q_tau"] == 0.01) & (table["plant.state_bound"] == 1e-3)]
    assert bound.message.str.contains("exceeds the bound").all()


def test_interrupted_sweep_resumes_without_recomputing_or_losing(tmp_path, monkeypatch):
    monkeypatch.setattr(sweep_mod, "RUNS_PER_TASK", 4)  # 2 seeds -> 2 points per task
    args = ["--grid", "observer.lam=8,10,12,14,16,18", "--seeds", "2"]
    r, whole = sweep_cli(tmp_path / "whole", *args)
    assert r.exit_code == 0, r.output

    calls = []
    real = sweep_mod.simulate_points

    def interrupted(*a):
        calls.append(a[4])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a)

    monkeypatch.setattr(sweep_mod, "simulate_points", interrupted)
    r, _ = sweep_cli(tmp_path / "cut", *args)
    assert r.exit_code == 130 and "--resume" in r.output
    assert not (tmp_path / "cut" / "sweep.csv").exists()  # no table from a partial sweep
    r, _ = sweep_cli(tmp_path / "cut", *args)  # without --resume: refused, nothing lost
    assert r.exit_code == 2 and "unfinished sweep (1 of 3 tasks done)" in r.output
    r, _ = sweep_cli(tmp_path / "cut", "--grid", "observer.lam=1,2", "--resume")
    assert r.exit_code == 2 and "another scenario, grid, seeds or drive-file content" in r.output

    calls.clear()
    monkeypatch.setattr(sweep_mod, "simulate_points", lambda *a: calls.append(a[4]) or real(*a))
    r, resumed = sweep_cli(tmp_path / "cut", *args, "--resume")
    assert r.exit_code == 0, r.output
    assert calls == [[2, 3], [4, 5]]  # the first task's points were not recomputed
    assert "2 points resumed" in r.output
    pd.testing.assert_frame_equal(resumed, whole)
    # Every double and dtype of the journaled task survives its JSON file exactly.
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "cut" / "sweep.parquet"),
                                  pd.read_parquet(tmp_path / "whole" / "sweep.parquet"),
                                  check_exact=True)
    assert not (tmp_path / "cut" / ".journal").exists()


def test_without_pyarrow_the_tables_are_csv_and_the_user_is_told(tmp_path):
    """pyarrow is the optional extra 'parquet': without it (a process in which it cannot be
    imported, as pandas then sees it from the start) sweep writes its CSV tables, no
    sweep.parquet, says what would give it, and --json lists only what was written."""
    import subprocess
    import sys

    code = ("import sys; sys.modules['pyarrow'] = None; sys.argv[0] = 'smartbeam'; "
            "from smartbeam_cli._entry import main; main()")
    args = [sys.executable, "-c", code, "sweep", SCENARIO, "--grid", "observer.lam=10,14",
            "--seeds", "2", "--out"]
    r = subprocess.run([*args, str(tmp_path / "s")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "s").iterdir() if p.suffix == ".csv"
                  or p.suffix == ".parquet") == ["summary.csv", "sweep.csv"]
    assert "smartbeam[parquet]" in r.stdout
    assert len(pd.read_csv(tmp_path / "s" / "sweep.csv")) == 4
    r = subprocess.run([*args, str(tmp_path / "j"), "--json"], capture_output=True, text=True)
    assert r.returncode == 0
    assert json.loads(r.stdout)["files"] == ["sweep.csv", "summary.csv", "sweep.json"]


def test_worker_processes_give_the_same_table(tmp_path, monkeypatch):
    monkeypatch.setattr(sweep_mod, "RUNS_PER_TASK", 6)
    plan = plan_sweep(SCENARIO, ["observer.lam=10,12,14", "observer.W=3,4"], n_seeds=3)
    run_sweep(plan, tmp_path / "one", jobs=1)
    run_sweep(plan, tmp_path / "two", jobs=2)
    a, b = (pd.read_csv(tmp_path / d / "sweep.csv") for d in ("one", "two"))
    pd.testing.assert_frame_equal(a, b)
    assert np.all(np.isfinite(a.output_ise))


def test_dask_local_cluster_gives_the_same_table(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    plan = plan_sweep(SCENARIO, ["observer.lam=10,14"], n_seeds=2)
    run_sweep(plan, tmp_path / "local")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        run_sweep(plan, tmp_path / "dask", scheduler=cluster.scheduler_address)
    a, b = (pd.read_csv(tmp_path / d / "sweep.csv") for d in ("local", "dask"))
    pd.testing.assert_frame_equal(a, b)


def test_missing_dask_is_a_clear_error(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_dask(name, *a, **k):
        if name.startswith("dask"):
            raise ImportError(name)
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_dask)
    r, _ = sweep_cli(tmp_path, "--grid", "observer.lam=10", "--scheduler", "tcp://x:1")
    assert r.exit_code == 2 and "pip install 'smartbeam[dask]'" in r.output


def test_help_text_survives_rich_markup():
    r = runner.invoke(app, ["sweep", "--help"], env={"COLUMNS": "200"})
    assert "START:STOP:NUM[:log]" in r.output and "smartbeam[dask]" in r.output
    assert "results/sweep-<scenario name>" in r.output


def test_points_of_different_shapes_are_batched_apart_and_match_single_runs(tmp_path):
    # A 12-state beam: its compiled loop (the looped kernel) serves every sensor count, so
    # the two shapes cost no compile of their own (a 1-sensor paper loop cost ~28 s).
    beam = "scenarios/physical/spillover_lqg.yaml"
    one = "[{name: sensor_I, variance: 1e-5}]"
    two = "[{name: sensor_I, variance: 1e-5}, {name: sensor_II, variance: 2e-5}]"
    r = runner.invoke(app, ["sweep", beam, "--grid", "excitation.1.duration=2,5",
                            "--grid", f"sensors={one},{two}", "--seeds", "2",
                            "--out", str(tmp_path / "s")])
    assert r.exit_code == 0, r.output
    table = pd.read_csv(tmp_path / "s" / "sweep.csv")
    assert sorted(set(table.n_samples)) == [700, 1000] and (table.status == "ok").all()
    rows = pd.read_parquet(tmp_path / "s" / "sweep.parquet")  # full doubles
    for _, row in rows.iloc[[1, 2, 7]].iterrows():
        out = tmp_path / f"run{row.point}"
        sensors = one if row.point % 2 == 0 else two
        rr = runner.invoke(app, ["run", beam, "--out", str(out), "--seed", str(row.seed),
                                 "--set", f"sensors={sensors}",
                                 "--set", f"excitation.1.duration={row['excitation.1.duration']}"])
        assert rr.exit_code == 0, rr.output
        metrics = json.loads((out / "spillover_lqg" / "metrics.json").read_text())["metrics"]
        assert row.output_ise == pytest.approx(metrics["output_ise"], rel=ENGINE_REL)
        assert row.n_samples == metrics["n_samples"]


def test_jobs_on_two_cores_run_in_one_process_and_say_so():
    from smartbeam_cli.sweep import effective_jobs

    assert effective_jobs(1, cores=2) == (1, None)
    workers, note = effective_jobs(2, cores=2)
    assert workers == 1 and "--jobs 2 on 2 cores" in note
    assert effective_jobs(4, cores=8) == (4, None)


_MAIN_YAML = Path(__file__).resolve().parent.parent / "scenarios" / "fused_hosm.yaml"


def test_a_sigint_while_the_workers_start_is_not_lost(tmp_path):
    """Ctrl-C landing while the worker processes are being started (here: at the first
    submit) still ends the sweep; ignoring SIGINT for the start lost it, and the sweep ran
    on to the end."""
    import subprocess
    import sys

    code = ("import os, signal, sys\n"
            "from concurrent.futures import ProcessPoolExecutor\n"
            "from smartbeam_cli.sweep import plan_sweep, run_sweep\n"
            "real = ProcessPoolExecutor.submit\n"
            "def submit(self, *a, **k):\n"
            "    os.kill(os.getpid(), signal.SIGINT)\n"
            "    return real(self, *a, **k)\n"
            "ProcessPoolExecutor.submit = submit\n"
            f"plan = plan_sweep({str(_MAIN_YAML)!r}, ['observer.lam=8:20:200'], n_seeds=50)\n"
            "try:\n"
            f"    run_sweep(plan, {str(tmp_path / 'sw')!r}, jobs=2)\n"
            "except KeyboardInterrupt:\n"
            "    print('interrupted', file=sys.stderr)\n"
            "    sys.exit(130)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 130 and proc.stderr.strip().splitlines() == ["interrupted"], (
        proc.returncode, proc.stderr[-800:])
    assert not (tmp_path / "sw" / "sweep.csv").exists()


def test_one_sigint_stops_a_sweep_with_worker_processes_at_once(tmp_path):
    """Ctrl-C reaches the whole process group: the workers ignore it, the parent stops them
    (no worker traceback, no hang in a pipe) and keeps the journal."""
    import os
    import signal
    import subprocess
    import sys
    import time

    code = ("import sys\nfrom smartbeam_cli.sweep import plan_sweep, run_sweep\n"
            f"plan = plan_sweep({str(_MAIN_YAML)!r}, "
            "['observer.lam=8:20:200'], n_seeds=50)\n"
            "try:\n"
            f"    run_sweep(plan, {str(tmp_path / 'sw')!r}, jobs=2)\n"
            "except KeyboardInterrupt:\n"
            "    print('interrupted', file=sys.stderr)\n"
            "    sys.exit(130)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 60
    while not (tmp_path / "sw" / ".journal").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGINT)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=30)
    assert time.monotonic() - t0 < 2.0
    assert proc.returncode == 130 and err.strip().splitlines() == ["interrupted"], err[-800:]
