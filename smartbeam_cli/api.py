"""smartbeam as a library: load a scenario, run it, run many, as the CLI does.

    >>> import smartbeam_cli as sb
    >>> r = sb.run("scenarios/fused_hosm.yaml", seed=3)
    >>> r.metrics["attenuation_db"], r.to_pandas().columns[:4].tolist()
    >>> table = sb.run_many("scenarios/fused_hosm.yaml", seeds=100,
    ...                     grid={"observer.lam": [10, 14, 20]})

A scenario is a YAML file's path, a mapping (as YAML would give), YAML text, or an
already built :class:`~smartbeam_cli.experiment.Experiment`. Overrides are a mapping
(``{"observer.lam": 12}``) or ``KEY.PATH=VALUE`` strings, as ``--set``. Errors are the CLI's:
:class:`~smartbeam_cli.errors.SmartbeamError` with one line naming the source, the key
and the reason.

This module composes the scenario layer, the experiment and the engines; it may import
every module of the package but the CLI.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from smartbeam_cli._json import from_complex_list
from smartbeam_cli.engine import SimulationResult
from smartbeam_cli.errors import ScenarioError
from smartbeam_cli.experiment import Experiment, build, describe, resolve_engine, warnings
from smartbeam_cli.experiment import run as _run
from smartbeam_cli.scenario import load_scenario, parse_yaml, scenario_from_dict

ScenarioLike = str | Path | Mapping | Experiment

#: Most noise seeds of one run_many call, as ``smartbeam sweep --seeds``.
MAX_SEEDS = 10**6


def _seed(value, what: str = "seed") -> int:
    """``value`` as a noise seed: an integer in [0, 2**64), never a bool, float or text."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ScenarioError(f"must be an integer in [0, 2^64), got {value!r} "
                            f"({type(value).__name__})", source=what)
    if not 0 <= int(value) < 2**64:
        raise ScenarioError(f"must be an integer in [0, 2^64), got {int(value)}", source=what)
    return int(value)


def _flatten(mapping: Mapping, prefix: str = "") -> list[str]:
    """``{"observer": {"lam": 12}}`` and ``{"observer.lam": 12}`` as ``["observer.lam=12"]``.

    A nested mapping sets its fields one by one (the others keep the scenario's values);
    each value goes in as JSON, which YAML reads back as the same value and type (the
    string ``"1"`` stays a string, ``None`` is null, a list or numpy array a list).
    """
    import json

    out = []
    for key, value in mapping.items():
        if not isinstance(key, str) or not key or "=" in key:
            raise ScenarioError(f"each key must be a dotted path such as 'observer.lam', got "
                                f"{key!r}", source="overrides")
        path = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out += _flatten(value, f"{path}.")
            continue
        try:
            text = json.dumps(_plain(value), allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"{path}: {value!r} is not a number, string, bool, None, list "
                                f"or mapping of them ({exc})", source="overrides") from None
        out.append(f"{path}={text}")
    return out


def _overrides(value) -> list[str]:
    """``value`` as a list of ``KEY.PATH=VALUE`` strings (None: none; a mapping: flattened)."""
    if value is None:
        return []
    if isinstance(value, Mapping):
        return _flatten(value)
    if isinstance(value, str):
        raise ScenarioError(f"must be a list of KEY.PATH=VALUE strings, not one string "
                            f"({value[:40]!r}): write [{value[:40]!r}]", source="overrides")
    try:
        items = list(value)
    except TypeError:
        raise ScenarioError(f"must be a list of KEY.PATH=VALUE strings, got "
                            f"{type(value).__name__}", source="overrides") from None
    for item in items:
        if not isinstance(item, str):
            raise ScenarioError(f"each item must be a KEY.PATH=VALUE string, got {item!r}",
                                source="overrides")
    return items


def _plain(value):
    """Python values for numpy scalars and arrays (a notebook's np.linspace as grid values)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def load(scenario: ScenarioLike, overrides: Sequence[str] = ()) -> Experiment:
    """The scenario's blocks, designed and ready to run.

    Parameters
    ----------
    scenario : path, mapping, YAML text or Experiment
        A string is a path when it names a file, else YAML text.
    overrides : mapping or sequence of str
        Scenario fields to change before validation: ``{"observer.lam": 10}`` (nested
        mappings set fields one by one: ``{"observer": {"lam": 10, "W": 4}}``, the
        block's other keys kept) or ``KEY.PATH=VALUE`` strings as ``--set`` takes them
        (``["observer.lam=10"]``). To replace a whole block, give it as a string:
        ``["observer={kind: kalman}"]``.

    Raises
    ------
    SmartbeamError
        Bad input or a failing design, in one line.
    """
    overrides = _overrides(overrides)
    try:
        return _load(scenario, overrides)
    except ScenarioError as exc:
        if exc.source != "--set":
            raise
        # The same errors as the CLI's, about this function's argument, not a flag.
        raise ScenarioError(exc.reason, source="overrides", key=exc.key) from None


def _load(scenario: ScenarioLike, overrides: list[str]) -> Experiment:
    if isinstance(scenario, Experiment):
        if overrides:
            return _load(scenario.scenario.model_dump(mode="json"), overrides)
        return scenario
    if isinstance(scenario, Mapping):
        from smartbeam_cli.scenario import check_depth

        check_depth(scenario, "<mapping>")
        sc = scenario_from_dict(dict(scenario), source="<mapping>", overrides=overrides,
                                label="overrides")
        return build(sc, source="<mapping>")
    if not isinstance(scenario, str | Path):
        raise ScenarioError(f"must be a path, a mapping, YAML text or an Experiment, got "
                            f"{type(scenario).__name__}", source="scenario")
    if isinstance(scenario, Path) or ("\n" not in scenario and Path(scenario).is_file()):
        return build(load_scenario(scenario, overrides, label="overrides"),
                     source=str(scenario))
    if "\n" not in scenario and (scenario.endswith((".yaml", ".yml")) or "/" in scenario
                                 or "\\" in scenario or Path(scenario).is_dir()):
        # One line that names a file: a missing file, not YAML text missing every key.
        return build(load_scenario(scenario, overrides, label="overrides"),
                     source=str(scenario))
    raw = parse_yaml(str(scenario), "<text>")
    sc = scenario_from_dict(raw if isinstance(raw, dict) else {}, source="<text>",
                            overrides=list(overrides), text=str(scenario), label="overrides")
    return build(sc, source="<text>")


def _native(value, key: str = ""):
    """The design report's JSON form as numpy values.

    Matrices and vectors become float arrays, eigenvalues and zeros complex arrays
    (JSON gives a complex number as [re, im]).
    """
    if isinstance(value, Mapping):
        return {k: _native(v, k) for k, v in value.items()}
    if not isinstance(value, list) or not value:
        return value
    if key.endswith(("eigenvalues", "zeros")):
        return from_complex_list(value)
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError):  # a list of checks (mappings) or of strings
        return [_native(v) for v in value]
    return array


class Design(Mapping):
    """A designed loop's numbers by name, as numpy values (read only).

    The report of ``smartbeam design --json`` with matrices and vectors as float arrays
    and eigenvalues and zeros as complex arrays. Each section is reached by attribute or
    by key, and tab completion lists them::

        d = sb.design("scenarios/fused_hosm.yaml")
        d.plant.Phi_tau            # (n, n): x(k+1) = Phi x(k) + Gamma u(k) + E d(k)
        d["observer"]["Gl"]        # the same array as d.observer.Gl
        d.controller.closed_loop_eigenvalues
        d.to_dict()                # plain nested dicts of copies, to change or to store

    Sections: ``plant`` (``tau`` s, ``Phi_tau``, ``Gamma_tau`` per V, ``E_tau`` per unit
    of the drive d, output row ``C``, similarity ``T`` to the canonical form,
    ``open_loop_eigenvalues``), ``observer_input`` (the fused or single measurement: its
    ``weights`` and ``variance`` V^2), ``observer`` (its kind, gains and error
    eigenvalues), ``controller`` (its gains and closed-loop eigenvalues) and ``checks``
    (the design conditions, each a mapping with ``passed``). Which keys a section has
    depends on its block: ``repr(d.observer)`` lists them. Nothing can be assigned, and
    the arrays are not writeable: a design is changed through its scenario.
    """

    def __init__(self, data: Mapping, name: str = "design"):
        def frozen(key, value):
            if isinstance(value, Mapping):
                return Design(value, f"{name}.{key}")
            if isinstance(value, np.ndarray):
                value = value.copy()
                value.setflags(write=False)
            return value

        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_data", {k: frozen(k, v) for k, v in data.items()})

    def __getitem__(self, key):
        try:
            return self._data[key]
        except KeyError:
            raise KeyError(f"{self._name} has no {key!r}; it has "
                           f"{', '.join(self._data)}") from None

    def __iter__(self):
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        try:
            return self[name]
        except KeyError as exc:
            raise AttributeError(*exc.args) from None

    def __setattr__(self, name: str, value) -> None:
        raise AttributeError(f"{self._name} is read only: change the scenario "
                             "(overrides) and design it again")

    __delattr__ = __setattr__

    def __eq__(self, other) -> bool:
        if not isinstance(other, Design):
            return NotImplemented
        return list(self._data) == list(other._data) and all(
            np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b
            for a, b in zip(self._data.values(), other._data.values(), strict=True))

    __hash__ = None

    def to_dict(self) -> dict:
        """Plain nested dicts with copies of the arrays (writeable)."""
        return {k: v.to_dict() if isinstance(v, Design) else
                np.array(v) if isinstance(v, np.ndarray) else v for k, v in self._data.items()}

    def __dir__(self) -> list[str]:
        return sorted(set(self._data) | set(super().__dir__()))

    def __repr__(self) -> str:
        def shown(v) -> str:
            if isinstance(v, np.ndarray):
                if v.ndim == 0 or v.size <= 4:  # a short vector: its values
                    return np.array2string(v, precision=4, separator=", ")
                return f"array{v.shape}"
            if isinstance(v, Design):
                return "{" + ", ".join(v) + "}"
            if isinstance(v, list):
                return f"[{len(v)} items]"
            return repr(v)

        return "Design(" + ", ".join(f"{k}={shown(v)}" for k, v in self._data.items()) + ")"


def design(scenario: ScenarioLike, overrides: Mapping | Sequence[str] = ()) -> Design:
    """The scenario's designed loop, by name, without running it (``smartbeam design``).

    Parameters
    ----------
    scenario : path, mapping, YAML text or Experiment
    overrides : mapping or sequence of str
        As :func:`load`'s.

    Returns
    -------
    Design

    Raises
    ------
    ScenarioError, DesignError
        Bad input or a failing design, in one line.
    """
    experiment = scenario if isinstance(scenario, Experiment) else load(scenario, overrides)
    return Design(_native(describe(experiment)))


#: The metrics a Run's one-line repr shows, where it has them.
_REPR_METRICS = ("attenuation_db", "output_ise", "max_abs_control")


@dataclass(repr=False)
class Run:
    """One simulated run: its signals, metrics, design and warnings.

    Attributes
    ----------
    experiment : Experiment
        What was run.
    seed : int
        The noise seed.
    engine : str
        ``"reference"`` or ``"compiled"``.
    result : SimulationResult
        Every recorded signal.
    metrics : dict
        Every index (``smartbeam_cli.metrics``), by name.
    warnings : list of str
        Soft warnings (sufficient conditions, an unlimited peak drive above 200 V).
    """

    experiment: Experiment
    seed: int
    engine: str
    result: SimulationResult
    metrics: dict
    warnings: list = field(default_factory=list)

    def to_pandas(self):
        """The time series, one row per sample (the columns of ``timeseries.csv``)."""
        return self.result.to_pandas()

    @property
    def design(self) -> Design:
        """The designed loop, by name (:class:`Design`: ``r.design.plant.Phi_tau``).

        Matrices and vectors are float arrays, eigenvalues and zeros complex arrays, the
        checks a list of mappings. The JSON form itself:
        :func:`smartbeam_cli.experiment.describe`.
        """
        return design(self.experiment)

    def _shown(self) -> list[tuple[str, str]]:
        return [(k, f"{self.metrics[k]:.4g}") for k in _REPR_METRICS if k in self.metrics]

    def __repr__(self) -> str:
        items = ", ".join(f"{k}={v}" for k, v in self._shown())
        return (f"Run({self.experiment.scenario.name!r}, seed={self.seed}, "
                f"engine={self.engine!r}, {len(self.result.t)} samples, {items})")

    def _repr_html_(self) -> str:
        from html import escape

        rows = "".join(f"<tr><td>{escape(k)}</td><td>{escape(v)}</td></tr>"
                       for k, v in self._shown())
        return (f"<b>Run</b> {escape(self.experiment.scenario.name)}, seed {self.seed}, "
                f"{escape(self.engine)} engine, {len(self.result.t)} samples"
                f"<table>{rows}</table>" + "".join(
                    f"<div>warning: {escape(w)}</div>" for w in self.warnings))

    def to_control(self) -> dict:
        """The loop as python-control systems (:func:`smartbeam_cli.export.to_control`).

        ``plant``, and for a linear loop ``controller`` and ``closed_loop``.
        """
        from smartbeam_cli.export import to_control

        return to_control(self.experiment.loop)

    def plot(self):
        """A matplotlib figure of the output (closed and open loop) and the control."""
        from smartbeam_cli.figures import run_figure

        return run_figure(self.result, run_title(self.experiment.scenario.name, self.seed,
                                                 self.metrics))


def run_title(name: str, seed: int, metrics: dict) -> str:
    """The title of a run's figure: scenario, seed, and what the attenuation measures."""
    att = metrics.get("attenuation_db")
    return f"{name}, seed {seed}" + ("" if att is None or not np.isfinite(att) else
                                     f": attenuation {att:+.1f} dB (output ISE, open loop / "
                                     "closed loop)")


def run(scenario: ScenarioLike, seed: int | None = None, engine: str = "auto",
        overrides: Mapping | Sequence[str] = ()) -> Run:
    """Simulate one run of ``scenario`` (default seed: the scenario's own).

    ``engine`` as ``smartbeam run --engine``: ``auto``, ``compiled``, ``reference`` or
    ``c`` (the exported C controller in the loop); the numbers are those of ``smartbeam
    run`` with the same scenario, seed and engine.
    """
    from smartbeam_cli.errors import check_memory
    from smartbeam_cli.experiment import run_memory

    experiment = load(scenario, overrides)
    seed = experiment.scenario.seed if seed is None else _seed(seed)
    check_memory(run_memory(experiment), f"a run of {len(experiment.disturbance):,} samples",
                 source="run")
    engine = resolve_engine(experiment, engine)
    result, metrics = _run(experiment, seed, engine=engine)
    return Run(experiment, seed, engine, result, metrics, warnings(experiment, metrics))


def run_many(scenario: ScenarioLike, seeds: int | Sequence[int] = 100,
             grid: Mapping[str, Sequence] | None = None,
             overrides: Mapping | Sequence[str] = ()):
    """Every grid point with every seed, in one batch of the compiled engine.

    Parameters
    ----------
    scenario : path, mapping, YAML text or Experiment
    seeds : int or sequence of int
        The noise seeds, or how many: ``smartbeam sweep``'s realisations of the
        scenario's seed (the same at every point: paired).
    grid : mapping, optional
        ``KEY.PATH -> values``; the cartesian product of the axes (none: one point).
    overrides : sequence of str
        Applied at every point, before the grid's values.

    Returns
    -------
    pandas.DataFrame
        One row per point and seed: ``point``, ``seed``, each axis, ``failed`` (the
        reason, or empty) and every metric.
    """
    import pandas as pd
    import yaml

    from smartbeam_cli.errors import check_memory
    from smartbeam_cli.experiment import draw_columns, simulate_experiments
    from smartbeam_cli.sweep import MAX_POINTS, MAX_RUNS, realisation_seeds

    overrides = _overrides(overrides)
    base = load(scenario, overrides)
    raw = base.scenario.model_dump(mode="json")
    if isinstance(seeds, int | np.integer) and not isinstance(seeds, bool):
        if not 1 <= int(seeds) <= MAX_SEEDS:
            raise ScenarioError(f"must be from 1 to {MAX_SEEDS:,} realisations, got "
                                f"{int(seeds)}", source="seeds")
        seeds = realisation_seeds(base.scenario.seed, int(seeds))
    elif isinstance(seeds, str | bytes | Mapping) or not isinstance(seeds, Sequence | np.ndarray):
        raise ScenarioError(f"must be a count or a list of integer seeds, got {seeds!r}",
                            source="seeds")
    seeds = [_seed(s, "seeds") for s in seeds]
    if not 1 <= len(seeds) <= MAX_SEEDS:
        raise ScenarioError(f"must hold from 1 to {MAX_SEEDS:,} seeds, got {len(seeds)}",
                            source="seeds")
    if grid is not None and not isinstance(grid, Mapping):
        raise ScenarioError(f"must map KEY.PATH to a list of values, got "
                            f"{type(grid).__name__}", source="grid")
    keys = list(grid or {})
    axes = []
    from smartbeam_cli.sweep import RESERVED_COLUMNS

    for k in keys:
        if not isinstance(k, str) or k in RESERVED_COLUMNS or k in ("failed",):
            # A grid key named like a column (seed: the scenario's) would overwrite the
            # column of the noise seeds actually used.
            raise ScenarioError(f"{k!r} is a column of run_many's table already (the noise "
                                "seeds are the seeds argument, not a grid axis)",
                                source="grid", key=str(k))
        values = _plain(grid[k])
        if isinstance(values, str | bytes | Mapping) or not isinstance(values, Sequence):
            raise ScenarioError(f"must be a list of values, got {values!r} (write [{values!r}] "
                                "for one)", source="grid", key=str(k))
        if not values:
            raise ScenarioError("has no values", source="grid", key=str(k))
        axes.append([_plain(v) for v in values])
    n_points = int(np.prod([len(a) for a in axes])) if axes else 1
    if n_points > MAX_POINTS or n_points * len(seeds) > MAX_RUNS:
        raise ScenarioError(f"{n_points:,} points x {len(seeds):,} seeds exceed the limits of "
                            f"{MAX_POINTS:,} points and {MAX_RUNS:.0e} runs", source="grid")
    check_memory(n_points * len(seeds) * 3 * 300 + 400 * 2**20,
                 f"{n_points:,} points x {len(seeds):,} seeds", source="run_many")
    points = list(itertools.product(*axes)) if keys else [()]
    experiments = []
    for values in points:
        items = [*overrides, *(f"{k}={yaml.safe_dump(v, default_flow_style=True).strip()}"
                               .replace("\n...", "") for k, v in zip(keys, values,
                                                                    strict=True))]
        experiments.append(load(raw, items) if items else base)
    res = simulate_experiments(experiments, seeds)
    rows = []
    for j, values in enumerate(points):
        for r, seed in enumerate(seeds):
            b = j * len(seeds) + r
            rows.append({"point": j, "seed": seed, **dict(zip(keys, values, strict=True)),
                         "failed": res.messages[b] or "",
                         **dict(zip(res.names, res.metrics[b], strict=True)),
                         **draw_columns(experiments[j], seed)})
    return pd.DataFrame(rows)


@dataclass
class Tuned:
    """A finished ``tune`` study (see :func:`tune`).

    Attributes
    ----------
    trials : pandas.DataFrame
        One row per trial, as ``trials.csv``.
    best : list of dict
        The best trial (one objective) or the Pareto front: its number, parameters,
        search values and validated values with their 95 % intervals.
    experiment : Experiment or None
        The scenario with the (first) best parameters, ready to :func:`run`.
    """

    trials: object
    best: list
    experiment: Experiment | None


def tune(scenario: str | Path, params: Sequence[str], objectives: Sequence[str],
         statistic: str = "mean", constraints: Sequence[str] = (),
         overrides: Mapping | Sequence[str] = (), seeds: int = 16, trials: int = 50,
         sampler: str = "tpe", batch: int = 8, storage=None, seed: int | None = None,
         validation_seeds: int | None = None, resume: bool = False, jobs: int = 1,
         scheduler: str | None = None) -> Tuned:
    """``smartbeam tune`` as a function: the same options, an in-memory study by default.

    ``params``, ``objectives`` and ``constraints`` are the CLI's strings
    (``"observer.lam=2:200:log"``, ``"attenuation_db:max"``,
    ``"q95(max_abs_control) <= 5"``); ``storage`` any Optuna storage or URL (default:
    in memory, gone with the process; ``jobs`` > 1 worker processes or a Dask
    ``scheduler`` need a URL they can open). Raises SmartbeamError on bad input.
    """
    import optuna

    from smartbeam_cli.tuning import make_sampler, plan_tune, run_study

    if not isinstance(scenario, str | Path):
        raise ScenarioError("must be a scenario file's path", source="scenario")
    plan = plan_tune(scenario, list(params), list(objectives), statistic, list(constraints),
                     _overrides(overrides), seeds, None if seed is None else _seed(seed),
                     validation_seeds)
    make_sampler(sampler, plan, 0)
    if isinstance(trials, bool) or not isinstance(trials, int) or not 1 <= trials <= 100_000:
        raise ScenarioError(f"must be from 1 to 100000, got {trials!r}", source="trials")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or not 1 <= jobs <= 256:
        raise ScenarioError(f"must be from 1 to 256, got {jobs!r}", source="jobs")
    store = optuna.storages.InMemoryStorage() if storage is None else storage
    outcome = run_study(plan, store, "smartbeam", trials, sampler, int(plan.seeds[0] % 2**32),
                        batch, resume, jobs=jobs, scheduler=scheduler)
    best = outcome.best[0]["params"] if outcome.best else None
    experiment = None if best is None else load(scenario, plan.point_overrides(best))
    return Tuned(outcome.trials, outcome.best, experiment)


__all__ = ["Run", "Tuned", "load", "run", "run_many", "tune"]


def export(scenario: ScenarioLike, target: str = "c", precision: str = "double",
           seed: int | None = None, overrides: Mapping | Sequence[str] = (),
           out: str | Path | None = None, timing: bool = True) -> tuple[dict, dict]:
    """``smartbeam export``: the files (name -> text or bytes) and the report.

    ``target`` is ``c``, ``python-control``, ``mat`` or ``json``
    (:func:`smartbeam_cli.export.files`). With ``out`` the files are also written to
    ``out/<name>/``, as the CLI writes them (replacing only a folder smartbeam wrote).
    """
    from smartbeam_cli.atomic import write_folder_atomically
    from smartbeam_cli.experiment import case, realisation
    from smartbeam_cli.export import files

    experiment = load(scenario, overrides)
    seed = experiment.scenario.seed if seed is None else _seed(seed)
    written, doc = files(case(realisation(experiment, seed)), seed, target, precision,
                         experiment.scenario.name, timing)
    if out is not None:
        write_folder_atomically(Path(out) / experiment.scenario.name, written)
    return written, doc


def to_control(scenario: ScenarioLike, overrides: Mapping | Sequence[str] = ()) -> dict:
    """The scenario's loop as python-control systems (see :meth:`Run.to_control`)."""
    from smartbeam_cli.export import to_control as systems

    return systems(load(scenario, overrides).loop)
