"""Tuning a scenario's parameters over noise realisations with Optuna (``smartbeam tune``).

A study asks Optuna for a batch of candidates (ask-and-tell), simulates every candidate
over the same N noise realisations in one compiled batch (common random numbers, the
seeds of ``sweep``), reduces each metric over the realisations by a statistic, checks
the constraints and tells Optuna the objective(s). A candidate whose design fails (an
existence condition, an unstable design) or one of whose runs fails (a diverging loop)
is a failed trial with its reason, never a crash. The best trial, or every point of a
multi-objective front, is then evaluated again on fresh realisations that the search
never saw, and that value, with its 95 % interval, is what is reported.

It may read the scenario file and Optuna's storage; it writes only through Optuna's
storage. The CLI (:func:`smartbeam_cli.cli.tune`) writes the result files.
"""

from __future__ import annotations

import contextlib
import json
import math
import operator
import re
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from smartbeam_cli.errors import ScenarioError

#: Statistics of a metric over the realisations.
STATISTICS: dict[str, Callable[[np.ndarray], float]] = {
    "mean": lambda v: float(np.mean(v)),
    "median": lambda v: float(np.median(v)),
    "q05": lambda v: float(np.quantile(v, 0.05)),
    "q95": lambda v: float(np.quantile(v, 0.95)),
    "min": lambda v: float(np.min(v)),
    "max": lambda v: float(np.max(v)),
    "std": lambda v: float(np.std(v, ddof=1)) if len(v) > 1 else 0.0,
}
SAMPLERS = ("tpe", "cmaes", "random", "nsga2", "grid")
_COMPARE = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt}


@dataclass(frozen=True)
class Param:
    """A tuned scenario field: ``key`` (dotted path) and its range or choices."""

    key: str
    kind: str  # "float", "int" or "categorical"
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: tuple = ()

    def distribution(self):
        """The Optuna distribution of this parameter."""
        from optuna.distributions import (
            CategoricalDistribution,
            FloatDistribution,
            IntDistribution,
        )

        if self.kind == "float":
            return FloatDistribution(self.low, self.high, log=self.log)
        if self.kind == "int":
            return IntDistribution(int(self.low), int(self.high), log=self.log)
        return CategoricalDistribution(self.choices)


def _number(text: str, what: str) -> float:
    # ASCII only: float() takes "١٢" and "1_0" as numbers.
    if not re.fullmatch(r"\s*[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?\s*|"
                        r"\s*[-+]?(?:nan|inf|infinity)\s*", text, flags=re.IGNORECASE):
        raise ScenarioError(f"{what} {text!r} is not a number", source="--param")
    try:
        value = float(text)
    except ValueError:
        raise ScenarioError(f"{what} {text!r} is not a number", source="--param") from None
    if not math.isfinite(value):
        raise ScenarioError(f"{what} {text!r} is not finite", source="--param")
    return value


def parse_param(item: str) -> Param:
    """``KEY=LOW:HIGH[:log]``, ``KEY=int:LOW:HIGH[:log]`` or ``KEY=V1,V2,...``.

    Raises
    ------
    ScenarioError
        Naming ``--param`` and what is wrong.
    """
    key, sep, spec = item.partition("=")
    key, spec = key.strip(), spec.strip()
    if not sep or not key or not spec:
        raise ScenarioError(f"{item!r} is not KEY=LOW:HIGH[:log], KEY=int:LOW:HIGH or "
                            "KEY=V1,V2,...", source="--param")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.([A-Za-z_][A-Za-z0-9_]*|[0-9]+))*", key):
        raise ScenarioError(f"{key!r} is not a dotted scenario key (observer.lam, "
                            "sensors.0.variance)", source="--param")
    if "," in spec or (":" not in spec):
        import yaml

        choices = []
        for text in spec.split(","):
            try:
                value = yaml.safe_load(text.strip())
            except yaml.YAMLError:
                raise ScenarioError(f"{key}: choice {text!r} is not a YAML value",
                                    source="--param") from None
            if not isinstance(value, (str, int, float, bool)) or value is None:
                raise ScenarioError(f"{key}: choice {text!r} is not a number, text or "
                                    "boolean", source="--param")
            if isinstance(value, float) and not math.isfinite(value):
                raise ScenarioError(f"{key}: choice {text!r} is not finite", source="--param")
            choices.append(value)
        if len(set(map(repr, choices))) < 2:
            raise ScenarioError(f"{key}: give at least two different choices (or a range "
                                "LOW:HIGH)", source="--param")
        return Param(key, "categorical", choices=tuple(choices))
    parts = spec.split(":")
    kind = "float"
    if parts[0] == "int":
        kind, parts = "int", parts[1:]
    log = parts[-1] == "log"
    if log:
        parts = parts[:-1]
    if len(parts) != 2:
        raise ScenarioError(f"{key}: {spec!r} is not LOW:HIGH[:log] or int:LOW:HIGH[:log]",
                            source="--param")
    low, high = (_number(p, f"{key}: bound") for p in parts)
    if kind == "int" and (low != int(low) or high != int(high)):
        raise ScenarioError(f"{key}: integer bounds {spec!r} must be whole numbers",
                            source="--param")
    if kind == "int" and max(abs(low), abs(high)) > 2**53:
        raise ScenarioError(f"{key}: integer bounds {spec!r} beyond +-2^53", source="--param")
    if not low < high:
        raise ScenarioError(f"{key}: LOW must be below HIGH, got {spec!r}", source="--param")
    if log and low <= 0:
        raise ScenarioError(f"{key}: a log range needs LOW > 0, got {spec!r}", source="--param")
    return Param(key, kind, low, high, log)


@dataclass(frozen=True)
class Objective:
    """A metric's statistic over the realisations, maximised or minimised."""

    metric: str
    direction: str  # "maximize" or "minimize"


def parse_objective(item: str) -> Objective:
    """``METRIC[:max|:min]`` (default: min)."""
    metric, _, way = item.strip().partition(":")
    if not re.fullmatch(r"[a-z_][a-z0-9_]*", metric):
        raise ScenarioError(f"{item!r} is not METRIC[:max|:min]", source="--objective")
    if way not in ("", "max", "min"):
        raise ScenarioError(f"{item!r}: the direction is max or min, not {way!r}",
                            source="--objective")
    return Objective(metric, "maximize" if way == "max" else "minimize")


@dataclass(frozen=True)
class Constraint:
    """``STAT(METRIC) OP BOUND`` or ``fraction(METRIC CMP VALUE) OP BOUND``.

    Its Optuna value is ``lhs - bound`` for ``<=``/``<`` and ``bound - lhs`` for
    ``>=``/``>``: feasible when <= 0 (the strict and the non-strict forms differ only
    on the boundary).
    """

    text: str
    statistic: str  # a key of STATISTICS, or "fraction"
    metric: str
    op: str
    bound: float
    inner_op: str = ""
    inner_value: float = 0.0

    def lhs(self, values: np.ndarray) -> float:
        """The left-hand side over the realisations' values of the metric."""
        if self.statistic == "fraction":
            return float(np.mean(_COMPARE[self.inner_op](values, self.inner_value)))
        return STATISTICS[self.statistic](values)

    def violation(self, values: np.ndarray) -> float:
        """<= 0 when the constraint holds."""
        lhs = self.lhs(values)
        return lhs - self.bound if self.op in ("<=", "<") else self.bound - lhs


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_CONSTRAINT = re.compile(
    rf"^\s*(?P<stat>[a-z0-9]+)\s*\(\s*(?P<metric>[a-z_][a-z0-9_]*)\s*"
    rf"(?:(?P<iop><=|>=|<|>)\s*(?P<ival>{_NUM})\s*)?\)\s*(?P<op><=|>=|<|>)\s*"
    rf"(?P<bound>{_NUM})\s*$")


def parse_constraint(text: str) -> Constraint:
    """Parse one ``--constraint`` (see :class:`Constraint`)."""
    m = _CONSTRAINT.match(text)
    if m is None:
        raise ScenarioError(f"{text!r} is not STAT(METRIC) OP NUMBER or fraction(METRIC CMP "
                            "NUMBER) OP NUMBER (e.g. 'q95(max_abs_control) <= 5', "
                            "'fraction(attenuation_db > 0) >= 0.95')", source="--constraint")
    stat = m["stat"]
    if stat == "fraction":
        if m["iop"] is None:
            raise ScenarioError(f"{text!r}: fraction takes a comparison, e.g. "
                                "fraction(attenuation_db > 0)", source="--constraint")
        return Constraint(text.strip(), stat, m["metric"], m["op"], float(m["bound"]),
                          m["iop"], float(m["ival"]))
    if stat not in STATISTICS:
        raise ScenarioError(f"{text!r}: {stat!r} is not one of fraction, "
                            f"{', '.join(STATISTICS)}", source="--constraint")
    if m["iop"] is not None:
        raise ScenarioError(f"{text!r}: only fraction(...) takes a comparison inside",
                            source="--constraint")
    return Constraint(text.strip(), stat, m["metric"], m["op"], float(m["bound"]))


@dataclass
class TunePlan:
    """A validated study: the scenario, what is tuned, how it is judged, the seeds."""

    source: str
    raw: dict
    text: str | None
    overrides: list[str]
    params: list[Param]
    objectives: list[Objective]
    statistic: str
    constraints: list[Constraint]
    seeds: list[int]
    validation_seeds: list[int]
    metrics: tuple[str, ...] = ()

    def point_overrides(self, values: dict) -> list[str]:
        """The ``--set`` items, then the candidate's values, as ``KEY=JSON`` overrides."""
        return self.overrides + [f"{k}={json.dumps(v)}" for k, v in values.items()]

    @property
    def directions(self) -> list[str]:
        """Optuna's directions, one per objective."""
        return [o.direction for o in self.objectives]


def plan_tune(path, params: Sequence[str], objectives: Sequence[str], statistic: str = "mean",
              constraints: Sequence[str] = (), overrides: Sequence[str] | None = None,
              n_seeds: int = 16, seed: int | None = None,
              validation_seeds: int | None = None) -> TunePlan:
    """Parse and check everything before any trial runs.

    The scenario with every parameter at its low end (first choice) must be a valid
    scenario, and the objectives and constraints must name metrics of its runs.

    Raises
    ------
    ScenarioError
        One line naming the option (``--param``, ``--objective``, ...) or the scenario key.
    """
    from smartbeam_cli.scenario import read_scenario_file, scenario_from_dict
    from smartbeam_cli.sweep import realisation_seeds, simulate_points

    parsed = [parse_param(p) for p in params]
    if not parsed:
        raise ScenarioError("give at least one --param KEY=LOW:HIGH", source="tune")
    keys = [p.key for p in parsed]
    for k in keys:
        if keys.count(k) > 1:
            raise ScenarioError("tuned twice", source="--param", key=k)
    objs = [parse_objective(o) for o in objectives]
    if not objs:
        raise ScenarioError("give at least one --objective METRIC[:max|:min]", source="tune")
    if len({o.metric for o in objs}) < len(objs):
        raise ScenarioError("the same metric twice", source="--objective")
    if statistic not in STATISTICS:
        raise ScenarioError(f"{statistic!r} is not one of {', '.join(STATISTICS)}",
                            source="--statistic")
    cons = [parse_constraint(c) for c in constraints]
    if not 2 <= n_seeds <= 100_000:
        raise ScenarioError(f"must be from 2 to 100000, got {n_seeds}", source="--seeds")
    n_val = min(4 * n_seeds, 100_000) if validation_seeds is None else validation_seeds
    if not 2 <= n_val <= 100_000:
        raise ScenarioError(f"must be from 2 to 100000, got {n_val}",
                            source="--validation-seeds")
    raw, text = read_scenario_file(path)
    source = str(path)
    base = scenario_from_dict(raw, source=source, overrides=list(overrides or []), text=text)
    all_seeds = realisation_seeds(base.seed if seed is None else seed, n_seeds + n_val)
    plan = TunePlan(source, raw, text, list(overrides or []), parsed, objs, statistic, cons,
                    all_seeds[:n_seeds], all_seeds[n_seeds:])
    # A range may reach values the scenario refuses (those candidates are failed trials),
    # but each key must take some value of its range: else it is a typo, or out of reach.
    valid = None
    for p in parsed:
        first_error = None
        for corner in ("low", "high"):
            try:
                scenario_from_dict(raw, source=source, overrides=plan.point_overrides(
                    {p.key: _corner(p, corner)}), text=text, origins={p.key: "--param"})
                break
            except ScenarioError as exc:
                first_error = first_error or exc
        else:
            raise first_error.located(source=source)
    for corner in ("low", "high"):
        values = {p.key: _corner(p, corner) for p in parsed}
        try:
            scenario_from_dict(raw, source=source, overrides=plan.point_overrides(values),
                               text=text)
            valid = values
            break
        except ScenarioError:
            continue
    if valid is None:
        valid = _scenario_values(plan)
    if valid is None:
        raise ScenarioError("neither the low nor the high ends of the ranges, nor the "
                            "scenario's own values, make a valid scenario", source="--param")
    # One run of a valid candidate names the metrics a run of this scenario has.
    table = simulate_points(source, raw, text, [plan.point_overrides(valid)], [0],
                            plan.seeds[:1])
    plan.metrics = tuple(c for c in table.columns
                         if c not in ("point", "realisation", "seed", "status", "message"))
    for what, names in (("--objective", [o.metric for o in objs]),
                        ("--constraint", [c.metric for c in cons])):
        for name in names:
            if name not in plan.metrics:
                raise ScenarioError(f"{name!r} is not a metric of this scenario's runs (one of "
                                    f"{', '.join(plan.metrics)})", source=what)
    return plan


def _corner(p: Param, which: str):
    if p.kind == "categorical":
        return p.choices[0] if which == "low" else p.choices[-1]
    value = p.low if which == "low" else p.high
    return int(value) if p.kind == "int" else value


@dataclass
class Evaluation:
    """One candidate over the realisations: its objectives, constraints, or why it failed."""

    values: list[float] | None
    violations: list[float]
    reason: str | None


def evaluate(plan: TunePlan, candidates: list[dict], seeds: list[int]) -> list[Evaluation]:
    """Simulate every candidate on ``seeds`` in one batch and judge it by the plan."""
    from smartbeam_cli.sweep import simulate_points

    table = simulate_points(plan.source, plan.raw, plan.text,
                            [plan.point_overrides(c) for c in candidates],
                            list(range(len(candidates))), list(seeds))
    out = []
    for j in range(len(candidates)):
        rows = table[table.point == j]
        bad = rows[rows.status != "ok"]
        if len(bad):
            reason = str(bad.message.iloc[0])
            out.append(Evaluation(None, [], f"{len(bad)} of {len(rows)} runs failed: {reason}"))
            continue
        values = []
        for o in plan.objectives:
            v = rows[o.metric].to_numpy(float)
            if not np.all(np.isfinite(v)):
                values = None
                break
            values.append(STATISTICS[plan.statistic](v))
        if values is None:
            out.append(Evaluation(None, [], "an objective's metric is not finite (NaN) in "
                                  "these runs"))
            continue
        violations = [c.violation(rows[c.metric].to_numpy(float)) for c in plan.constraints]
        out.append(Evaluation(values, violations, None))
    return out


def make_sampler(name: str, plan: TunePlan, seed: int):
    """The Optuna sampler ``name`` (TPE by default), seeded."""
    import optuna

    # Constraints reach the samplers through each trial (Trial.set_constraint, Optuna 5).
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed, multivariate=True, constant_liar=True)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if name == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=seed)
    if name == "cmaes":
        if len(plan.objectives) > 1 or any(p.kind == "categorical" for p in plan.params):
            raise ScenarioError("CMA-ES takes one objective and numeric parameters only "
                                "(use tpe or nsga2)", source="--sampler")
        try:
            import cmaes  # noqa: F401 - Optuna's CMA-ES needs it
        except ImportError:
            raise ScenarioError("CMA-ES needs the package cmaes (pip install cmaes)",
                                source="--sampler") from None
        return optuna.samplers.CmaEsSampler(seed=seed)
    if name == "grid":
        space = {}
        if any(p.kind == "float" for p in plan.params):
            key = next(p.key for p in plan.params if p.kind == "float")
            raise ScenarioError(f"{key}: the grid sampler takes choices (V1,V2,...) or "
                                "integer ranges, not a continuous range", source="--sampler")
        if grid_size(plan) > 100_000:
            raise ScenarioError(f"the grid has {grid_size(plan):,} points, more than 100,000 "
                                "(use tpe or random)", source="--sampler")
        for p in plan.params:
            space[p.key] = (list(p.choices) if p.kind == "categorical"
                            else list(range(int(p.low), int(p.high) + 1)))
        return optuna.samplers.GridSampler(space, seed=seed)
    raise ScenarioError(f"{name!r} is not one of {', '.join(SAMPLERS)}", source="--sampler")


@dataclass
class TuneOutcome:
    """What a study found: every trial, the best (or the front), validated."""

    trials: pd.DataFrame
    best: list[dict]
    n_complete: int
    seconds: float
    optimiser_seconds: float
    #: Per objective column, each parameter's share of its variation (:func:`importances`).
    importances: dict[str, dict[str, float]] = field(default_factory=dict)


def run_study(plan: TunePlan, storage: str, study_name: str, n_trials: int,
              sampler: str = "tpe", seed: int = 0, batch: int = 8, resume: bool = False,
              progress: Callable[[int, int, float | None], None] | None = None,
              jobs: int = 1, scheduler: str | None = None) -> TuneOutcome:
    """Run (or, with ``resume``, continue) the study to ``n_trials`` finished trials.

    Each round asks Optuna for up to ``batch`` candidates, evaluates them in one batch
    and tells every result. Each candidate is drawn by a sampler seeded from ``seed`` and
    the trial's number (:func:`_trial_seed`), so a study killed at any moment (SIGKILL
    included) and resumed ends with the same trials, the same values, as one never
    interrupted: the resumed process first asks the rest of the killed round and
    evaluates its trials. ``progress(done, total, best)`` is called after each round.
    With ``jobs`` > 1 the rounds run in that many worker processes on the storage (a URL:
    they open it themselves), each drawing its candidates from the trials every process
    has made so far: faster where Optuna's own time dominates, but which trial gets which
    candidate then depends on the processes' timing, so only ``jobs`` = 1 repeats a study
    (or a resumed one) exactly. With ``scheduler`` (a Dask scheduler's address) the
    rounds run as tasks on that cluster instead (``jobs`` of them; 1: one per worker
    thread), on a storage every worker reaches.

    Raises
    ------
    ScenarioError
        The storage holds a study of this name and ``resume`` is off, or a different
        study (another scenario, parameters or objectives) and ``resume`` is on.
    """
    with _INTERRUPTS.installed():
        return _run_study(plan, storage, study_name, n_trials, sampler, seed, batch, resume,
                          progress, jobs, scheduler)


def _run_study(plan, storage, study_name, n_trials, sampler, seed, batch, resume, progress,
               jobs, scheduler) -> TuneOutcome:
    import optuna
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    fingerprint = _fingerprint(plan, sampler, seed)
    existing = _study_names(storage)
    if study_name in existing and resume and _unstarted(storage, study_name):
        # Made by a process stopped before it wrote its first trial (or its fingerprint):
        # nothing to keep, and nothing else could continue it.
        optuna.delete_study(study_name=study_name, storage=storage)
        existing.remove(study_name)
        resume = False
    if study_name in existing and not resume:
        raise ScenarioError(f"holds a study {study_name!r} already; pass --resume to continue "
                            "it, or choose another --out or --storage", source=storage)
    if resume and study_name not in existing:
        raise ScenarioError(f"holds no study {study_name!r} to resume", source=storage)
    grid = sampler == "grid"
    if grid:
        n_trials = min(n_trials, grid_size(plan))
    study = optuna.create_study(storage=storage, study_name=study_name,
                                sampler=make_sampler(sampler, plan, seed),
                                directions=plan.directions, load_if_exists=resume)
    if resume:
        if study.user_attrs.get("fingerprint") != fingerprint:
            raise ScenarioError("holds a study of another scenario, parameters, objectives, "
                                "seeds or sampler; --resume needs the same command",
                                source=storage)
    else:
        study.set_user_attr("plan", _plan_doc(plan))
        default = None if grid else _scenario_values(plan)  # a grid runs its own points
        if default is not None:
            study.enqueue_trial(default, user_attrs={"enqueued": "the scenario's own values"})
        # Last: a study with its fingerprint is whole, one without is begun afresh.
        study.set_user_attr("fingerprint", fingerprint)
    distributions = {p.key: p.distribution() for p in plan.params}
    started = time.perf_counter()
    rounds = _Rounds(study, plan, sampler, seed, distributions)
    pending = []
    if resume:
        # A killed process left its round's trials running, and perhaps not all asked:
        # finish the ask it was killed in, ask the rest of the round, then evaluate and
        # tell the round as the process would have.
        for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            if set(t.params) != set(distributions):
                _finish_ask(study, t, plan, sampler, seed, distributions)
        rounds.ask(max(0, study.user_attrs.get("round_end", 0) - rounds.made()))
        pending = [optuna.trial.Trial(study, t._trial_id)
                   for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))]
    if pending:
        rounds.run(pending)
    def tick():
        if progress is not None:
            progress(rounds.finished(), n_trials, _best_value(study, plan))

    parallel = scheduler is not None or jobs > 1
    if parallel and study.get_trials(deepcopy=False, states=(TrialState.WAITING,)):
        # The enqueued trial (the scenario's own values) is this process's first round:
        # two workers could both pop it, and the second one's tell fails.
        rounds.run(rounds.ask(min(batch, max(1, n_trials - rounds.finished()))))
    if scheduler is not None:
        _run_on_dask(plan, storage, study_name, n_trials, sampler, seed, batch, jobs, tick,
                     rounds, scheduler)
    elif jobs > 1:
        _run_workers(plan, storage, study_name, n_trials, sampler, seed, batch, jobs, tick,
                     rounds)
    done = rounds.finished()
    while done < n_trials:
        count = min(batch, n_trials - done)
        # The trials there will be when the round is asked (an enqueued one is popped,
        # not made): a resumed process asks the rest.
        waiting = len(study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))
        study.set_user_attr("round_end", rounds.made() + max(0, count - waiting))
        rounds.run(rounds.ask(count))
        done = rounds.finished()
        if progress is not None:
            progress(done, n_trials, _best_value(study, plan))
    optimiser = rounds.optimiser
    table = trials_table(study, plan)
    best = _best_trials(study, plan)
    for b in best:
        with _INTERRUPTS.allowed():
            b["validation"] = validate(plan, b["params"])
    return TuneOutcome(table, best, int((table.state == "COMPLETE").sum()),
                       time.perf_counter() - started, optimiser, importances(study, plan))


#: Complete trials below which no importances are estimated (PED-ANOVA compares the best
#: 10 % of the trials with all of them: with fewer, that is one or two trials).
MIN_IMPORTANCE_TRIALS = 20


def importances(study, plan: TunePlan) -> dict[str, dict[str, float]]:
    """Each parameter's importance for each objective: Optuna's PED-ANOVA, summing to 1.

    Keyed by the objective's column in trials.csv (``<statistic>_<metric>``), parameters
    in order of importance; empty with one parameter (it has all of it) or fewer than
    :data:`MIN_IMPORTANCE_TRIALS` complete trials.
    """
    import optuna
    from optuna.trial import TrialState

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if len(plan.params) < 2 or len(complete) < MIN_IMPORTANCE_TRIALS:
        return {}
    out = {}
    for j, o in enumerate(plan.objectives):
        # PED-ANOVA measures what it takes to reach *low* values: a maximised objective
        # is negated (and its warning saying so is not for the user).
        sign = -1.0 if o.direction == "maximize" else 1.0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            found = optuna.importance.get_param_importances(
                study, evaluator=optuna.importance.PedAnovaImportanceEvaluator(),
                target=lambda t, j=j, sign=sign: sign * t.values[j])
        out[f"{plan.statistic}_{o.metric}"] = {k: float(v) for k, v in found.items()}
    return out


class _Interrupts:
    """Ctrl-C held while Optuna works on its storage, raised at the next safe point.

    An interrupt that landed inside SQLAlchemy's connection handling printed its
    traceback ("Exception during reset or similar") before smartbeam could say one line.
    The simulation (:meth:`allowed`) is interrupted at once; the storage's reads and
    writes finish first (milliseconds).
    """

    def __init__(self):
        self.held = False
        self.deferring = True

    def __call__(self, signum, frame) -> None:
        # Held even when raised: one raised inside a callback from C (a garbage-collection
        # callback of SQLAlchemy's, CI found) is swallowed there, and the next safe point
        # raises it again instead of losing it.
        self.held = True
        if not self.deferring:
            raise KeyboardInterrupt

    def check(self) -> None:
        if self.held:
            self.held = False
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def allowed(self):
        self.check()
        self.deferring = False
        try:
            yield
        finally:
            self.deferring = True
        self.check()

    @contextlib.contextmanager
    def installed(self):
        """Install the handler for SIGINT (in the main thread only: elsewhere, nothing)."""
        import signal
        import threading

        if threading.current_thread() is not threading.main_thread():
            yield
            return
        self.held, self.deferring = False, True
        previous = signal.signal(signal.SIGINT, self)
        try:
            yield
            self.check()
        finally:
            signal.signal(signal.SIGINT, previous)


#: The one of the study running in this process (its rounds check it).
_INTERRUPTS = _Interrupts()


class _Rounds:
    """Ask, evaluate and tell rounds of one study, in this process (a worker's, too)."""

    def __init__(self, study, plan: TunePlan, sampler: str, seed: int, distributions: dict,
                 worker: int | None = None):
        self.study, self.plan, self.sampler, self.seed = study, plan, sampler, seed
        # Workers asking at once see the same trial count: each seeds its own stream.
        self.worker = worker
        self.grid = sampler == "grid"
        self.distributions = distributions
        self.optimiser = 0.0  # s in Optuna's ask and tell

    def finished(self) -> int:
        from optuna.trial import TrialState

        return len(self.study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,
                                                                TrialState.FAIL)))

    def made(self) -> int:
        return len(self.study.get_trials(deepcopy=False))

    def ask(self, count: int) -> list:
        t0 = time.perf_counter()
        asked = []
        # The number the next new trial gets (reading it from the storage reads every
        # trial: once a round); popping an enqueued trial makes none.
        number = self.made() if count else 0
        for _ in range(count):
            # Each trial's candidate is drawn by a sampler seeded for its number, so that
            # it depends on the trials before it, not on the process: a resumed study
            # draws what the uninterrupted one would have. (The grid sampler's order is
            # fixed by its seed alone.)
            if not self.grid:
                self.study.sampler = make_sampler(
                    self.sampler, self.plan, _trial_seed(self.seed, number, self.worker))
            asked.append(self.study.ask(self.distributions))
            number = max(number, asked[-1].number + 1)
        self.optimiser += time.perf_counter() - t0
        return asked

    def run(self, asked: list) -> None:
        """Evaluate the asked trials in one batch and tell every result."""
        candidates = [dict(t.params) for t in asked]
        t1 = time.perf_counter()
        with _INTERRUPTS.allowed():
            results = evaluate(self.plan, candidates, self.plan.seeds)
        seconds = (time.perf_counter() - t1) / len(asked)
        t0 = time.perf_counter()
        for trial, res in zip(asked, results, strict=True):
            trial.set_user_attr("seconds", seconds)
            if self.worker is not None:  # which of several workers made it
                trial.set_user_attr("worker", self.worker)
            if res.values is None:
                trial.set_user_attr("reason", res.reason)
                _tell(self.study, trial, None, self.grid)
            else:
                trial.set_user_attr("constraints", res.violations)
                for i, v in enumerate(res.violations):
                    trial.set_constraint(str(i), v)
                _tell(self.study, trial, res.values, self.grid)
        self.optimiser += time.perf_counter() - t0


def _shared(storage):
    """The storage for several processes: SQLite waits for its lock instead of failing."""
    import optuna

    if isinstance(storage, str) and storage.startswith("sqlite"):
        return optuna.storages.RDBStorage(storage,
                                          engine_kwargs={"connect_args": {"timeout": 120}})
    return storage


def _work(plan: TunePlan, storage: str, study_name: str, n_trials: int, sampler: str,
          seed: int, batch: int, worker: int, stop: str | None = None) -> float:
    """A worker's part of a study: rounds until ``n_trials`` trials are made.

    ``stop`` names a Dask Event that ends it between rounds (a Dask task cannot be
    stopped from outside). Returns its seconds in Optuna's ask and tell.
    """
    import optuna
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.load_study(study_name=study_name, storage=_shared(storage),
                              sampler=make_sampler(sampler, plan, seed))
    rounds = _Rounds(study, plan, sampler, seed, {p.key: p.distribution() for p in plan.params},
                     worker)
    while True:
        taken = len(study.get_trials(deepcopy=False, states=(
            TrialState.COMPLETE, TrialState.FAIL, TrialState.RUNNING)))
        count = min(batch, n_trials - taken)
        if count <= 0 or (stop is not None and _stopped(stop)):
            return rounds.optimiser
        rounds.run(rounds.ask(count))


def _stopped(name: str) -> bool:
    from distributed import Event

    return Event(name).is_set()


def _run_on_dask(plan: TunePlan, storage, study_name: str, n_trials: int, sampler: str,
                 seed: int, batch: int, jobs: int, tick, rounds: _Rounds,
                 scheduler: str) -> None:
    """Run the study's rounds as tasks on the Dask cluster at ``scheduler``.

    ``jobs`` tasks (1: one per worker thread of the cluster), each :func:`_work` on the
    storage, which every worker must reach (a database's URL, or SQLite on a shared
    file system). Ctrl-C sets the tasks' stop event: each ends after its round.
    """
    import uuid

    from distributed import Event

    from smartbeam_cli.sweep import _connect

    if not isinstance(storage, str):
        raise ScenarioError("a Dask cluster needs a storage URL its workers can reach "
                            "(a database's URL, or sqlite:/// on a shared file system)",
                            source="--scheduler")
    client = _connect(scheduler)
    with client:
        if jobs <= 1:
            jobs = max(1, sum(client.nthreads().values()))
        name = f"smartbeam-tune-stop-{uuid.uuid4().hex}"
        stop = Event(name, client=client)
        futures = [client.submit(_work, plan, storage, study_name, n_trials, sampler, seed,
                                 batch, w, name, pure=False) for w in range(jobs)]
        try:
            while not all(f.done() for f in futures):
                with _INTERRUPTS.allowed():
                    time.sleep(0.5)
                tick()
                for f in futures:
                    if f.status == "error":
                        f.result()  # raises the task's error
            rounds.optimiser += sum(f.result() for f in futures)
            tick()
        except BaseException:
            stop.set()
            client.cancel(futures)
            raise


def _work_in_process(queue, *args) -> None:
    """A worker process's entry: :func:`_work`, its result or its error put on ``queue``."""
    from smartbeam_cli.sweep import _worker_init

    _worker_init()
    try:
        queue.put(("done", _work(*args)))
    except BaseException as exc:  # noqa: BLE001 - the parent raises it
        queue.put(("error", exc))


def _run_workers(plan: TunePlan, storage, study_name: str, n_trials: int, sampler: str,
                 seed: int, batch: int, jobs: int, tick, rounds: _Rounds) -> None:
    """Run the study's rounds in ``jobs`` worker processes on one storage, until done.

    ``tick()`` is called twice a second. Ctrl-C (or a worker's failure) stops every worker
    at once; their trials in flight stay running, for ``--resume`` to finish.
    """
    import multiprocessing
    import queue as queues

    from smartbeam_cli._spawn import sigint_blocked

    if not isinstance(storage, str):
        raise ScenarioError("several processes need a storage URL they can share "
                            "(sqlite:///FILE, or a database's URL)", source="--jobs")
    # spawn, not fork: numba's thread pool does not survive a fork. A worker never acts
    # on Ctrl-C (the parent alone answers it). Plain processes, not a pool: stopped,
    # they are gone at once (a pool's manager thread held the exit for ~2 s).
    ctx = multiprocessing.get_context("spawn")
    results = ctx.Queue()
    procs = [ctx.Process(target=_work_in_process, args=(results, plan, storage, study_name,
                                                        n_trials, sampler, seed, batch, w),
                         daemon=True) for w in range(jobs)]
    try:
        with sigint_blocked():  # the workers ignore Ctrl-C from their first instant
            for proc in procs:
                proc.start()
        done = 0
        while done < jobs:
            try:
                with _INTERRUPTS.allowed():
                    kind, value = results.get(timeout=0.5)
            except queues.Empty:
                tick()
                dead = [p for p in procs if p.exitcode not in (None, 0)]
                if dead:
                    raise RuntimeError(f"a tune worker process died (exit code "
                                       f"{dead[0].exitcode})") from None
                continue
            if kind == "error":
                raise value
            rounds.optimiser += value
            done += 1
        tick()
    except BaseException:
        for proc in procs:
            if proc.pid is not None:  # started
                proc.terminate()
        raise
    finally:
        for proc in procs:
            if proc.pid is not None:
                proc.join(timeout=5)


def _finish_ask(study, trial, plan: TunePlan, sampler: str, seed: int,
                distributions: dict) -> None:
    """Give a trial killed within ``Study.ask`` the parameters that ask would have drawn.

    Optuna makes the trial, then writes its parameters one by one: a process killed in
    between leaves a running trial with some or none of them. The ask is replayed on an
    in-memory copy of the study as it was then (the trials before this one, and this
    one's enqueued values if it had any), with the sampler seeded for its number; the
    parameters (and the sampler's marks, such as the grid point) it lacks are written
    from the replay. So the resumed study is the uninterrupted one, not one with a
    failed trial and every later candidate drawn from a shifted seed.
    """
    import optuna

    replay = optuna.create_study(directions=study.directions, sampler=make_sampler(
        sampler, plan, seed if sampler == "grid" else _trial_seed(seed, trial.number)))
    replay.add_trials([t for t in study.get_trials(deepcopy=False) if t.number < trial.number])
    if "fixed_params" in trial.system_attrs:  # the enqueued trial, popped
        replay.enqueue_trial(trial.system_attrs["fixed_params"])
    drawn = replay.ask(distributions)
    frozen = replay.get_trials(deepcopy=False)[-1]
    storage = study._storage
    for key, value in frozen.system_attrs.items():
        if key not in trial.system_attrs:
            storage.set_trial_system_attr(trial._trial_id, key, value)
    for name, dist in distributions.items():
        if name not in trial.params:
            storage.set_trial_param(trial._trial_id, name,
                                    dist.to_internal_repr(drawn.params[name]), dist)


def _trial_seed(seed: int, number: int, worker: int | None = None) -> int:
    """The seed of the sampler that draws trial ``number`` of a study seeded ``seed``.

    With several worker processes, each (``worker``) has its own.
    """
    key = [seed, number] if worker is None else [seed, number, worker]
    return int(np.random.SeedSequence(key).generate_state(1)[0])


def _tell(study, trial, values, grid: bool) -> None:
    from optuna.trial import TrialState

    try:
        if values is None:
            study.tell(trial, state=TrialState.FAIL)
        else:
            study.tell(trial, values)
    except RuntimeError:
        # The grid sampler stops the study when its last point is told, and Study.stop
        # raises outside optimize(); the trial was stored first (Optuna's tell).
        if not grid:
            raise


def grid_size(plan: TunePlan) -> int:
    """Points of the grid sampler's grid (every choice x every integer)."""
    n = 1
    for p in plan.params:
        n *= len(p.choices) if p.kind == "categorical" else int(p.high) - int(p.low) + 1
    return n


def _study_names(storage: str) -> list[str]:
    """The studies in ``storage``; a one-line error where it cannot be opened as one.

    A SQLite file that is not an Optuna study is refused before Optuna opens it, since
    opening it would add Optuna's tables to a file that is not smartbeam's.
    """
    import optuna

    if isinstance(storage, str) and storage.startswith("sqlite:///"):
        path = Path(storage.removeprefix("sqlite:///"))
        if path.exists() and not _is_optuna_sqlite(path):
            raise ScenarioError(f"{path} is not an Optuna study (another SQLite file, or "
                                "not SQLite at all); refusing to open it (choose another --out "
                                "or --storage)", source="--storage")
        if not path.parent.is_dir():
            raise ScenarioError(f"the folder of {path} does not exist", source="--storage")
    try:
        return [s.study_name for s in optuna.study.get_all_study_summaries(storage)]
    except Exception as exc:  # noqa: BLE001 - SQLAlchemy, drivers and Optuna raise many types
        text = " ".join(str(exc).split())[:200]
        raise ScenarioError(f"cannot open {storage!r} as an Optuna storage: "
                            f"{type(exc).__name__}: {text}", source="--storage") from None


def _is_optuna_sqlite(path: Path) -> bool:
    import sqlite3

    for mode in ("ro", "rw"):
        try:
            con = sqlite3.connect(f"file:{path}?mode={mode}", uri=True)
            try:
                tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE "
                                                    "type='table'")}
            finally:
                con.close()
        except sqlite3.Error as exc:
            # A process killed within a transaction leaves a hot journal, which only a
            # connection that may write rolls back (as Optuna's own would): read-only,
            # SQLite refuses the file.
            if getattr(exc, "sqlite_errorname", "") == "SQLITE_READONLY_ROLLBACK":
                continue
            return False
        return {"studies", "trials"} <= tables
    return False


def _unstarted(storage: str, study_name: str) -> bool:
    """The study has no fingerprint and no trial asked: its process stopped while making it."""
    import optuna
    from optuna.trial import TrialState

    study = optuna.load_study(study_name=study_name, storage=storage)
    return ("fingerprint" not in study.user_attrs
            and all(t.state == TrialState.WAITING for t in study.get_trials(deepcopy=False)))


def _fingerprint(plan: TunePlan, sampler: str, seed: int) -> str:
    import hashlib

    from smartbeam_cli import __version__

    spec = {"raw": plan.raw, "plan": _plan_doc(plan), "sampler": sampler, "seed": seed,
            "version": __version__}
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()


def _plan_doc(plan: TunePlan) -> dict:
    return {"scenario": plan.source, "overrides": plan.overrides,
            "params": [p.__dict__ | {"choices": list(p.choices)} for p in plan.params],
            "objectives": [o.__dict__ for o in plan.objectives], "statistic": plan.statistic,
            "constraints": [c.text for c in plan.constraints], "seeds": plan.seeds,
            "validation_seeds": plan.validation_seeds}


def _scenario_values(plan: TunePlan) -> dict | None:
    """The scenario's own values of the tuned keys, if every one is inside its range."""
    from smartbeam_cli.scenario import scenario_from_dict

    sc = scenario_from_dict(plan.raw, source=plan.source, overrides=plan.overrides,
                            text=plan.text).model_dump(mode="json")
    values = {}
    for p in plan.params:
        node = sc
        for part in p.key.split("."):
            if isinstance(node, list) and re.fullmatch(r"[0-9]+", part) and int(part) < len(
                    node):
                node = node[int(part)]
            elif isinstance(node, dict) and part in node:
                node = node[part]
            else:
                return None
        if p.kind == "categorical":
            if node not in p.choices:
                return None
        elif not (isinstance(node, (int, float)) and not isinstance(node, bool)
                  and p.low <= node <= p.high) or (p.kind == "int" and node != int(node)):
            return None
        values[p.key] = int(node) if p.kind == "int" else node
    return values


def _feasible(trial) -> bool:
    return all(v <= 0 for v in trial.user_attrs.get("constraints", []))


def _best_value(study, plan: TunePlan) -> float | None:
    if len(plan.objectives) > 1:
        return None
    from optuna.trial import TrialState

    done = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
            if _feasible(t)]
    if not done:
        return None
    pick = max if plan.objectives[0].direction == "maximize" else min
    return pick(t.values[0] for t in done)


def _best_trials(study, plan: TunePlan) -> list[dict]:
    """The best feasible trial (one objective) or the feasible Pareto front."""
    from optuna.trial import TrialState

    done = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
            if _feasible(t)]
    if not done:
        return []
    signs = np.array([-1.0 if o.direction == "maximize" else 1.0 for o in plan.objectives])
    costs = np.array([t.values for t in done]) * signs
    if len(plan.objectives) == 1:
        keep = [int(np.argmin(costs[:, 0]))]
    else:
        keep = [i for i in range(len(done)) if not np.any(
            np.all(costs <= costs[i], axis=1) & np.any(costs < costs[i], axis=1))]
    return [{"number": done[i].number, "params": dict(done[i].params),
             "search": dict(zip((o.metric for o in plan.objectives), done[i].values,
                                strict=True))} for i in keep]


def validation_runs(plan: TunePlan, params: dict) -> pd.DataFrame:
    """Every metric of the candidate ``params`` on each validation realisation."""
    from smartbeam_cli.sweep import simulate_points

    return simulate_points(plan.source, plan.raw, plan.text, [plan.point_overrides(params)],
                           [0], plan.validation_seeds)


def validate(plan: TunePlan, params: dict) -> dict:
    """The candidate on the validation seeds, which the search never saw.

    Each objective's statistic and the mean with its 95 % Student-t interval, each
    constraint's left-hand side; or why the candidate failed there.
    """
    from smartbeam_cli.stats import mean_ci

    table = validation_runs(plan, params)
    bad = table[table.status != "ok"]
    if len(bad):
        return {"realisations": len(table),
                "failed": f"{len(bad)} of {len(table)} runs failed: {bad.message.iloc[0]}"}
    out: dict = {"realisations": len(table)}
    for o in plan.objectives:
        v = table[o.metric].to_numpy(float)
        ci = mean_ci(v)
        out[o.metric] = {plan.statistic: STATISTICS[plan.statistic](v), "mean": ci.mean,
                         "ci_low": ci.low, "ci_high": ci.high}
    for c in plan.constraints:
        out.setdefault("constraints", {})[c.text] = c.lhs(table[c.metric].to_numpy(float))
    return out


def trials_table(study, plan: TunePlan) -> pd.DataFrame:
    """One row per trial: number, state, parameters, objectives, constraints, reason, s."""
    rows = []
    for t in study.get_trials(deepcopy=False):
        row = {"trial": t.number, "state": t.state.name}
        for p in plan.params:
            row[p.key] = t.params.get(p.key)
        for j, o in enumerate(plan.objectives):
            row[f"{plan.statistic}_{o.metric}"] = t.values[j] if t.values else np.nan
        for c, v in zip(plan.constraints, t.user_attrs.get("constraints", [np.nan] * len(
                plan.constraints)), strict=True):
            row[f"constraint: {c.text}"] = c.bound + v if c.op in ("<=", "<") else c.bound - v
        row["feasible"] = t.state.name == "COMPLETE" and _feasible(t)
        row["reason"] = t.user_attrs.get("reason", "")
        row["seconds"] = t.user_attrs.get("seconds", np.nan)
        rows.append(row)
    return pd.DataFrame(rows)


def tuned_yaml(plan: TunePlan, best: dict, command: str) -> str:
    """The scenario with the best parameters written in, and a comment on what was tuned."""
    import copy

    import yaml

    from smartbeam_cli.scenario import apply_override

    raw = copy.deepcopy(plan.raw)
    for item in plan.point_overrides(best["params"]):
        apply_override(raw, item, plan.source)
    raw["name"] = f"{raw.get('name', 'scenario')}_tuned"[:100]
    lines = [f"# Tuned by smartbeam: {command}",
             f"# from {plan.source}; trial {best['number']} of the study."]
    for k, v in best["params"].items():
        lines.append(f"#   {k} = {v}")
    val = best.get("validation", {})
    for o in plan.objectives:
        if o.metric in val:
            v = val[o.metric]
            lines.append(f"# {o.metric}: {plan.statistic} {v[plan.statistic]:.6g} over "
                         f"{val['realisations']} fresh realisations (mean {v['mean']:.6g}, "
                         f"95 % interval {v['ci_low']:.6g} to {v['ci_high']:.6g}); search "
                         f"{best['search'][o.metric]:.6g} over {len(plan.seeds)}.")
    return "\n".join(lines) + "\n" + yaml.safe_dump(raw, sort_keys=False)


__all__ = ["Constraint", "Objective", "Param", "TuneOutcome", "TunePlan",
           "evaluate", "parse_constraint", "parse_objective", "parse_param", "plan_tune",
           "run_study", "trials_table", "tuned_yaml", "validate"]
