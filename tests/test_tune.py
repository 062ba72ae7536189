"""smartbeam tune: the study against a dense sweep, reruns of its result, failures, input."""

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from smartbeam_cli.batch import simulate_batch
from smartbeam_cli.cli import app
from smartbeam_cli.errors import ScenarioError
from smartbeam_cli.experiment import build, case
from smartbeam_cli.scenario import load_scenario
from smartbeam_cli.sweep import realisation_seeds
from smartbeam_cli.tuning import parse_constraint, parse_param, plan_tune, run_study

from .conftest import SCENARIOS

MAIN = SCENARIOS / "fused_hosm.yaml"
runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, ["tune", *map(str, args)], env={"COLUMNS": "200"})


def mean_output_ise(lam: float, seeds) -> float:
    """The objective computed without tune: the batch engine on the overridden scenario."""
    c = case(build(load_scenario(MAIN, [f"observer.lam={lam!r}"])))
    result = simulate_batch([c], seeds)
    return float(np.mean(result.metrics[:, result.names.index("output_ise")]))


def test_tune_finds_the_dense_sweeps_optimum_in_far_fewer_evaluations(tmp_path):
    """One parameter, the HOSM's lam over 2-200 (log): a 60-point sweep on the same 8
    realisations, computed here through the batch engine, against a 20-trial study."""
    plan = plan_tune(MAIN, ["observer.lam=2:200:log"], ["output_ise:min"], n_seeds=8, seed=3)
    assert plan.seeds == realisation_seeds(3, 40)[:8]  # seeds as sweep derives them
    assert set(plan.validation_seeds).isdisjoint(plan.seeds)
    grid = np.geomspace(2, 200, 60)
    sweep_best = min(mean_output_ise(float(v), plan.seeds) for v in grid)
    out = run_study(plan, f"sqlite:///{tmp_path / 's.db'}", "s", 20, seed=1)
    best = out.best[0]
    assert out.n_complete == 20 and len(out.trials) == 20
    assert best["search"]["output_ise"] <= 1.10 * sweep_best
    # The reported search value is the objective recomputed independently, bit for bit.
    assert best["search"]["output_ise"] == mean_output_ise(best["params"]["observer.lam"],
                                                           plan.seeds)
    # Validated on 32 fresh realisations: the mean and its interval, from those runs.
    val = best["validation"]
    assert val["realisations"] == 32
    fresh = mean_output_ise(best["params"]["observer.lam"], plan.validation_seeds)
    assert val["output_ise"]["mean"] == pytest.approx(fresh, rel=1e-12)
    assert val["output_ise"]["ci_low"] < fresh < val["output_ise"]["ci_high"]


def test_the_cli_writes_a_tuned_scenario_that_reruns_to_the_trials_objective(tmp_path):
    out = tmp_path / "t"
    res = invoke(MAIN, "--param", "observer.lam=5:40", "--param", "controller.q_tau=0.005:0.05",
                 "--objective", "output_ise:min", "--seeds", "4", "--trials", "10",
                 "--constraint", "max(max_abs_control) <= 6", "--out", out)
    assert res.exit_code == 0, res.output
    assert {p.name for p in out.iterdir()} >= {"trials.csv", "trials.parquet", "best.json",
                                               "tuned.yaml", "study.db"}
    trials = pd.read_csv(out / "trials.csv")
    assert len(trials) == 10 and set(trials.state) == {"COMPLETE"}
    parquet = pd.read_parquet(out / "trials.parquet")
    assert list(parquet.columns) == list(trials.columns) and len(parquet) == len(trials)
    np.testing.assert_allclose(parquet.mean_output_ise, trials.mean_output_ise, rtol=1e-9)
    # Trial 0 is the scenario's own values, when they lie in the ranges.
    assert trials.loc[0, "observer.lam"] == 14 and trials.loc[0, "controller.q_tau"] == 0.01
    doc = json.loads((out / "best.json").read_text())
    best = doc["best"][0]
    assert doc["seeds"] == realisation_seeds(1, 4 + 16)[:4]  # the scenario's seed: 1
    row = trials[trials.trial == best["number"]].iloc[0]
    feasible = trials[trials.feasible]
    assert row.mean_output_ise == feasible.mean_output_ise.min()
    assert row["constraint: max(max_abs_control) <= 6"] <= 6
    # tuned.yaml runs as it is; swept on the search seeds (the batch engine, as tune) it
    # gives the trial's value bit for bit, and `run` each seed to its engines' 1e-12.
    lam = best["params"]["observer.lam"]
    r = runner.invoke(app, ["sweep", str(out / "tuned.yaml"), "--grid", f"observer.lam={lam!r}",
                            "--seeds", "4", "--out", str(tmp_path / "sw")])
    assert r.exit_code == 0, r.output
    swept = pd.read_parquet(tmp_path / "sw" / "sweep.parquet")  # exact floats
    assert list(swept.seed) == doc["seeds"]
    assert np.mean(swept.output_ise.to_numpy()) == best["search"]["output_ise"]
    values = []
    for s in doc["seeds"]:
        r = runner.invoke(app, ["run", str(out / "tuned.yaml"), "--seed", str(s), "--out",
                                str(tmp_path / "runs"), "--json"])
        assert r.exit_code == 0, r.output
        values.append(json.loads(r.stdout)["metrics"]["output_ise"])
    assert np.mean(values) == pytest.approx(best["search"]["output_ise"], rel=1e-12)
    exact = parquet[parquet.trial == best["number"]].mean_output_ise.iloc[0]
    assert best["search"]["output_ise"] == exact
    text = (out / "tuned.yaml").read_text()
    assert text.startswith("# Tuned by smartbeam: smartbeam tune ")
    assert load_scenario(out / "tuned.yaml").observer.lam == best["params"]["observer.lam"]


def test_failed_candidates_are_failed_trials_with_their_reason(tmp_path):
    """A22s must lie inside the unit circle: candidates above 1 fail, and say why."""
    plan = plan_tune(MAIN, ["observer.A22s=0.5:1.5"], ["output_ise:min"], n_seeds=2)
    out = run_study(plan, f"sqlite:///{tmp_path / 's.db'}", "s", 12, sampler="random", seed=4)
    t = out.trials
    failed = t[t.state == "FAIL"]
    assert len(failed) and (failed["observer.A22s"] >= 1).all()
    assert failed.reason.str.contains("inside the unit circle").all()
    assert (t[t.state == "COMPLETE"]["observer.A22s"] < 1).all()
    assert out.best[0]["params"]["observer.A22s"] < 1


def test_two_objectives_give_a_pareto_front_of_non_dominated_trials(tmp_path):
    out = tmp_path / "p"
    res = invoke(MAIN, "--param", "observer.lam=5:40", "--param", "controller.q_tau=0.005:0.05",
                 "--objective", "attenuation_db:max", "--objective", "max_abs_control:min",
                 "--seeds", "3", "--trials", "16", "--sampler", "nsga2", "--out", out)
    assert res.exit_code == 0, res.output
    trials = pd.read_csv(out / "trials.csv")
    front = pd.read_csv(out / "pareto.csv")
    done = trials[trials.feasible]
    att, ctrl = done.mean_attenuation_db.to_numpy(), done.mean_max_abs_control.to_numpy()
    for _, p in front.iterrows():
        a, c = p.search_attenuation_db, p.search_max_abs_control
        dominated = (att >= a) & (ctrl <= c) & ((att > a) | (ctrl < c))
        assert not dominated.any()
    # Every non-dominated trial is on the front.
    on_front = [i for i in range(len(done)) if not np.any(
        (att >= att[i]) & (ctrl <= ctrl[i]) & ((att > att[i]) | (ctrl < ctrl[i])))]
    assert sorted(front.trial) == sorted(done.trial.iloc[on_front])


def test_a_study_killed_within_a_database_write_is_still_an_optuna_study(tmp_path):
    """SIGKILL within a transaction leaves a hot journal (which SQLite refuses to read
    without write access): the study is still found, rolled back, trials intact."""
    import os
    import signal
    import subprocess
    import sys

    import optuna

    from smartbeam_cli.tuning import _study_names

    db = tmp_path / "study.db"
    study = optuna.create_study(storage=f"sqlite:///{db}", study_name="s")
    for x in (1.0, 2.0):
        study.add_trial(optuna.trial.create_trial(
            params={"x": x}, distributions={"x": optuna.distributions.FloatDistribution(0, 3)},
            value=x))
    # A transaction bigger than its page cache spills to the file: the journal is hot.
    code = (f"import os, signal, sqlite3; con = sqlite3.connect({str(db)!r}); "
            "con.execute('PRAGMA cache_size=1'); con.execute('BEGIN'); "
            "con.execute('CREATE TABLE junk(b)'); "
            "con.executemany('INSERT INTO junk VALUES (randomblob(1000))', [()] * 3000); "
            "os.kill(os.getpid(), signal.SIGKILL)")
    proc = subprocess.run([sys.executable, "-c", code])
    assert proc.returncode == -signal.SIGKILL
    assert os.path.getsize(f"{db}-journal") > 0  # hot: the kill came before the commit
    assert _study_names(f"sqlite:///{db}") == ["s"]
    reopened = optuna.load_study(study_name="s", storage=f"sqlite:///{db}")
    assert [t.value for t in reopened.trials] == [1.0, 2.0]


def test_tune_json_prints_best_json_and_where_it_went(tmp_path):
    import json

    out = tmp_path / "j"
    done = invoke(MAIN, "--param", "observer.lam=5:40", "--objective", "output_ise:min",
                  "--seeds", "2", "--trials", "3", "--no-figures", "--out", out, "--json")
    assert done.exit_code == 0, done.output
    doc = json.loads(done.stdout)  # JSON alone on stdout: no table
    assert doc == {**json.loads((out / "best.json").read_text()), "folder": str(out),
                   "files": sorted(p.name for p in out.iterdir()
                                    if p.name not in ("study.db", ".smartbeam-manifest.json"))}
    trials = pd.read_csv(out / "trials.csv")
    assert doc["trials"] == len(trials) == 3
    assert doc["best"][0]["number"] == trials.trial[trials.mean_output_ise.idxmin()]


def test_resume_continues_the_study_and_a_second_study_is_refused(tmp_path):
    out = tmp_path / "r"
    args = [MAIN, "--param", "observer.lam=5:40", "--objective", "output_ise:min",
            "--seeds", "2", "--out", out]
    assert invoke(*args, "--trials", "4").exit_code == 0
    again = invoke(*args, "--trials", "6")
    assert again.exit_code == 2 and "pass --resume" in again.stderr
    resumed = invoke(*args, "--trials", "6", "--resume")
    assert resumed.exit_code == 0, resumed.output
    trials = pd.read_csv(out / "trials.csv")
    assert list(trials.trial) == list(range(6))
    other = invoke(MAIN, "--param", "observer.lam=5:50", "--objective", "output_ise:min",
                   "--seeds", "2", "--out", out, "--trials", "8", "--resume")
    assert other.exit_code == 2 and "--resume needs the same command" in other.stderr


def test_the_same_seed_gives_the_same_study(tmp_path):
    plan = plan_tune(MAIN, ["observer.lam=5:40"], ["output_ise:min"], n_seeds=2)
    a, b = (run_study(plan, f"sqlite:///{tmp_path / f'{n}.db'}", "s", 9, seed=7).trials
            for n in "ab")
    pd.testing.assert_frame_equal(a.drop(columns="seconds"), b.drop(columns="seconds"))


def _finished_trials(db, at_least: int, within: float) -> int:
    """Poll a study's database until it has ``at_least`` finished trials or ``within`` s
    have passed; the count then."""
    import sqlite3
    import time

    told, deadline = 0, time.monotonic() + within
    while told < at_least and time.monotonic() < deadline:
        time.sleep(0.02)
        try:
            with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
                told = con.execute("SELECT count(*) FROM trials WHERE state IN "
                                   "('COMPLETE', 'FAIL')").fetchone()[0]
        except sqlite3.Error:  # not made yet, made without its tables, or mid-commit
            pass
    return told


class _Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs, and the storage keeps what it had."""


def _kill_at(monkeypatch, where: str, call: int):
    """Make the ``call``-th Study.ask, evaluate or tell of this process raise _Killed,
    or the ``call``-th trial made or parameter written in the study's database (within
    Study.ask: the database keeps what was written)."""
    import optuna

    from smartbeam_cli import tuning

    rdb = optuna.storages.RDBStorage
    target = {"ask": (optuna.study.Study, "ask"), "tell": (optuna.study.Study, "tell"),
              "evaluate": (tuning, "evaluate"), "attr": (optuna.study.Study, "set_user_attr"),
              "made": (rdb, "_create_new_trial"),
              "param": (rdb, "_set_trial_param")}[where]
    real, calls = getattr(*target), []
    written = where in ("made", "param")

    def dying(*args, **kwargs):
        calls.append(1)
        out = real(*args, **kwargs) if written else None
        if len(calls) == call:
            raise _Killed
        return out if written else real(*args, **kwargs)

    monkeypatch.setattr(*target, dying)


@pytest.mark.parametrize("sampler", ["tpe", pytest.param("random", marks=pytest.mark.extended),
                                     pytest.param("nsga2", marks=pytest.mark.extended)])
@pytest.mark.parametrize(("where", "call"), [
    pytest.param("ask", 2, marks=pytest.mark.extended), ("ask", 5), ("evaluate", 2),
    pytest.param("tell", 8, marks=pytest.mark.extended), ("made", 5), ("param", 9),
    pytest.param("param", 1, marks=pytest.mark.extended), ("attr", 2)])
def test_a_study_killed_at_any_moment_and_resumed_ends_as_if_never_interrupted(
        tmp_path, monkeypatch, sampler, where, call):
    """Killed while asking a round's candidates (the 2nd ask: just after the enqueued
    scenario's own values; the 5th: the middle of round 2 of 3-trial rounds), while
    evaluating one (round 2) or while telling (the 8th tell), or within an ask, which
    writes the trial before its parameters: trial 4 (round 2's second) made but none of
    its two parameters written, or only its first, or only the first of the enqueued
    trial 0's; or while making the study (its values enqueued, its fingerprint not yet
    written); then resumed: the same trials, parameters and values, bit for bit, as an
    uninterrupted study with the same seed (seconds aside)."""
    plan = plan_tune(MAIN, ["observer.lam=5:40:log", "observer.W=1:10"], ["output_ise:min"],
                     n_seeds=2)
    whole = run_study(plan, f"sqlite:///{tmp_path / 'a.db'}", "s", 13, sampler, seed=5,
                      batch=3).trials
    storage = f"sqlite:///{tmp_path / 'b.db'}"
    with monkeypatch.context() as m:
        _kill_at(m, where, call)
        with pytest.raises(_Killed):
            run_study(plan, storage, "s", 13, sampler, seed=5, batch=3)
    resumed = run_study(plan, storage, "s", 13, sampler, seed=5, batch=3, resume=True).trials
    assert len(whole) == 13 and set(whole.state) == {"COMPLETE"}
    pd.testing.assert_frame_equal(whole.drop(columns="seconds"),
                                  resumed.drop(columns="seconds"))


@pytest.mark.extended
def test_a_real_sigkill_then_resume_gives_the_uninterrupted_table(tmp_path):
    import os
    import signal
    import subprocess
    import sys

    args = ["tune", str(MAIN), "--param", "observer.lam=5:40:log", "--objective",
            "output_ise:min", "--seeds", "2", "--batch", "2", "--trials", "40",
            "--no-figures"]
    code = "import sys; from smartbeam_cli.cli import main; sys.argv[0] = 'smartbeam'; main()"
    proc = subprocess.Popen([sys.executable, "-c", code, *args, "--out", str(tmp_path / "k")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "COLUMNS": "200"})
    told = _finished_trials(tmp_path / "k" / "study.db", at_least=5, within=120)
    proc.send_signal(signal.SIGKILL)  # in the middle of the study
    proc.wait(timeout=10)
    assert 5 <= told < 40
    assert invoke(*args[1:], "--out", tmp_path / "k", "--resume").exit_code == 0
    assert invoke(*args[1:], "--out", tmp_path / "w").exit_code == 0
    killed, whole = (pd.read_csv(tmp_path / d / "trials.csv") for d in ("k", "w"))
    pd.testing.assert_frame_equal(whole.drop(columns="seconds"),
                                  killed.drop(columns="seconds"))


@pytest.mark.parametrize(("option", "value", "words"), [
    ("--param", "observer.lam=40:5", "LOW must be below HIGH"),
    ("--param", "observer.lam=1:nan", "not finite"),
    ("--param", "observer.lam=-1:5:log", "LOW > 0"),
    ("--param", "observer..lam=1:5", "not a dotted scenario key"),
    ("--param", "observer.lamda=1:5", "lamda"),
    ("--param", "observer.lam=int:1.5:4", "whole numbers"),
    ("--param", "observer.kind=hosm", "at least two different choices"),
    ("--objective", "output_ise:maximum", "max or min"),
    ("--objective", "no_such_metric", "is not a metric of this scenario's runs"),
    ("--constraint", "max_abs_control <= 5", "STAT(METRIC) OP NUMBER"),
    ("--constraint", "p99(max_abs_control) <= 5", "is not one of fraction"),
    ("--constraint", "fraction(attenuation_db) >= 0.9", "takes a comparison"),
    ("--constraint", "mean(nope) <= 1", "is not a metric"),
    ("--sampler", "bayes", "is not one of tpe"),
    ("--statistic", "mode", "is not one of mean"),
])
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, option, value, words):
    args = {"--param": ["--param", "observer.lam=5:40"], "--objective": ["--objective",
                                                                         "output_ise:min"]}
    args[option] = [option, value]
    out = tmp_path / "o"
    res = invoke(MAIN, *sum(args.values(), []), "--seeds", "2", "--trials", "2", "--out", out)
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], lines
    assert "Traceback" not in res.output and not out.exists()


def test_the_grid_sampler_refuses_a_continuous_range():
    plan = plan_tune(MAIN, ["observer.lam=5:40"], ["output_ise:min"], n_seeds=2)
    from smartbeam_cli.tuning import make_sampler

    with pytest.raises(ScenarioError, match="grid sampler takes choices"):
        make_sampler("grid", plan, 0)


def test_the_constraint_language():
    c = parse_constraint("fraction(attenuation_db > 0) >= 0.95")
    v = np.array([1.0, -1.0, 2.0, 3.0])
    assert c.lhs(v) == 0.75 and c.violation(v) == pytest.approx(0.2)
    q = parse_constraint("q95(max_abs_control) <= 5")
    assert q.lhs(v) == pytest.approx(np.quantile(v, 0.95)) and q.violation(v) < 0
    assert parse_constraint("std(output_ise) < 1e-3").bound == 1e-3
    p = parse_param("observer.poles=0.1,0.2")
    assert p.kind == "categorical" and p.choices == (0.1, 0.2)
    assert parse_param("loop.delay=int:0:3").kind == "int"


def test_ctrl_c_ends_tune_with_130_and_the_study_resumes(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "c"
    args = ["tune", str(MAIN), "--param", "observer.lam=5:40", "--objective", "output_ise:min",
            "--seeds", "2", "--batch", "2", "--out", str(out)]
    # The console entry (smartbeam_cli._entry), as a user's smartbeam is started.
    code = "import sys; from smartbeam_cli._entry import main; sys.argv[0] = 'smartbeam'; main()"
    proc = subprocess.Popen([sys.executable, "-c", code, *args, "--trials", "100000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "COLUMNS": "200"})
    # Interrupted once a trial is finished (before that, nothing is kept: another test),
    # however long the first evaluation takes on a loaded machine.
    assert _finished_trials(out / "study.db", at_least=1, within=120) >= 1
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    # The last line, however a long temporary path wraps it.
    assert "--resume continues the study" in " ".join(err.split()[-40:])
    import optuna

    done = len(optuna.load_study(study_name="smartbeam-fused_hosm",
                                 storage=f"sqlite:///{out / 'study.db'}").trials)
    res = invoke(MAIN, *args[2:], "--trials", str(done + 2), "--resume")
    assert res.exit_code == 0, res.output
    assert len(pd.read_csv(out / "trials.csv")) >= done + 2


# ---------------------------------------------------------- an independent audit's findings


def test_the_grid_sampler_runs_every_point_once_and_stops(tmp_path):
    out = tmp_path / "g"
    res = invoke(MAIN, "--param", "controller.feedforward=none,estimated,measured",
                 "--param", "loop.delay=int:0:1", "--objective", "output_ise:min",
                 "--sampler", "grid", "--seeds", "2", "--batch", "4", "--out", out)  # 50 asked
    assert res.exit_code == 0, res.output
    t = pd.read_csv(out / "trials.csv", keep_default_na=False)
    assert len(t) == 6
    assert sorted(zip(t["controller.feedforward"], t["loop.delay"], strict=True)) == sorted(
        (f, d) for f in ("none", "estimated", "measured") for d in (0, 1))


def test_a_users_sqlite_or_text_file_named_study_db_is_never_opened(tmp_path):
    import hashlib
    import sqlite3

    for kind in ("sqlite", "text"):
        out = tmp_path / kind
        out.mkdir()
        db = out / "study.db"
        if kind == "sqlite":
            con = sqlite3.connect(db)
            con.execute("CREATE TABLE mydata (x REAL)")
            con.commit()
            con.close()
        else:
            db.write_text("my notes")
        before = hashlib.sha256(db.read_bytes()).hexdigest()
        res = invoke(MAIN, "--param", "observer.lam=5:30", "--objective", "output_ise",
                     "--seeds", "2", "--trials", "2", "--resume", "--out", out)
        assert res.exit_code == 2 and "is not an Optuna study" in res.stderr, res.output
        assert hashlib.sha256(db.read_bytes()).hexdigest() == before


@pytest.mark.parametrize("url", ["garbage", "sqlite:////nonexistent/dir/x.db",
                                 "redis://localhost"])
def test_a_bad_storage_url_is_one_line(tmp_path, url):
    res = invoke(MAIN, "--param", "observer.lam=5:30", "--objective", "output_ise",
                 "--seeds", "2", "--trials", "2", "--storage", url, "--out", tmp_path / "s")
    assert res.exit_code == 2 and "--storage" in res.stderr, res.output
    assert "Traceback" not in res.output and len(res.stderr.strip().splitlines()) == 1


def test_resume_draws_new_candidates_and_the_command_is_recorded(tmp_path):
    out = tmp_path / "r"
    args = [MAIN, "--param", "observer.lam=5:40", "--objective", "output_ise:min", "--seeds",
            "2", "--sampler", "random", "--set", "observer.W=4", "--batch", "3", "--out", out]
    assert invoke(*args, "--trials", "4").exit_code == 0
    assert invoke(*args, "--trials", "8", "--resume").exit_code == 0
    lam = pd.read_csv(out / "trials.csv")["observer.lam"]
    assert lam.nunique() == len(lam) == 8
    doc = json.loads((out / "best.json").read_text())
    assert doc["overrides"] == ["observer.W=4"] and doc["batch"] == 3
    assert "--set 'observer.W=4'" in doc["command"] and "--batch 3" in doc["command"]


@pytest.mark.parametrize(("value", "words"), [("observer.lam=١:٢٠", "is not a number"),
                                              ("observer.lam=1_0:2_0", "is not a number"),
                                              ("loop.delay=int:0:1e30", "beyond +-2^53"),
                                              ("observer.lam=.nan,14", "not finite")])
def test_bounds_are_ascii_numbers_of_a_size_that_can_be_stored(tmp_path, value, words):
    res = invoke(MAIN, "--param", value, "--objective", "output_ise", "--seeds", "2",
                 "--trials", "2", "--out", tmp_path / "o")
    assert res.exit_code == 2 and words in res.stderr, res.output
    assert not (tmp_path / "o").exists()


def test_an_out_that_is_a_file_is_named_and_a_stale_tuned_yaml_removed(tmp_path):
    (tmp_path / "f").write_text("mine")
    res = invoke(MAIN, "--param", "observer.lam=5:30", "--objective", "output_ise",
                 "--seeds", "2", "--trials", "2", "--out", tmp_path / "f")
    assert res.exit_code == 2 and "exists and is not a folder" in res.stderr, res.output
    assert (tmp_path / "f").read_text() == "mine"
    out = tmp_path / "h"
    base = [MAIN, "--param", "observer.lam=5:30", "--objective", "output_ise", "--seeds", "2",
            "--trials", "2", "--out", out]
    assert invoke(*base).exit_code == 0 and (out / "tuned.yaml").exists()
    res = invoke(*base, "--storage", f"sqlite:///{tmp_path / 'other.db'}", "--constraint",
                 "max(max_abs_control) <= 0")  # no trial can meet it
    assert res.exit_code == 1 and "no trial was feasible" in res.stderr
    assert not (out / "tuned.yaml").exists()  # the old study's best is not left beside
    assert json.loads((out / "best.json").read_text())["best"] == []


def test_default_validation_seeds_stay_within_their_limit():
    plan = plan_tune(MAIN, ["observer.lam=5:40"], ["output_ise:min"], n_seeds=30_000)
    assert len(plan.validation_seeds) == 100_000


def test_the_python_api_tunes_in_memory_and_returns_the_best_scenario():
    import smartbeam_cli as sb

    assert "tune" in sb.__all__
    out = sb.tune(MAIN, ["observer.lam=5:40"], ["output_ise:min"], seeds=2, trials=6, seed=5)
    assert len(out.trials) == 6 and out.best
    assert out.experiment.scenario.observer.lam == out.best[0]["params"]["observer.lam"]
    again = sb.tune(MAIN, ["observer.lam=5:40"], ["output_ise:min"], seeds=2, trials=6, seed=5)
    pd.testing.assert_frame_equal(out.trials.drop(columns="seconds"),
                                  again.trials.drop(columns="seconds"))
    from smartbeam_cli.errors import SmartbeamError

    with pytest.raises(SmartbeamError, match="trials"):
        sb.tune(MAIN, ["observer.lam=5:40"], ["output_ise:min"], seeds=2, trials=0)


def test_the_history_and_the_tuned_loop_are_drawn_and_left_out_with_no_figures(tmp_path):
    out = tmp_path / "f"
    args = [MAIN, "--param", "observer.lam=5:40", "--objective", "output_ise", "--seeds", "2",
            "--trials", "4", "--out", out]
    res = invoke(*args)
    assert res.exit_code == 0, res.output
    for name in ("history", "tuned"):
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert b"<svg" in (out / f"{name}.svg").read_bytes()[:400]
    assert "history.png" in res.stdout and "trials.parquet" in res.stdout
    res = invoke(*args[:-4], "--trials", "6", "--resume", "--no-figures", "--out", out)
    assert res.exit_code == 0, res.output
    assert not (out / "history.png").exists() and not (out / "tuned.svg").exists()


def test_importances_find_the_parameter_that_matters(tmp_path):
    """plant.state_bound (the divergence bound, far above any state here) cannot change a
    number: it must get little importance beside lam. Minimising the output ISE and
    maximising the attenuation (10 log10 of the open loop's ISE over it) rank the trials
    alike, so the two objectives' importances agree (the direction's own test is the
    next one)."""
    plan = plan_tune(MAIN, ["observer.lam=2:200:log", "plant.state_bound=1e3:1e6:log"],
                     ["output_ise:min", "attenuation_db:max"], n_seeds=2)
    out = run_study(plan, f"sqlite:///{tmp_path / 's.db'}", "s", 40, "random", seed=1)
    ise, att = out.importances["mean_output_ise"], out.importances["mean_attenuation_db"]
    assert sum(ise.values()) == pytest.approx(1) and sum(att.values()) == pytest.approx(1)
    assert ise["observer.lam"] > 0.9 and ise["plant.state_bound"] < 0.1
    assert att == pytest.approx(ise, abs=0.02)
    one = plan_tune(MAIN, ["observer.lam=2:200:log"], ["output_ise:min"], n_seeds=2)
    assert run_study(one, f"sqlite:///{tmp_path / 'o.db'}", "s", 25, "random",
                     seed=1).importances == {}  # one parameter has all of it


@pytest.mark.extended  # the default run draws tune's other figures (history, tuned loop)
def test_the_cli_draws_the_importances_and_the_front(tmp_path):
    out = tmp_path / "f"
    res = invoke(MAIN, "--param", "observer.lam=5:40:log", "--param", "observer.W=1:10",
                 "--objective", "output_ise:min", "--objective", "max_abs_control:min",
                 "--sampler", "random", "--seeds", "2", "--trials", "24", "--out", out)
    assert res.exit_code == 0, res.output
    names = {p.name for p in out.iterdir()}
    assert {"importance.png", "importance.svg", "pareto.png", "pareto.svg"} <= names
    doc = json.loads((out / "best.json").read_text())
    assert set(doc["importances"]) == {"mean_output_ise", "mean_max_abs_control"}
    # Fewer trials than MIN_IMPORTANCE_TRIALS: no importances, and no stale figure left.
    res = invoke(MAIN, "--param", "observer.lam=5:40:log", "--param", "observer.W=1:10",
                 "--objective", "output_ise:min", "--seeds", "2", "--trials", "4",
                 "--out", out, "--storage", f"sqlite:///{tmp_path / 'other.db'}")
    assert res.exit_code == 0, res.output
    assert not (out / "importance.png").exists() and not (out / "pareto.png").exists()


def test_importances_of_a_maximised_objective_are_those_of_its_high_values():
    """A made-up study: the value is high where x > 0.9 and low where y > 0.9. Maximised,
    the parameter that matters is x (it alone reaches the high values); PED-ANOVA, which
    looks for low values, would name y if the objective were not negated."""
    from types import SimpleNamespace

    import optuna

    from smartbeam_cli.tuning import importances

    rng = np.random.default_rng(0)
    dist = {k: optuna.distributions.FloatDistribution(0, 1) for k in ("x", "y")}
    study = optuna.create_study(directions=["maximize"])
    for x, y in rng.uniform(size=(200, 2)):
        study.add_trial(optuna.trial.create_trial(params={"x": x, "y": y}, distributions=dist,
                                                  values=[10.0 * (x > 0.9) - 10.0 * (y > 0.9)
                                                          + 0.01 * rng.standard_normal()]))
    plan = SimpleNamespace(params=[SimpleNamespace(key="x"), SimpleNamespace(key="y")],
                           objectives=[SimpleNamespace(metric="v", direction="maximize")],
                           statistic="mean")
    found = importances(study, plan)["mean_v"]
    assert found["x"] > 0.8 > 0.2 > found["y"]


def test_worker_processes_share_one_study_and_each_trial_is_its_candidates_value(tmp_path):
    """--jobs 2: two processes on one SQLite study reach the trials asked for (a round in
    flight may add a few), and every trial's value is its own candidate's, recomputed here
    through the batch engine."""
    plan = plan_tune(MAIN, ["observer.lam=5:40"], ["output_ise:min"], n_seeds=2)
    out = run_study(plan, f"sqlite:///{tmp_path / 's.db'}", "s", 12, "random", seed=3,
                    batch=2, jobs=2)
    import optuna

    made = optuna.load_study(study_name="s", storage=f"sqlite:///{tmp_path / 's.db'}").trials
    assert {t.user_attrs.get("worker") for t in made} <= {0, 1, None}
    assert {t.user_attrs.get("worker") for t in made} & {0, 1}  # the workers made trials
    t = out.trials
    assert 12 <= len(t) <= 12 + 2 * 2 and set(t.state) == {"COMPLETE"}
    assert t["observer.lam"].nunique() == len(t)
    for lam, value in zip(t["observer.lam"], t["mean_output_ise"], strict=True):
        assert value == mean_output_ise(lam, plan.seeds)
    with pytest.raises(ScenarioError, match="storage URL"):
        import optuna

        run_study(plan, optuna.storages.InMemoryStorage(), "m", 4, jobs=2)
    res = invoke(MAIN, "--param", "observer.lam=5:40", "--objective", "output_ise:min",
                 "--seeds", "2", "--trials", "6", "--batch", "2", "--jobs", "2",
                 "--no-figures", "--out", tmp_path / "cli")
    assert res.exit_code == 0, res.output
    assert len(pd.read_csv(tmp_path / "cli" / "trials.csv")) >= 6
    assert "--jobs 2" in json.loads((tmp_path / "cli" / "best.json").read_text())["command"]


def test_an_interrupt_swallowed_where_it_was_raised_is_raised_at_the_next_safe_point():
    """Ctrl-C raised inside a callback from C (garbage collection, a ctypes callback) is
    swallowed there ("Exception ignored in ..."): tune's handler keeps it, and the next
    safe point raises it again, so that the study stops instead of running on."""
    from smartbeam_cli.tuning import _Interrupts

    interrupts = _Interrupts()
    with pytest.raises(KeyboardInterrupt), interrupts.allowed():
        try:  # a callback that swallows what is raised in it
            interrupts(2, None)
        except KeyboardInterrupt:
            pass
    interrupts.held = False
    interrupts(2, None)  # outside the simulation: held, raised at the next safe point
    with pytest.raises(KeyboardInterrupt):
        interrupts.check()


@pytest.mark.extended
@pytest.mark.parametrize("delay", [0.05, 0.3, 0.7, 1.3, 2.1, 3.4])
def test_ctrl_c_at_any_moment_of_a_study_is_one_line(tmp_path, delay):
    """CI caught a Ctrl-C landing inside SQLAlchemy's connection handling: its own
    traceback ("Exception during reset or similar") before smartbeam's line. The
    interrupt is now held while Optuna works on the storage; wherever it lands, one line
    and exit 130."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "c"
    # The console entry, as a user's smartbeam and python -m smartbeam_cli start: CI caught
    # an interrupt swallowed in a garbage-collection callback (SQLAlchemy's), which only
    # the entry's unraisable hook delivers again.
    code = "import sys; from smartbeam_cli._entry import main; sys.argv[0] = 'smartbeam'; main()"
    proc = subprocess.Popen([sys.executable, "-c", code, "tune", str(MAIN), "--param",
                             "observer.lam=5:40", "--objective", "output_ise:min", "--seeds",
                             "2", "--batch", "1", "--trials", "100000", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "COLUMNS": "200"})
    deadline = time.monotonic() + 120
    while not (out / "study.db").exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "Exception" not in err, err
    assert len(err.strip().splitlines()) <= 2, err  # one line, wrapped at 200 columns


def test_a_dask_cluster_runs_the_rounds_and_each_trial_is_its_candidates_value(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    plan = plan_tune(MAIN, ["observer.lam=5:40"], ["output_ise:min"], n_seeds=2)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        out = run_study(plan, f"sqlite:///{tmp_path / 's.db'}", "s", 10, "random", seed=3,
                        batch=2, scheduler=cluster.scheduler_address)  # 2 tasks: 2 threads
    import optuna

    made = optuna.load_study(study_name="s", storage=f"sqlite:///{tmp_path / 's.db'}").trials
    # The tasks made the trials (which of the two made how many is the threads' timing:
    # one may make them all); this process only the first round (the enqueued trial's).
    workers = {t.user_attrs.get("worker") for t in made}
    tasks = workers - {None}
    assert None in workers and tasks and tasks <= {0, 1}
    assert sum(t.user_attrs.get("worker") is None for t in made) == 2
    t = out.trials
    assert 10 <= len(t) <= 10 + 2 * 2 and set(t.state) == {"COMPLETE"}
    assert t["observer.lam"].nunique() == len(t)
    for lam, value in zip(t["observer.lam"], t["mean_output_ise"], strict=True):
        assert value == mean_output_ise(lam, plan.seeds)
    res = invoke(MAIN, "--param", "observer.lam=5:40", "--objective", "output_ise", "--seeds",
                 "2", "--trials", "2", "--scheduler", "tcp://127.0.0.1:1", "--out",
                 tmp_path / "x")
    assert res.exit_code == 2 and "cannot reach the Dask scheduler" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "x").exists()
