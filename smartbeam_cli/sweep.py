"""Parameter sweeps: a cartesian grid of scenario fields x noise seeds, batched and resumable.

A sweep is planned (:func:`plan_sweep`: parse the grid, validate every point's
scenario up front), split into tasks of whole points, and run (:func:`run_sweep`)
in this process, in worker processes, or on a Dask cluster. Each finished task
is saved in a journal inside the output folder, so an interrupted sweep resumes
without recomputing or losing finished points; the tables are written, each
atomically, once every task is done.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import re
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from smartbeam_cli import __version__
from smartbeam_cli.batch import METRICS
from smartbeam_cli.errors import ScenarioError, SmartbeamError
from smartbeam_cli.scenario import check_depth, read_scenario_file, scenario_from_dict

#: Runs per task: big enough to fill the batch engine, small enough that an
#: interruption loses little and ``--jobs`` has tasks to share out.
RUNS_PER_TASK = 4096
#: Largest grid accepted, in runs (points x seeds).
MAX_RUNS = 10**8
#: Columns every sweep table has: a grid axis of the same name would collide with them.
RESERVED_COLUMNS = frozenset(("point", "realisation", "seed", "status", "message", *METRICS))
#: Seconds to wait for a Dask scheduler to answer before giving up.
SCHEDULER_TIMEOUT = 5
#: Largest number of grid points (each is validated up front, ~0.3 ms a point).
MAX_POINTS = 10**5


@dataclass(frozen=True)
class Axis:
    """One swept scenario field and its values, in grid order."""

    key: str
    values: tuple


def parse_grid(item: str) -> Axis:
    """Parse one ``--grid`` item.

    Forms
    -----
    ``KEY=V1,V2,...``
        The listed values, each read as YAML (numbers, strings, booleans; lists
        and mappings in flow style, ``observer.poles=[0.3,0.8,-0.3,-0.8],[0.1,0.2,0.3,0.4]``).
    ``KEY=START:STOP:NUM``
        ``NUM`` values evenly spaced from START to STOP, both included
        (``numpy.linspace``).
    ``KEY=START:STOP:NUM:log``
        ``NUM`` values evenly spaced in log from START to STOP, both > 0
        (``numpy.geomspace``).

    Raises
    ------
    ScenarioError
        On any other form, naming ``--grid`` and the key.
    """
    key, sep, spec = item.partition("=")
    key = key.strip()
    if not sep or not key or not spec.strip():
        raise ScenarioError(f"{item!r} must look like KEY=V1,V2,... or KEY=START:STOP:NUM[:log]",
                            source="--grid")
    if ":" in spec and "," not in spec and not spec.lstrip().startswith(("[", "{")):
        return Axis(key, _parse_range(key, spec))
    if any(c in spec for c in "[{"):
        # Lists or mappings as values ("[0.1, 0.2],[0.3, 0.4]"): read the whole item as
        # one YAML flow sequence, so commas inside brackets do not split values.
        try:
            values = yaml.safe_load(f"[{spec}]")
            check_depth(values, "--grid")  # deep nesting, and aliases expanding without end
        except (yaml.YAMLError, RecursionError):
            raise ScenarioError(f"{spec[:60]!r} is not a comma-separated list of YAML values "
                                "(or is nested too deep)", source="--grid", key=key) from None
        except ScenarioError as exc:
            raise ScenarioError(exc.reason, source="--grid", key=key) from None
        if any(v is None for v in values):
            raise ScenarioError(f"empty value in {spec!r}", source="--grid", key=key)
        return Axis(key, tuple(_scalar(v) if isinstance(v, str) else v for v in values))
    values = []
    for text in spec.split(","):
        if not text.strip():
            raise ScenarioError(f"empty value in {spec!r}", source="--grid", key=key)
        try:
            values.append(_scalar(text))
            check_depth(values[-1], "--grid")
        except (yaml.YAMLError, RecursionError):
            raise ScenarioError(f"value {text[:60]!r} is not valid YAML (or is nested too "
                                "deep)", source="--grid", key=key) from None
        except ScenarioError as exc:
            raise ScenarioError(exc.reason, source="--grid", key=key) from None
    return Axis(key, tuple(values))


def _scalar(text: str):
    """A number if ``text`` is one (YAML 1.1 reads ``1e9`` as a string), else YAML."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return yaml.safe_load(text)


def _parse_range(key: str, spec: str) -> tuple:
    parts = [p.strip() for p in spec.split(":")]
    log = len(parts) == 4 and parts[3] == "log"
    if len(parts) not in (3, 4) or (len(parts) == 4 and not log):
        raise ScenarioError(f"range {spec!r} must be START:STOP:NUM or START:STOP:NUM:log",
                            source="--grid", key=key)
    try:
        start, stop = float(parts[0]), float(parts[1])
    except ValueError:
        raise ScenarioError(f"START and STOP of {spec!r} must be numbers", source="--grid",
                            key=key) from None
    if not (math.isfinite(start) and math.isfinite(stop)):
        raise ScenarioError(f"START and STOP of {spec!r} must be finite", source="--grid",
                            key=key)
    if not re.fullmatch(r"[0-9]+", parts[2]) or int(parts[2]) < 1:
        raise ScenarioError(f"NUM of {spec!r} must be a whole number >= 1", source="--grid",
                            key=key)
    num = int(parts[2])
    if num > MAX_POINTS:
        raise ScenarioError(f"NUM of {spec!r} exceeds the limit of {MAX_POINTS:,} grid points",
                            source="--grid", key=key)
    if log:
        if start <= 0 or stop <= 0:
            raise ScenarioError(f"a log range needs START and STOP > 0, got {spec!r}",
                                source="--grid", key=key)
        values = np.geomspace(start, stop, num)
    else:
        values = np.linspace(start, stop, num)
    return tuple(float(v) for v in values)


def realisation_seeds(seed: int, n: int) -> list[int]:
    """``n`` distinct noise seeds derived from ``seed`` (``numpy.random.SeedSequence``).

    Each is a plain 64-bit integer, so any realisation can be rerun alone with
    ``smartbeam run --seed``. The list for ``n`` is a prefix of the list for any
    larger ``n``. (32-bit seeds would repeat: among 10^5 of them a collision is
    more likely than not.)
    """
    if n < 1:
        raise ScenarioError(f"need at least one seed, got {n}", source="--seeds")
    sequence = np.random.SeedSequence(seed)
    extra = 0
    while True:
        # Duplicates (about n^2 / 2^65 of them) are dropped keeping first occurrences,
        # which keeps the prefix property.
        state = sequence.generate_state(n + extra, dtype=np.uint64)
        unique = list(dict.fromkeys(int(s) for s in state))
        if len(unique) >= n:
            return unique[:n]
        extra += n - len(unique)


@dataclass
class SweepPlan:
    """Everything a sweep needs, validated: the scenario, the grid points and the seeds."""

    source: str
    raw: dict
    text: str | None
    overrides: list[str]
    axes: list[Axis]
    seeds: list[int]
    points: list[dict] = field(default_factory=list)
    #: SHA-256 of every drive file a point reads (path -> digest): part of the fingerprint,
    #: so that a journal of runs on an older file is never merged with runs on the new one.
    drives: dict = field(default_factory=dict)

    @property
    def n_runs(self) -> int:
        """Points x seeds."""
        return len(self.points) * len(self.seeds)

    def point_overrides(self, point: dict) -> list[str]:
        """The ``--set`` items, then the point's grid values, as ``KEY=JSON`` overrides."""
        return self.overrides + [f"{k}={json.dumps(v)}" for k, v in point.items()]

    def fingerprint(self) -> str:
        """Hash of what determines the numbers, to refuse resuming a different sweep."""
        spec = {"raw": self.raw, "overrides": self.overrides,
                "axes": [[a.key, list(a.values)] for a in self.axes], "seeds": self.seeds,
                "version": __version__, **({"drives": self.drives} if self.drives else {})}
        return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()


def plan_sweep(path: str | Path, grid: Sequence[str], overrides: Sequence[str] | None = None,
               n_seeds: int = 1, seed: int | None = None) -> SweepPlan:
    """Parse the grid and validate the scenario of every point before anything runs.

    Raises
    ------
    ScenarioError
        Bad grid item, repeated key, or a point whose scenario is invalid (the
        message names the point's values).
    """
    raw, text = read_scenario_file(path)
    source = str(path)
    axes = [parse_grid(g) for g in grid]
    if not axes:
        raise ScenarioError("give at least one --grid KEY=VALUES", source="sweep")
    keys = [a.key for a in axes]
    for k in keys:
        if keys.count(k) > 1:
            raise ScenarioError("swept twice", source="--grid", key=k)
        if k in RESERVED_COLUMNS or k.startswith("segment_"):
            raise ScenarioError(f"is a column of the sweep's table already ({k!r}); the noise "
                                "seeds are --seeds and --seed, not a grid axis", source="--grid",
                                key=k)
    n_points = math.prod(len(a.values) for a in axes)
    if n_points > MAX_POINTS:
        raise ScenarioError(f"{n_points:,} grid points exceed the limit of {MAX_POINTS:,} (every "
                            "point is validated before anything runs)", source="--grid")
    from smartbeam_cli.errors import check_memory

    # The table is held three times at the end (frame, CSV text, Parquet): ~300 bytes a
    # run each, for ~20 metric and 6 other columns.
    check_memory(n_points * n_seeds * 3 * 300 + 400 * 2**20,
                 f"a sweep of {n_points:,} points x {n_seeds:,} seeds", source="sweep")
    if n_points * n_seeds > MAX_RUNS:
        raise ScenarioError(f"{n_points} points x {n_seeds} seeds exceeds {MAX_RUNS:.0e} runs",
                            source="sweep")
    base = scenario_from_dict(raw, source=source, overrides=list(overrides or []), text=text)
    _check_unswept(base, source, axes)
    seeds = realisation_seeds(base.seed if seed is None else seed, n_seeds)
    plan = SweepPlan(source, raw, text, list(overrides or []), axes, seeds)
    for values in np.ndindex(*(len(a.values) for a in axes)):
        point = {a.key: a.values[i] for a, i in zip(axes, values, strict=True)}
        try:
            sc = scenario_from_dict(raw, source=source, overrides=plan.point_overrides(point),
                                    text=text, origins=dict.fromkeys(point, "--grid"))
        except ScenarioError as exc:
            where = ", ".join(f"{k}={v}" for k, v in point.items())
            raise ScenarioError(f"at grid point {where}: {exc.reason}", source=source) from None
        if any(seg.kind == "file" and seg.path not in plan.drives for seg in sc.excitation):
            from smartbeam_cli.experiment import drive_file_digests

            plan.drives.update(drive_file_digests(sc))
        plan.points.append(point)
    return plan


def _check_unswept(base, source: str, axes) -> None:
    """Refuse a scenario whose design fails in a block that no grid axis changes.

    Such a failure (a missing drive file, a 60 Hz sine at 100 Hz sampling) would fail
    every point alike: it is bad input, not a result to tabulate.
    """
    from smartbeam_cli.experiment import build

    try:
        build(base, source=source)
    except SmartbeamError as exc:
        block = (exc.key or "").split(".")[0]
        if not block or not any(a.key.split(".")[0] == block for a in axes):
            raise exc.located(source=source) from None


def simulate_points(source: str, raw: dict, text: str | None, point_overrides: list[list[str]],
                    point_ids: list[int], seeds: list[int]) -> pd.DataFrame:
    """Simulate every seed of the given points; one row per (point, seed).

    A point whose design fails gives failed rows with the reason; a run that
    fails gives a failed row; the others are unaffected. Module-level so that
    worker processes and Dask can run it.
    """
    from smartbeam_cli.experiment import draw_columns, simulate_experiments

    frames: list[pd.DataFrame] = []
    groups: dict[tuple, list] = {}  # shape -> [(point, Experiment)]
    for pid, ovr in zip(point_ids, point_overrides, strict=True):
        try:
            e = _point_experiment(source, raw, text, ovr)
        except SmartbeamError as exc:
            nan = np.full((len(seeds), len(METRICS)), np.nan)
            frames.append(_rows([pid] * len(seeds), np.arange(len(seeds)), seeds, nan,
                                [f"design: {exc.reason}"] * len(seeds)))
            continue
        groups.setdefault((e.loop.plant.n, len(e.loop.sensors), len(e.disturbance)),
                          []).append((pid, e))
    for members in groups.values():
        experiments = [e for _, e in members]
        try:
            result = simulate_experiments(experiments, seeds, jobs=1)
        except SmartbeamError as exc:  # a realisation of an uncertain plant failed
            nan = np.full((len(seeds) * len(members), len(METRICS)), np.nan)
            frames.append(_rows(np.repeat([pid for pid, _ in members], len(seeds)),
                                np.tile(np.arange(len(seeds)), len(members)),
                                seeds * len(members), nan,
                                [f"design: {exc.reason}"] * (len(seeds) * len(members))))
            continue
        # Each run of an uncertain plant records the modal multipliers drawn for it.
        draws: dict[str, np.ndarray] = {}
        for j, e in enumerate(experiments):
            for r, seed in enumerate(seeds):
                for name, value in draw_columns(e, seed).items():
                    draws.setdefault(name, np.full(len(seeds) * len(members), np.nan))[
                        j * len(seeds) + r] = value
        frames.append(_rows(np.repeat([pid for pid, _ in members], len(seeds)),
                            np.tile(np.arange(len(seeds)), len(members)),
                            seeds * len(members), result.metrics, result.messages,
                            result.names, draws))
    return pd.concat(frames, ignore_index=True)


def prepare(plan: SweepPlan) -> None:
    """Compile, or load from numba's cache, the batch engine for the plan's first point.

    See :func:`smartbeam_cli.batch.prepare`. A first point whose design fails is
    left to :func:`run_sweep` to report.
    """
    from smartbeam_cli.batch import prepare as prepare_loop
    from smartbeam_cli.experiment import case

    try:
        first = _point_experiment(plan.source, plan.raw, plan.text,
                                  plan.point_overrides(plan.points[0]))
    except SmartbeamError:
        return
    c = case(first)
    prepare_loop(c, len(plan.points) * len(plan.seeds) * len(c.disturbance))


def _point_experiment(source: str, raw: dict, text: str | None, overrides: list[str]):
    """One grid point: the scenario with the point's overrides, designed."""
    from smartbeam_cli.experiment import build

    return build(scenario_from_dict(raw, source=source, overrides=overrides, text=text),
                 source=source)


def _rows(points, realisations, seeds, metrics: np.ndarray, messages,
          names=METRICS, extra: dict | None = None) -> pd.DataFrame:
    """One row per run: the table's columns, built column-wise."""
    frame = pd.DataFrame({
        "point": np.asarray(points, dtype=np.int64),
        "realisation": np.asarray(realisations, dtype=np.int64),
        "seed": np.asarray(seeds, dtype=np.uint64),
        "status": ["ok" if m is None else "failed" for m in messages],
        "message": [m or "" for m in messages],
    })
    for c, name in enumerate(names):
        frame[name] = metrics[:, c]
    for name, values in (extra or {}).items():
        frame[name] = values
    return frame


def _metric_columns(table: pd.DataFrame) -> list[str]:
    """The metric columns of a sweep table: METRICS, then any per-segment attenuation."""
    return list(METRICS) + [c for c in table.columns if c.startswith("segment_")]


@dataclass
class SweepOutcome:
    """What a finished sweep wrote and how many runs failed."""

    folder: Path
    n_points: int
    n_runs: int
    n_failed: int
    resumed_points: int


def _tasks(plan: SweepPlan) -> list[list[int]]:
    per_task = max(1, RUNS_PER_TASK // len(plan.seeds))
    ids = list(range(len(plan.points)))
    return [ids[i: i + per_task] for i in range(0, len(ids), per_task)]


#: The subfolder of a sweep's folder that journals an unfinished sweep.
JOURNAL = ".journal"
_TASK_FILE = re.compile(r"^task-(\d{6})\.json$")


class _Journal:
    """Finished tasks of an unfinished sweep, one JSON file each, in ``<out>/.journal``.

    Each task file carries the sweep's fingerprint, its task id, its row count and its
    table, column by column with each column's dtype (floats as Python writes them:
    shortest round-trip text, so a resumed table equals an uninterrupted one bit for
    bit; no Parquet, which needs pyarrow). A file that is truncated, from another
    sweep, misnamed or unknown is refused, never merged. The journal folder is created
    whole (with its manifest) and removed with the old output folder when the results
    replace it.
    """

    def __init__(self, out: Path, fingerprint: str, tasks: list[list[int]], n_seeds: int):
        self.dir = out / JOURNAL
        self.fingerprint = fingerprint
        self.tasks = tasks
        self.n_seeds = n_seeds

    def _damaged(self, what: str, name: str = "manifest.json") -> ScenarioError:
        return ScenarioError(f"{what}; the journal is not smartbeam's to repair or discard: "
                             "remove it yourself or choose another --out",
                             source=str(self.dir / name))

    def existing(self) -> dict | None:
        """The manifest of the journal in the folder, None if there is none.

        Raises
        ------
        ScenarioError
            The journal folder exists but its manifest is missing or garbage.
        """
        if not self.dir.exists() and not self.dir.is_symlink():
            return None
        try:
            manifest = json.loads((self.dir / "manifest.json").read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise self._damaged("sweep journal without a manifest") from None
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise self._damaged(f"unreadable sweep manifest ({type(exc).__name__})") from None
        if not (isinstance(manifest, dict) and isinstance(manifest.get("fingerprint"), str)
                and isinstance(manifest.get("tasks"), int)):
            raise self._damaged("not a smartbeam sweep manifest")
        if manifest["fingerprint"] == self.fingerprint and manifest["tasks"] != len(self.tasks):
            raise self._damaged(f"the manifest says {manifest['tasks']} tasks, this sweep has "
                                f"{len(self.tasks)}")
        return manifest

    def start(self) -> None:
        from smartbeam_cli.atomic import write_folder_atomically

        write_folder_atomically(self.dir, {"manifest.json": json.dumps(
            {"fingerprint": self.fingerprint, "tasks": len(self.tasks)})})

    def done(self) -> dict[int, pd.DataFrame]:
        """Every journaled task, checked against this sweep.

        Raises
        ------
        ScenarioError
            Naming the first file that is not a whole task file of this sweep.
        """
        from smartbeam_cli.atomic import MANIFEST, STAGING_PREFIX

        frames = {}
        for f in sorted(self.dir.iterdir()):
            if f.name in ("manifest.json", MANIFEST) or f.name.startswith(STAGING_PREFIX):
                continue  # a killed writer's temp file: removed by the next write
            match = _TASK_FILE.match(f.name)
            if not match or int(match[1]) >= len(self.tasks):
                raise self._damaged("not a task file of this sweep", f.name)
            task = int(match[1])
            try:
                doc = json.loads(f.read_text(encoding="utf-8"))
                frame = pd.DataFrame({name: pd.Series(values, dtype=dtype) for name, dtype,
                                      values in zip(doc["columns"], doc["dtypes"],
                                                    doc["data"], strict=True)})
                rows = doc["rows"]
            except (OSError, UnicodeDecodeError, ValueError, TypeError, KeyError) as exc:
                raise self._damaged(f"unreadable task file ({type(exc).__name__})",
                                    f.name) from None
            expected = len(self.tasks[task]) * self.n_seeds
            if doc.get("fingerprint") != self.fingerprint or doc.get("task") != task:
                raise self._damaged("task file of another sweep or task", f.name)
            if len(frame) != expected or rows != expected:
                raise self._damaged(f"task file has {len(frame)} rows, not {expected}", f.name)
            frames[task] = frame
        return frames

    def save(self, task: int, frame: pd.DataFrame) -> None:
        from smartbeam_cli.atomic import write_owned_files

        doc = {"fingerprint": self.fingerprint, "task": task, "rows": len(frame),
               "columns": [str(c) for c in frame.columns],
               "dtypes": [str(t) for t in frame.dtypes],
               "data": [frame[c].tolist() for c in frame.columns]}
        # Recorded in the journal's manifest: what lets the results replace the journal.
        write_owned_files(self.dir, {f"task-{task:06d}.json": json.dumps(doc)})


def run_sweep(plan: SweepPlan, out: Path, jobs: int = 1, resume: bool = False,
              scheduler: str | None = None,
              progress: Callable[[int], None] | None = None) -> SweepOutcome:
    """Run the plan's tasks and write ``sweep.csv``, ``summary.csv`` (and ``sweep.parquet``).

    Parameters
    ----------
    plan : SweepPlan
        From :func:`plan_sweep`.
    out : Path
        Output folder; it also holds the journal of an unfinished sweep.
    jobs : int
        Worker processes (1: run in this process).
    resume : bool
        Continue the unfinished sweep journaled in ``out``. Without it, an
        unfinished sweep there is an error (so it is never discarded by accident).
    scheduler : str, optional
        Address of a Dask distributed scheduler to run the tasks on.
    progress : callable, optional
        Called with the number of runs each finished task completed.

    Raises
    ------
    ScenarioError
        ``out`` holds an unfinished sweep and ``resume`` is off, or holds a
        different sweep than the plan and ``resume`` is on.
    """
    from smartbeam_cli.atomic import check_replaceable

    out = Path(out)
    tasks = _tasks(plan)
    journal = _Journal(out, plan.fingerprint(), tasks, len(plan.seeds))
    # The journal's own checks first: they say what is wrong with a damaged one.
    previous = journal.existing()
    if previous is not None and (not resume or previous["fingerprint"] == journal.fingerprint):
        journal.done()  # a damaged journal is named as such, before the folder's check
    check_replaceable(out)
    # Before the journal is started: an unreachable scheduler writes nothing.
    client = _connect(scheduler) if scheduler is not None else None
    finished: dict[int, pd.DataFrame] = {}
    if previous is not None and not resume:
        raise ScenarioError(f"holds an unfinished sweep ({len(journal.done())} of "
                            f"{previous.get('tasks', '?')} tasks done); pass --resume to "
                            "continue it, or choose another --out", source=str(out))
    if resume and previous is not None:
        if previous.get("fingerprint") != journal.fingerprint:
            raise ScenarioError("holds an unfinished sweep of another scenario, grid, seeds or "
                                "drive-file content; --resume needs the same command and "
                                "files", source=str(out))
        finished = journal.done()
    else:
        journal.start()
    resumed_points = sum(len(tasks[t]) for t in finished)
    if progress:
        progress(resumed_points * len(plan.seeds))
    todo = [t for t in range(len(tasks)) if t not in finished]

    def args(t):
        ids = tasks[t]
        return (plan.source, plan.raw, plan.text, [plan.point_overrides(plan.points[i])
                                                   for i in ids], ids, plan.seeds)

    def finish(t, frame):
        journal.save(t, frame)
        finished[t] = frame
        if progress:
            progress(len(frame))

    if client is not None:
        _run_on_dask(client, todo, args, finish)
    elif jobs <= 1 or len(todo) <= 1:
        for t in todo:
            finish(t, simulate_points(*args(t)))
    else:
        # spawn, not fork: numba's OpenMP thread pool does not survive a fork.
        from smartbeam_cli._spawn import sigint_blocked

        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context(
            "spawn"), initializer=_worker_init)
        running = {}
        try:
            # Workers are started by the submits, with SIGINT blocked from their first
            # instant; a Ctrl-C meanwhile is this process's once they are.
            with sigint_blocked():
                for t in todo:
                    running[pool.submit(simulate_points, *args(t))] = t
            while running:
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    finish(running.pop(f), f.result())
        except BaseException:
            # Ctrl-C or a failure: the workers (which ignore SIGINT) are stopped at once,
            # not waited for; what they finished is in the journal.
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()

    table = pd.concat([finished[t] for t in sorted(finished)], ignore_index=True)
    table = _with_axes(plan, table).sort_values(["point", "realisation"], kind="stable")
    # Replaces the whole folder, the journal with it.
    _write_results(plan, out, table.reset_index(drop=True))
    return SweepOutcome(out, len(plan.points), len(table), int((table.status != "ok").sum()),
                        resumed_points)


def _worker_init() -> None:
    """One compute thread per worker process: --jobs already spreads the work over cores.

    A worker ignores SIGINT: Ctrl-C reaches the whole process group, and the parent
    alone says what was kept and stops the workers (a worker's KeyboardInterrupt printed
    its traceback and left the parent waiting on a pipe).
    """
    import signal

    import numba

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    numba.set_num_threads(1)


def effective_jobs(jobs: int, cores: int | None = None) -> tuple[int, str | None]:
    """The worker processes to use for ``--jobs jobs``, and a note where that is fewer.

    One process already runs the compiled loop on every core (numba's threads). On two
    cores, two worker processes were measured slower than one process (a 30,000-run
    sweep: 10.2-10.5 s against 8.7 s), so there ``--jobs`` above 1 runs in one process.
    """
    import os

    cores = (os.cpu_count() or 1) if cores is None else cores
    if jobs > 1 and cores <= 2:
        return 1, (f"--jobs {jobs} on {cores} cores: one process already runs on every "
                   "core, and was measured faster than several here; running in one")
    return jobs, None


def _connect(address: str):
    """A Dask client of the scheduler at ``address``; a one-line error if unreachable."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise ScenarioError("needs Dask: pip install 'smartbeam[dask]'",
                            source="--scheduler") from None
    try:
        return Client(address, timeout=SCHEDULER_TIMEOUT)
    except (OSError, TimeoutError, ValueError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ScenarioError(f"cannot reach the Dask scheduler {address!r} within "
                            f"{SCHEDULER_TIMEOUT} s ({reason})", source="--scheduler") from None


def _run_on_dask(client, todo, args, finish) -> None:
    from dask.distributed import as_completed

    with client:
        futures = {client.submit(simulate_points, *args(t), pure=False): t for t in todo}
        for f in as_completed(futures):
            finish(futures[f], f.result())


def _cell(value):
    """An axis value as a table cell: numbers and text as they are, lists as JSON."""
    return value if isinstance(value, int | float | str) else json.dumps(value)


def _with_axes(plan: SweepPlan, table: pd.DataFrame) -> pd.DataFrame:
    front = table[["point", "realisation", "seed"]].reset_index(drop=True)
    rest = table.drop(columns=["point", "realisation", "seed"]).reset_index(drop=True)
    point = front["point"].to_numpy()
    axes = pd.DataFrame({a.key: pd.Series([_cell(p[a.key]) for p in plan.points])
                         .to_numpy()[point] for a in plan.axes})
    return pd.concat([front, axes, rest], axis=1)


def summarise(plan: SweepPlan, table: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """Per point: the axis values, runs finished and failed, each metric's mean and CI.

    The interval is :func:`smartbeam_cli.stats.mean_ci`'s (Student t over the finite
    values), computed for all points at once.
    """
    from smartbeam_cli.stats import t_half_width

    names = _metric_columns(table)
    values = table[names].replace([np.inf, -np.inf], np.nan)
    grouped = values.groupby(table["point"], sort=True)
    mean, std, n = grouped.mean(), grouped.std(ddof=1), grouped.count()
    half = t_half_width(std.to_numpy(), n.to_numpy(), confidence)
    points = mean.index.to_numpy()
    out = pd.DataFrame({"point": points})
    for a in plan.axes:
        out[a.key] = [_cell(plan.points[p][a.key]) for p in points]
    runs = table.groupby("point", sort=True).size()
    out["runs"] = runs.to_numpy()
    out["failed"] = (table.status != "ok").groupby(table["point"], sort=True).sum().to_numpy()
    for c, name in enumerate(names):
        m = mean[name].to_numpy()
        out[f"{name}_mean"] = m
        out[f"{name}_ci_low"] = m - half[:, c]
        out[f"{name}_ci_high"] = m + half[:, c]
    return out


def _write_results(plan: SweepPlan, out: Path, table: pd.DataFrame) -> None:
    from smartbeam_cli.atomic import write_folder_atomically
    from smartbeam_cli.output import parquet_bytes, to_json

    description = {
        "scenario": plan.source,
        "overrides": plan.overrides,
        "grid": {a.key: list(a.values) for a in plan.axes},
        "seeds": plan.seeds,
        "points": len(plan.points),
        "runs": len(table),
        "failed_runs": int((table.status != "ok").sum()),
        "smartbeam_version": __version__,
        "fingerprint": plan.fingerprint(),
        "columns": {"point": "grid point index (row-major over the --grid axes)",
                    "realisation": "index of the seed among the sweep's seeds",
                    "seed": "noise seed: rerun with smartbeam run --seed SEED --set KEY=VALUE",
                    "status": "ok or failed", "message": "why a run failed"},
    }
    files = {
        "sweep.csv": table.to_csv(index=False, float_format="%.10g"),
        "summary.csv": summarise(plan, table).to_csv(index=False, float_format="%.10g"),
        "sweep.json": to_json(description),
    }
    parquet = parquet_bytes(table)
    if parquet is not None:
        files["sweep.parquet"] = parquet
    write_folder_atomically(out, files)
