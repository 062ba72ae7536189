"""The ``smartbeam`` command: a thin Typer layer over the library.

It parses arguments, calls library functions, prints with Rich, and maps the
:class:`~smartbeam_cli.errors.SmartbeamError` family to exit code 2 with a
one-line message.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
from pathlib import Path
from typing import Annotated, Literal

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table
from typer.core import TyperGroup

from smartbeam_cli import __version__
from smartbeam_cli.errors import SmartbeamError

# Typer 0.2x ships its own copy of click: its exceptions are found through a public one.
_CLICK = sys.modules[typer.BadParameter.__module__]


#: Set by a command that said itself what its interruption kept (compare, sweep, tune).
_INTERRUPT_SAID = False


def _said_interrupted() -> None:
    global _INTERRUPT_SAID
    _INTERRUPT_SAID = True


def _tidy_help(group) -> None:
    """No ``<bool>`` beside a flag in the help (Typer's default): a flag takes no value."""
    for command in group.commands.values():
        for param in command.params:
            if getattr(param, "is_flag", False):
                param.metavar = ""


class _OneLineErrors(TyperGroup):
    """Usage errors (a bad option value, a missing argument) as one line, like every other.

    Click and Typer print them in a box of five or six lines; smartbeam's promise is one
    line naming the option and the reason, exit code 2.
    """

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True,
             **extra):
        _tidy_help(self)
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except _CLICK.NoArgsIsHelpError as exc:
            print(exc.ctx.get_help())
            code = 2
        except _CLICK.ClickException as exc:
            text = " ".join(exc.format_message().split())
            err_console.print(f"error: {text}", markup=False, highlight=False, soft_wrap=True)
            code = 2
        except typer.Abort:
            code = 130
        except MemoryError:
            err_console.print("error: not enough memory for this run (README, Limits: fewer "
                              "samples, seeds or grid points)", markup=False, highlight=False,
                              soft_wrap=True)
            code = 2
        if code == 130 and not _INTERRUPT_SAID:
            # Typer turns Ctrl-C into a silent exit 130 (typer.core): say it in one line,
            # unless the command said what its interruption kept.
            with contextlib.suppress(OSError):
                sys.stderr.write("interrupted (no result was left half-written)\n")
                sys.stderr.flush()
        if not standalone_mode:
            return code
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(
    cls=_OneLineErrors,
    add_completion=True,
    no_args_is_help=True,
    help="Simulate active vibration control of a piezo-actuated smart structure.",
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)

ScenarioArg = Annotated[Path, typer.Argument(help="Scenario YAML file.", show_default=False,
                                             metavar="SCENARIO")]
OutOpt = Annotated[Path, typer.Option("--out", help="Results folder.", metavar="DIR")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a scenario field: KEY.PATH=VALUE (repeatable).",
                 show_default=False, metavar="KEY.PATH=VALUE"),
]
#: Seeds are integers in [0, 2**64), wherever they come from (numpy's SeedSequence words).
SEED_MAX = 2**64 - 1
#: Largest counts accepted before any work (documented in README).
MAX_SEEDS = 10**6
SeedOpt = Annotated[int | None, typer.Option("--seed", min=0, max=SEED_MAX,
                                             help="Noise seed (default: the scenario's).",
                                             show_default=False, metavar="N")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON on stdout for scripts.")]


def _print_error(exc: SmartbeamError) -> None:
    # escape: user text such as "smartbeam[dask]" or a key "[x]" is not Rich markup.
    first, *rest = exc.lines()
    err_console.print(f"[bold red]error:[/] {escape(first)}", highlight=False, soft_wrap=True)
    for line in rest:  # a file with several errors: one line each, after their count
        err_console.print(escape(line), highlight=False, soft_wrap=True)


#: Exit codes: a run that failed (a simulation fault; a partial compare or sweep), and bad
#: input or usage. 0 is success, 130 an interrupt.
EXIT_FAILED_RUN, EXIT_BAD_INPUT = 1, 2


def _fail(exc: SmartbeamError) -> typer.Exit:
    from smartbeam_cli.errors import SimulationError

    _print_error(exc)
    return typer.Exit(code=EXIT_FAILED_RUN if isinstance(exc, SimulationError)
                      else EXIT_BAD_INPUT)


def _load(path: Path, overrides: list[str] | None):
    from smartbeam_cli.experiment import build
    from smartbeam_cli.scenario import load_scenario

    scenario = load_scenario(path, overrides)
    return build(scenario, source=str(path))


#: Largest metrics.json read by ``run --from``, bytes.
MAX_PROVENANCE_BYTES = 16 * 2**20


def _load_rerun(path: Path, overrides: list[str] | None, force: bool = False):
    """The experiment, seed and engine recorded in a metrics.json's provenance block.

    The recorded scenario must match its recorded SHA-256 (an edited file is refused
    unless ``force``); the seed must be an integer in [0, 2**64).
    """
    from smartbeam_cli.errors import ScenarioError
    from smartbeam_cli.experiment import (
        ENGINES,
        build,
        drive_file_digests,
        run_sha256,
        scenario_sha256,
    )
    from smartbeam_cli.scenario import check_depth, read_limited, scenario_from_dict

    source = str(path)
    data = read_limited(path, MAX_PROVENANCE_BYTES)
    def no_duplicates(pairs):
        keys = [k for k, _ in pairs]
        dup = next((k for k in keys if keys.count(k) > 1), None)
        if dup is not None:
            raise ScenarioError(f"key {dup!r} is given twice in one object", source=source)
        return dict(pairs)

    try:
        doc = json.loads(data.decode("utf-8"), object_pairs_hook=no_duplicates)
        check_depth(doc, source)
        recorded = doc["provenance"]
        raw, seed = recorded["scenario"], recorded["seed"]
    except ScenarioError:
        raise
    except (UnicodeDecodeError, ValueError, KeyError, TypeError, RecursionError):
        raise ScenarioError("not a smartbeam metrics.json with a provenance block",
                            source=source) from None
    if not isinstance(raw, dict):
        raise ScenarioError("provenance.scenario is not a mapping", source=source)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**64:
        raise ScenarioError(f"provenance.seed must be an integer in [0, 2**64), got {seed!r}",
                            source=source)
    engine = recorded.get("engine", "auto")
    if engine not in ENGINES:
        raise ScenarioError(f"provenance.engine must be one of {ENGINES}, got {engine!r}",
                            source=source)
    as_recorded = scenario_from_dict(raw, source=source)
    if scenario_sha256(as_recorded) != recorded.get("scenario_sha256") and not force:
        raise ScenarioError("provenance.scenario does not match its scenario_sha256 (the file "
                            "was edited); pass --force to rerun it anyway", source=source)
    files = recorded.get("drive_files") or {}
    if not isinstance(files, dict) or not all(isinstance(k, str) and (v is None or isinstance(
            v, str)) for k, v in files.items()):
        raise ScenarioError("provenance.drive_files must map each drive file to its SHA-256",
                            source=source)
    if "run_sha256" not in recorded and not force:
        # Removing the field must not be a way past the check of the seed and the engine.
        raise ScenarioError("provenance has no run_sha256 to check its seed, engine and drive "
                            "files against (it was removed); pass --force to rerun it anyway",
                            source=source)
    expected = run_sha256(recorded.get("scenario_sha256", ""), seed, engine, files)
    if "run_sha256" in recorded and recorded["run_sha256"] != expected and not force:
        raise ScenarioError("provenance.seed, engine or drive_files do not match its run_sha256 "
                            "(the file was edited); pass --force to rerun it anyway",
                            source=source)
    now = drive_file_digests(as_recorded)
    for path, digest in now.items():
        if files.get(path) != digest and not force:
            raise ScenarioError(f"the drive file {path} differs from the one the run read (its "
                                "SHA-256 changed); pass --force to rerun with the file as it "
                                "is now", source=source)
    scenario = scenario_from_dict(raw, source=source, overrides=overrides)
    return build(scenario, source=source), seed, engine


def _run_one(path: Path, overrides, seed, out: Path, rerun: Path | None = None,
             engine: str | None = None, force: bool = False, plot: bool = False):
    """Run one scenario and write its folder; return its metrics document."""
    from smartbeam_cli.atomic import write_folder_atomically
    from smartbeam_cli.errors import check_memory
    from smartbeam_cli.experiment import metrics_document, resolve_engine, run, run_memory
    from smartbeam_cli.output import columns_csv, metrics_csv, to_json

    if rerun is not None:
        experiment, recorded_seed, recorded_engine = _load_rerun(rerun, overrides, force)
        seed = recorded_seed if seed is None else seed
        engine = recorded_engine if engine is None else engine
    else:
        experiment = _load(path, overrides)
    seed = experiment.scenario.seed if seed is None else seed
    check_memory(run_memory(experiment), f"a run of {len(experiment.disturbance):,} samples",
                 source=str(rerun or path))
    engine = resolve_engine(experiment, engine or "auto")
    result, metrics = run(experiment, seed, source=str(rerun or path), engine=engine)
    doc = metrics_document(experiment, metrics, seed, engine)
    files = {
        "metrics.json": to_json(doc),
        "metrics.csv": metrics_csv(metrics),
        "timeseries.csv": columns_csv(result.columns()),
    }
    if plot:
        from smartbeam_cli.api import run_title
        from smartbeam_cli.figures import run_files

        files.update(run_files(result, run_title(experiment.scenario.name, seed, metrics)))
    write_folder_atomically(out / experiment.scenario.name, files)
    return experiment, doc


def _warn_soft_checks(experiment, source=None, metrics=None) -> None:
    """One warning line per failed soft check (the design still runs), to stderr."""
    from smartbeam_cli.experiment import warnings

    where = escape(str(source or experiment.scenario.name))
    for text in warnings(experiment, metrics):
        err_console.print(f"[yellow]warning:[/] {where}: {escape(text)}", highlight=False,
                          soft_wrap=True)


def _fmt(v, digits: int = 6) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}g}"


@app.command()
def run(scenario: Annotated[Path | None, typer.Argument(help="Scenario YAML file.",
                                                       show_default=False)] = None,
        out: OutOpt = Path("results"), seed: SeedOpt = None,
        set_: SetOpt = None, json_: JsonOpt = False,
        from_: Annotated[Path | None, typer.Option(
            "--from", help="Rerun exactly the run recorded in a metrics.json.",
            show_default=False)] = None,
        engine: Annotated[Literal["auto", "compiled", "reference", "c"] | None, typer.Option(
            "--engine", help="auto (plain loop up to 5000 samples, compiled beyond), "
            "compiled (numba), reference (plain Python loop) or c (the plain loop with the "
            "controller of 'smartbeam export', compiled by cc or $CC); default auto, or with "
            "--from the recorded one.", show_default=False)] = None,
        force: Annotated[bool, typer.Option(
            "--force", help="With --from: rerun even if the recorded scenario does not match "
            "its recorded SHA-256.")] = False,
        plot: Annotated[bool, typer.Option(
            "--plot", help="Also write figure.png and figure.svg (y and u over time).")]
        = False) -> None:
    """Run one scenario; write metrics.json, metrics.csv, timeseries.csv to OUT/<name>/.

    Examples: smartbeam run scenarios/fused_hosm.yaml --set observer.lam=10 --plot;
    smartbeam run --from results/fused_hosm/metrics.json
    """
    if (scenario is None) == (from_ is None):
        raise _fail(SmartbeamError("give either a SCENARIO file or --from metrics.json",
                                   source="run"))
    try:
        experiment, doc = _run_one(scenario, set_, seed, out, rerun=from_, engine=engine,
                                   force=force, plot=plot)
    except SmartbeamError as exc:
        raise _fail(exc) from None
    if json_:
        from smartbeam_cli.experiment import warnings

        print(json.dumps({"scenario": doc["scenario"], "seed": doc["seed"],
                          "overrides": list(set_ or []),
                          "engine": doc["provenance"]["engine"],
                          "warnings": warnings(experiment, doc["metrics"]),
                          "metrics": doc["metrics"]}, indent=2))
        return
    _warn_soft_checks(experiment, scenario or from_, doc["metrics"])
    # The paper's name beside the scenario's kind (the docs say "conventional").
    shown = {"luenberger": "conventional (luenberger)"}.get(doc["observer"], doc["observer"])
    table = Table(title=f"{doc['scenario']}: {shown} observer on "
                        f"{doc['observer_input']}, controller {doc['controller']}, "
                        f"seed {doc['seed']}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("unit")
    for name, value in doc["metrics"].items():
        table.add_row(name, _fmt(value), doc["definitions"][name]["unit"])
    console.print(table)
    if doc["controller"] != "none":
        import numpy as np

        from smartbeam_cli.baseline import verdict

        att = doc["metrics"]["attenuation_db"]
        largest = float(np.max(np.abs(np.linalg.eigvals(experiment.loop.plant.Phi))))
        console.print(verdict(float("nan") if att is None else att, largest), highlight=False,
                      markup=False)
    console.print(f"wrote {out / doc['scenario']}/", highlight=False, markup=False)


#: The files compare writes into its folder, and the manifest of what it wrote there: a file
#: of one of these names that compare did not write (or that was changed) is never replaced.
COMPARE_FILES = ("metrics_long.csv", "table3.csv", "table3.json", "table4.csv", "table4.json",
                 "table5.csv", "table5.json", "table_kalman.csv", "table_kalman.json",
                 "attenuation.csv", "attenuation.json")
COMPARE_MANIFEST = ".smartbeam-compare.json"


def _check_compare_output(scenarios: list[Path], out: Path) -> None:
    """Before any work: two scenarios of one name, or a name that is one of the tables."""
    from smartbeam_cli.scenario import load_scenario

    seen: dict[str, Path] = {}
    cells: dict[tuple, Path] = {}
    for path in scenarios:
        try:
            sc = load_scenario(path)
        except SmartbeamError:
            continue  # reported when the scenario is run
        name = sc.name
        if name in seen:
            raise SmartbeamError(f"{seen[name]} and {path} are both named {name!r}: the second "
                                 f"would replace the first's folder in {out}/", source="compare")
        if name in COMPARE_FILES or name == COMPARE_MANIFEST:
            raise SmartbeamError(f"is named {name!r}, one of the table files compare writes "
                                 f"in {out}/; rename it", source=str(path))
        seen[name] = path
        vector = getattr(sc.observer, "measurement", "fused") == "vector"
        cell = (sc.observer.kind, "vector" if vector else
                ("fused" if sc.fusion.enabled else sc.fusion.sensor), sc.controller.kind)
        if cell in cells:
            raise SmartbeamError(f"{cells[cell]} and {path} both fill the table cells of "
                                 f"observer {cell[0]!r}, input {cell[1]!r}, controller "
                                 f"{cell[2]!r}; compare them in two runs", source="compare")
        cells[cell] = path


@app.command()
def compare(scenarios: Annotated[list[Path], typer.Argument(help="Scenario YAML files.")],
            out: OutOpt = Path("results"), seed: SeedOpt = None,
            json_: JsonOpt = False) -> None:
    """Run several scenarios and lay out the paper's Tables 3-5 side by side.

    --json prints {"scenarios", "failed", "tables": {name: rows}, "files", "folder"}.
    A table with no row (no Kalman filter among the scenarios) is not written.

    Example: smartbeam compare scenarios/paper/*.yaml
    """
    from smartbeam_cli.atomic import check_owned, write_owned_files
    from smartbeam_cli.output import (
        OPEN_LOOP_ROW,
        long_frame,
        paper_tables,
        records,
        table_json,
        to_json,
    )

    try:
        _check_compare_output(scenarios, out)
        check_owned(out, COMPARE_FILES, COMPARE_MANIFEST)
    except SmartbeamError as exc:
        raise _fail(exc) from None
    from smartbeam_cli.errors import SimulationError

    docs, failed, bad_input = [], [], False
    for path in scenarios:
        try:
            docs.append(_run_one(path, None, seed, out)[1])
        except SmartbeamError as exc:
            # One failed scenario does not cost the others their results.
            failed.append(path)
            bad_input = bad_input or not isinstance(exc, SimulationError)
            _print_error(exc)
        except KeyboardInterrupt:
            # Each result folder is renamed into place whole, so the finished ones are
            # complete and the interrupted one left nothing; tables need every scenario.
            _said_interrupted()
            err_console.print(f"interrupted: {len(docs)} of {len(scenarios)} scenarios "
                              f"finished (their folders in {out}/ are complete); no tables "
                              "written", highlight=False, markup=False)
            raise typer.Exit(code=130) from None
    try:
        tables = paper_tables(docs)
    except SmartbeamError as exc:
        raise _fail(exc) from None
    files = {"metrics_long.csv": long_frame(docs).to_csv(index=False)}
    for name, df in tables.items():
        if df.empty:  # a header alone says nothing: no file (an earlier one is removed)
            continue
        if name == "attenuation":  # one row per run, not a paper-style table
            files[f"{name}.csv"] = df.to_csv(index=False)
            files[f"{name}.json"] = to_json(records(df))
        else:
            files[f"{name}.csv"] = df.to_csv()
            files[f"{name}.json"] = table_json(df)
    if not failed:
        # Tables of a partial set of scenarios would replace complete ones: written only
        # when every scenario ran.
        try:
            write_owned_files(out, files, COMPARE_MANIFEST, remove=COMPARE_FILES)
        except SmartbeamError as exc:
            raise _fail(exc) from None
    if json_:
        print(json.dumps({
            "scenarios": [d["scenario"] for d in docs], "failed": [str(p) for p in failed],
            "tables": {name: json.loads(table_json(df) if name != "attenuation" else
                                        to_json(records(df)))
                       for name, df in tables.items() if not df.empty},
            "files": sorted(files) if not failed else [], "folder": str(out)}, indent=2))
        if failed:
            raise typer.Exit(code=EXIT_BAD_INPUT if bad_input else EXIT_FAILED_RUN)
        return
    titles = {"table3": "Table 3: observer output-estimation indices",
              "table4": "Table 4: closed loop with the HOSM observer",
              "table5": "Table 5: closed loop with the conventional observer",
              "table_kalman": "Closed loop with the Kalman filter (not in the paper)",
              "attenuation": "Attenuation against the open loop, dB (positive: control helps)"}
    for name, df in tables.items():
        if df.empty:
            continue
        if name == "attenuation":
            table = Table(title=titles[name])
            heads = {"attenuation_db": "output ISE", "peak_attenuation_db": "peak"}
            # The names never wrap or truncate ("luenberg..." at 80 columns): the numbers'
            # headers wrap instead.
            widths = {label: max([len(label), *(len(str(v)) for v in df.iloc[:, i])])
                      for i, label in enumerate(("observer", "observer input", "controller"))}
            for col in ("observer", "observer input", "controller", *(heads.get(c) or c.replace(
                    "_attenuation_db", "").replace("segment_", "seg. ").replace("_", " ")
                    for c in df.columns[4:])):
                if col in widths:
                    table.add_column(col, no_wrap=True, min_width=widths[col])
                else:
                    table.add_column(col, justify="right")
            for row in df.itertuples(index=False):
                table.add_row(escape(row[0]), escape(row[1]), escape(row[2]),
                              *[_fmt(v, 3) for v in row[4:]])
            console.print(table)
            continue
        table = Table(title=titles[name])
        table.add_column("observer input")
        for col in df.columns:
            table.add_column(col.replace("_", " "), justify="right")
        for label, row in df.iterrows():
            shown = "open loop (not in the paper)" if label == OPEN_LOOP_ROW else str(label)
            table.add_row(escape(shown), *[_fmt(v) for v in row])
        console.print(table)
    if failed:
        err_console.print(f"{len(failed)} of {len(scenarios)} scenarios failed: "
                          f"{', '.join(map(str, failed))}; tables not written (a partial set "
                          "never replaces complete tables)", highlight=False, markup=False,
                          soft_wrap=True)
        # Only runs that failed (the inputs were fine): 1; any bad scenario: 2.
        raise typer.Exit(code=EXIT_BAD_INPUT if bad_input else EXIT_FAILED_RUN)
    if not any(d["controller"] != "none" for d in docs):
        console.print("no closed-loop scenario among them: Tables 3-5 and the attenuation "
                      "table are empty (the open-loop runs are in metrics_long.csv)",
                      highlight=False, markup=False)
    console.print(f"wrote {', '.join(sorted(files))} to {out}/", highlight=False, markup=False)


@app.command()
def sweep(
    scenario: ScenarioArg,
    grid: Annotated[list[str], typer.Option(
        "--grid", help="KEY=V1,V2,... or KEY=START:STOP:NUM\\[:log] (repeatable; the cartesian "
        "product is swept).", show_default=False)],
    seeds: Annotated[int, typer.Option("--seeds", min=1, max=MAX_SEEDS,
                                       help="Noise realisations per point (seeds derived from "
                                       "the scenario's seed).")] = 1,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Results folder (default: results/sweep-<scenario name>).",
        show_default=False)] = None,
    set_: SetOpt = None,
    seed: Annotated[int | None, typer.Option("--seed", min=0, max=SEED_MAX,
                                             help="Base seed the realisations' seeds are "
                                             "derived from (default: the scenario's).",
                                             show_default=False)] = None,
    jobs: Annotated[int, typer.Option("--jobs", min=1, max=256, help="Worker processes.")] = 1,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the unfinished sweep in "
                                         "OUT without recomputing finished points.")] = False,
    scheduler: Annotated[str | None, typer.Option(
        "--scheduler", help="Dask scheduler address, e.g. tcp://host:8786 (needs the dask extra: "
        "pip install 'smartbeam\\[dask]').",
        show_default=False)] = None,
    json_: JsonOpt = False,
) -> None:
    """Sweep scenario fields over a grid x noise seeds: sweep.csv, summary.csv (.parquet: pyarrow).

    --json prints {"points", "seeds", "runs", "failed", "resumed_points", "folder",
    "files", "summary": one row per point}.

    Example: smartbeam sweep scenarios/fused_hosm.yaml --grid observer.lam=8,14,20
    --grid sensors.0.variance=1e-6:1e-2:5:log --seeds 100
    """
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TaskProgressColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from smartbeam_cli.sweep import effective_jobs, plan_sweep, prepare, run_sweep

    try:
        plan = plan_sweep(scenario, grid, set_, seeds, seed)
    except SmartbeamError as exc:
        raise _fail(exc) from None
    workers, note = effective_jobs(jobs) if scheduler is None else (jobs, None)
    if note:
        err_console.print(f"note: {note}", highlight=False, markup=False, soft_wrap=True)
    # Before the bar and before any worker starts: the workers then load the
    # compiled loop from the cache instead of each compiling it.
    with err_console.status("loading the compiled loop (the first run after installing "
                            "compiles it, 15-25 s on 2 cores)"):
        prepare(plan)
    if out is None:
        out = Path("results") / f"sweep-{plan.raw.get('name', scenario.stem)}"
    columns = (TextColumn("sweep"), BarColumn(), MofNCompleteColumn(), TaskProgressColumn(),
               TextColumn("{task.fields[rate]} runs/s"), TimeElapsedColumn(),
               TextColumn("eta"), TimeRemainingColumn())
    failure: SmartbeamError | None = None
    interrupted = False
    # No bar where stderr is not a terminal: a log or a pipe gets the messages alone.
    with Progress(*columns, console=err_console, transient=True,
                  disable=not err_console.is_terminal) as bar:
        task = bar.add_task("runs", total=plan.n_runs, rate="-")
        started = bar.get_time()
        first = [None]

        def advance(n):
            if first[0] is None:  # runs restored from a journal are not part of the rate
                first[0] = n
                bar.update(task, advance=n)
                return
            bar.update(task, advance=n)
            done = bar.tasks[0].completed - first[0]
            elapsed = max(bar.get_time() - started, 1e-9)
            bar.update(task, rate=f"{done / elapsed:,.0f}")

        try:
            outcome = run_sweep(plan, out, jobs=workers, resume=resume, scheduler=scheduler,
                                progress=advance)
        except SmartbeamError as exc:
            failure = exc
        except KeyboardInterrupt:
            interrupted = True
    # Reported once the bar is gone, so the message is the only line.
    if failure is not None:
        raise _fail(failure)
    if interrupted:
        _said_interrupted()
        err_console.print(f"interrupted: finished points are kept in {out}/.journal; "
                          "rerun the same command with --resume", highlight=False, markup=False)
        raise typer.Exit(code=130)
    written = [n for n in ("sweep.csv", "sweep.parquet", "summary.csv", "sweep.json")
               if (out / n).exists()]
    if json_:
        import pandas as pd

        from smartbeam_cli.output import records

        print(json.dumps({
            "points": outcome.n_points, "seeds": len(plan.seeds), "runs": outcome.n_runs,
            "failed": outcome.n_failed, "resumed_points": outcome.resumed_points,
            "folder": str(out), "files": written,
            "summary": records(pd.read_csv(out / "summary.csv"))}, indent=2))
        if outcome.n_failed:
            raise typer.Exit(code=EXIT_FAILED_RUN)
        return
    resumed = outcome.resumed_points
    console.print(f"{_count(outcome.n_points, 'point')} x {_count(len(plan.seeds), 'seed')} = "
                  f"{_count(outcome.n_runs, 'run')}"
                  + (f" ({_count(resumed, 'point')} resumed)" if resumed else "")
                  + f"; wrote {', '.join(written)} to {out}/", highlight=False, markup=False)
    if "sweep.parquet" not in written:
        _say_no_parquet("sweep.parquet")
    if outcome.n_failed:
        err_console.print(f"{outcome.n_failed} of {outcome.n_runs} runs failed (status and "
                          "message columns of sweep.csv)", highlight=False, markup=False)
        raise typer.Exit(code=EXIT_FAILED_RUN)


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option("--out", help="Results folder (replaced as a whole).")]
    = Path("results/paper"),
    seeds: Annotated[int, typer.Option("--seeds", min=2, max=MAX_SEEDS,
                                       help="Noise realisations per case for the tables and "
                                       "claims.")] = 1000,
    noise_seeds: Annotated[int, typer.Option("--noise-seeds", min=2, max=100_000,
                                             help="Realisations per point of the noise-level "
                                             "study.")] = 200,
    jobs: Annotated[int | None, typer.Option("--jobs", min=1, max=256, help="Threads (default: "
                                             "all cores).", show_default=False)] = None,
    scenarios: Annotated[Path, typer.Option("--scenarios", help="Folder with the six cases "
                                            "of Tables 3-5.")] = Path("scenarios/paper"),
    open_loop: Annotated[Path, typer.Option("--open-loop", help="Open-loop scenario (Fig. "
                                            "2).")] = Path("scenarios/open_loop.yaml"),
    figures: Annotated[bool, typer.Option("--figures/--no-figures",
                                          help="Draw the figures (matplotlib).")] = True,
    amplitude_seeds: Annotated[int, typer.Option(
        "--amplitude-seeds", min=0, max=10_000, help="Realisations per point of the amplitude "
        "study (drive amplitude x noise scale); 0 leaves it out.")] = 20,
    frf: Annotated[bool, typer.Option("--frf/--no-frf", help="Measure the six cases' "
                                      "frequency responses.")] = True,
    baselines: Annotated[Path | None, typer.Option(
        "--baselines", help="Folder of the baseline scenarios (Kalman filter, LQR) for "
        "'Beyond the paper' (default: baselines/ beside --scenarios).",
        show_default=False)] = None,
    beyond: Annotated[bool, typer.Option("--beyond/--no-beyond", help="Run every observer x "
                                         "controller of 'Beyond the paper'.")] = True,
    hardware: Annotated[bool, typer.Option("--hardware/--no-hardware", help="Run the six cases "
                                           "under each hardware condition.")] = True,
    hardware_scenarios: Annotated[Path | None, typer.Option(
        "--hardware-scenarios", help="Folder of the hardware conditions (default: hardware/ "
        "beside --scenarios).", show_default=False)] = None,
    physical: Annotated[bool, typer.Option("--physical/--no-physical", help="Run the "
                                           "physical-beam scenarios.")] = True,
    physical_scenarios: Annotated[Path | None, typer.Option(
        "--physical-scenarios", help="Folder of the physical-beam scenarios (default: "
        "physical/ beside --scenarios).", show_default=False)] = None,
    hardware_seeds: Annotated[int, typer.Option(
        "--hardware-seeds", min=2, max=100_000, help="Realisations per case and hardware "
        "condition, and per physical-beam scenario.")] = 200,
    tune_trials: Annotated[int, typer.Option(
        "--tune-trials", min=0, max=10_000, help="'Tuned': trials of each loop's study "
        "(HOSM + DSMC, conventional + DSMC, LQG at both noise levels); 0 leaves it "
        "out.")] = 64,
    tune_seeds: Annotated[int, typer.Option(
        "--tune-seeds", min=2, max=10_000, help="'Tuned': search realisations per trial "
        "(the validation takes 4x as many, fresh).")] = 16,
    check: Annotated[bool, typer.Option(
        "--check", help="Regenerate into a temporary folder and compare with --out (default "
        "results/paper/, left untouched) by the change detector's rules: exit 0 if every "
        "number is within its tolerance, 1 otherwise. Give the options --out was made "
        "with (its REPORT.md names them).")] = False,
) -> None:
    """Reproduce the paper: Tables 3-5 with CIs over seeds, claims, noise study, REPORT.md.

    Examples: smartbeam reproduce; smartbeam reproduce --check results/paper
    """
    from smartbeam_cli.atomic import check_replaceable
    from smartbeam_cli.report import write_reproduction
    from smartbeam_cli.reproduce import evaluate_claims, run_study

    if jobs is not None:
        import numba

        numba.set_num_threads(min(jobs, numba.config.NUMBA_NUM_THREADS))
    command = (f"smartbeam reproduce --seeds {seeds} --noise-seeds {noise_seeds} "
               f"--amplitude-seeds {amplitude_seeds}" + ("" if frf else " --no-frf")
               + ("" if beyond else " --no-beyond")
               + (f" --hardware-seeds {hardware_seeds}" if hardware else " --no-hardware")
               + ("" if physical else " --no-physical")
               + (f" --tune-trials {tune_trials} --tune-seeds {tune_seeds}" if tune_trials
                  else " --tune-trials 0"))
    try:
        # Before minutes of work: is --out a folder reproduce may replace (or, with --check,
        # one made by this command), is there memory?
        if check:
            _check_made_by(out, command)
        else:
            check_replaceable(out)
        from smartbeam_cli.errors import check_memory

        # ~25 metrics of 8 bytes a run, held about four times (batch, per case, tables).
        runs = ((7 + 16 * beyond) * seeds + 6 * 25 * noise_seeds + 6 * 25 * 9 * amplitude_seeds
                + 6 * 8 * hardware_seeds * hardware + 10 * hardware_seeds * physical)
        check_memory(400 * 2**20 + runs * 25 * 8 * 4,
                     f"a reproduction of {runs:,} runs", source="reproduce")
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            SpinnerColumn,
            TextColumn,
            TimeElapsedColumn,
        )

        # On stderr, gone when done: the claims table is what stays on the screen.
        with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                      MofNCompleteColumn(), TimeElapsedColumn(), console=err_console,
                      transient=True) as bar:
            task = bar.add_task("loading the scenarios", total=None)

            def progress(label: str, done: int, total: int) -> None:
                bar.update(task, description=label, completed=done, total=total)

            study = run_study(scenarios, open_loop, seeds, noise_seeds,
                              amplitude_seeds=amplitude_seeds, with_frf=frf,
                              baselines=(baselines or scenarios.parent / "baselines")
                              if beyond else None,
                              hardware=(hardware_scenarios or scenarios.parent / "hardware")
                              if hardware else None,
                              hardware_seeds=min(hardware_seeds, seeds),
                              physical=(physical_scenarios or scenarios.parent / "physical")
                              if physical else None,
                              physical_seeds=min(hardware_seeds, seeds),
                              tune_trials=tune_trials, tune_seeds=tune_seeds,
                              progress=progress)
        if check:
            _report_check(study, out, command)
            return
        with console.status("writing tables, figures and REPORT.md"):
            names = write_reproduction(study, out, command, with_figures=figures)
    except SmartbeamError as exc:
        raise _fail(exc) from None
    table = Table(title=f"The paper's claims over {seeds} noise realisations")
    table.add_column("claim")
    table.add_column("verdict")
    table.add_column("holds in", justify="right")
    for c in evaluate_claims(study.metrics):
        table.add_row(c["statement"], c["verdict"], f"{100 * c['fraction']:.1f} %")
    console.print(table)
    console.print(f"wrote {len(names)} files to {out}/ (see {out}/REPORT.md)", highlight=False,
                  markup=False)


def _check_made_by(folder: Path, command: str) -> None:
    """Refuse a --check of a folder that is no reproduction, or one made by other options."""
    import re

    report_md = folder / "REPORT.md"
    try:
        text = report_md.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        raise SmartbeamError("holds no REPORT.md of a reproduction to check against",
                             source=str(folder)) from None
    made = re.search(r"Generated by `(smartbeam reproduce[^`]*)`", text)
    if made is None:
        raise SmartbeamError("names no `smartbeam reproduce` command that made it",
                             source=str(report_md))
    if made[1] != command:
        raise SmartbeamError(f"was made by `{made[1]}`; check it with the same options (this "
                             f"check would run `{command}`)", source=str(report_md))


def _report_check(study, folder: Path, command: str) -> None:
    """Write ``study`` into a temporary folder, compare it with ``folder``, print, exit."""
    import tempfile

    from smartbeam_cli.report import write_reproduction
    from smartbeam_cli.resultcheck import compare_folders

    with tempfile.TemporaryDirectory(prefix="smartbeam-check-") as tmp:
        with console.status("writing the tables to compare"):
            write_reproduction(study, Path(tmp) / "r", command, with_figures=False)
        compared, mismatches = compare_folders(Path(tmp) / "r", folder)
    if not mismatches:
        console.print(f"{folder}/: all {len(compared)} tables agree with this machine's "
                      "reproduction within the change detector's tolerances "
                      "(smartbeam_cli.resultcheck)", highlight=False, markup=False)
        return
    table = Table(title=f"{len(mismatches)} numbers of {folder}/ differ beyond their "
                        "tolerances")
    for col in ("file", "row", "column", "this machine", str(folder), "allowed"):
        table.add_column(col)
    for m in mismatches[:200]:
        table.add_row(*(escape(str(v)) for v in (m.file, m.row, m.column, m.got, m.want,
                                                  m.allowed)))
    console.print(table)
    if len(mismatches) > 200:
        console.print(f"... and {len(mismatches) - 200} more", highlight=False, markup=False)
    files = sorted({m.file for m in mismatches})
    noun = "number" if len(mismatches) == 1 else "numbers"
    err_console.print(f"{len(mismatches)} {noun} in {len(files)} of {len(compared)} tables "
                      f"beyond their tolerances ({', '.join(files)})", highlight=False,
                      markup=False)
    raise typer.Exit(code=EXIT_FAILED_RUN)


@app.command()
def tune(
    scenario: ScenarioArg,
    param: Annotated[list[str], typer.Option(
        "--param", help="A tuned field: KEY=LOW:HIGH[:log], KEY=int:LOW:HIGH[:log] or "
        "KEY=V1,V2,... (repeatable).", show_default=False)],
    objective: Annotated[list[str], typer.Option(
        "--objective", help="METRIC[:max|:min] (default min); two or more: a Pareto front.",
        show_default=False)],
    statistic: Annotated[str, typer.Option(
        "--statistic", help="Of each metric over the realisations: mean, median, q05, q95, "
        "min, max, std.")] = "mean",
    constraint: Annotated[list[str] | None, typer.Option(
        "--constraint", help="STAT(METRIC) OP NUMBER or fraction(METRIC CMP NUMBER) OP "
        "NUMBER, e.g. 'q95(max_abs_control) <= 5' (repeatable).", show_default=False)] = None,
    seeds: Annotated[int, typer.Option("--seeds", help="Noise realisations per trial, the "
                                       "same for every trial.")] = 16,
    validation_seeds: Annotated[int | None, typer.Option(
        "--validation-seeds", help="Fresh realisations the best is evaluated on (default "
        "4 x --seeds).", show_default=False)] = None,
    trials: Annotated[int, typer.Option("--trials", min=1, max=100_000,
                                        help="Finished trials the study runs to.")] = 50,
    sampler: Annotated[str, typer.Option("--sampler", help="tpe, cmaes, random, nsga2 or "
                                         "grid.")] = "tpe",
    batch: Annotated[int, typer.Option("--batch", min=1, max=1024, help="Candidates asked "
                                       "of Optuna and simulated together.")] = 8,
    jobs: Annotated[int, typer.Option("--jobs", min=1, max=256, help="Worker processes on "
                                      "the study's storage (only 1 repeats a study "
                                      "exactly).")] = 1,
    scheduler: Annotated[str | None, typer.Option(
        "--scheduler", help="Run the rounds on the Dask cluster at this address (--jobs "
        "tasks; 1: one per worker thread), on a --storage its workers reach.",
        show_default=False)] = None,
    storage: Annotated[str | None, typer.Option(
        "--storage", help="Optuna storage URL (default: sqlite:///DIR/study.db).",
        show_default=False)] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the study in the "
                                         "storage to --trials.")] = False,
    seed: SeedOpt = None,
    set_: SetOpt = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Results folder (default: results/tune-<scenario name>).",
        show_default=False)] = None,
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="Draw the "
                                          "optimisation history and the tuned loop.")] = True,
    json_: JsonOpt = False,
) -> None:
    """Tune scenario fields with Optuna over noise realisations; validate the best.

    Example: smartbeam tune scenarios/fused_hosm.yaml --param observer.lam=2:200:log
    --objective attenuation_db:max --constraint 'q95(max_abs_control) <= 5' --trials 100
    """
    from smartbeam_cli.atomic import check_ancestors, check_owned, write_owned_files
    from smartbeam_cli.output import to_json
    from smartbeam_cli.tuning import SAMPLERS, make_sampler, plan_tune, run_study, tuned_yaml

    storage_url, made_db = None, False
    try:
        if sampler not in SAMPLERS:
            raise SmartbeamError(f"{sampler!r} is not one of {', '.join(SAMPLERS)}",
                                 source="--sampler")
        with err_console.status("checking the scenario and the study"):
            plan = plan_tune(scenario, param, objective, statistic, constraint or [], set_,
                             seeds, seed, validation_seeds)
            make_sampler(sampler, plan, 0)  # refuses a sampler the parameters cannot take
            if scheduler is not None:  # unreachable: one line, before anything is made
                from smartbeam_cli.sweep import _connect

                _connect(scheduler).close()
        name = plan.raw.get("name", scenario.stem)
        out = Path("results") / f"tune-{name}" if out is None else out
        check_ancestors(out)
        check_owned(out, TUNE_FILES)
        if storage is None:
            if (out / "study.db").exists() and not resume:
                raise SmartbeamError("holds a study (study.db); pass --resume to continue it, "
                                     "or choose another --out", source=str(out))
            if resume and not (out / "study.db").exists():
                raise SmartbeamError("holds no study (study.db) to resume", source=str(out))
            try:
                out.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise SmartbeamError(f"cannot make the folder: {exc.strerror or exc}",
                                     source=str(out)) from None
            made_db = not (out / "study.db").exists()
            storage_url = f"sqlite:///{(out / 'study.db').resolve()}"
        else:
            storage_url = storage
        sampler_seed = int(plan.seeds[0] % 2**32)
        command = ("smartbeam tune " + str(scenario) + "".join(f" --param {p}" for p in param)
                   + "".join(f" --objective {o}" for o in objective)
                   + f" --statistic {statistic}"
                   + "".join(f" --constraint '{c}'" for c in constraint or [])
                   + f" --seeds {seeds} --trials {trials} --sampler {sampler}"
                   + f" --batch {batch}" + ("" if jobs == 1 else f" --jobs {jobs}")
                   + ("" if scheduler is None else f" --scheduler {scheduler}")
                   + ("" if validation_seeds is None else
                      f" --validation-seeds {validation_seeds}")
                   + "".join(f" --set '{o}'" for o in set_ or [])
                   + ("" if seed is None else f" --seed {seed}")
                   + ("" if storage is None else f" --storage '{storage}'"))
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        # The remaining time is Rich's estimate from the trials' pace so far.
        with Progress(TextColumn("tune"), BarColumn(), MofNCompleteColumn(),
                      TextColumn("{task.fields[best]}"), TimeElapsedColumn(),
                      TextColumn("eta"), TimeRemainingColumn(), console=err_console,
                      transient=True) as bar:
            task = bar.add_task("tune", total=trials, best="")

            def progress(done, total, best):
                bar.update(task, completed=done,
                           best="" if best is None else f"best {best:.6g}")

            outcome = run_study(plan, storage_url, f"smartbeam-{name}", trials, sampler,
                                sampler_seed, batch, resume, progress, jobs, scheduler)
    except SmartbeamError as exc:
        raise _fail(exc.located(source=str(scenario))) from None
    except KeyboardInterrupt:
        # Every told trial is in the storage; --resume evaluates the ones in flight.
        # A study.db this command made and stopped before any trial finished is removed:
        # it holds nothing, and half-made it could not be continued.
        if made_db and storage_url is not None and _no_finished_trial(storage_url):
            with contextlib.suppress(OSError):
                (out / "study.db").unlink()
            storage_url = None
        _said_interrupted()
        err_console.print("interrupted before the study started; nothing was written"
                          if storage_url is None else f"interrupted: the finished trials are "
                          f"in {storage_url}; the same command with --resume continues the "
                          "study", highlight=False, markup=False)
        raise typer.Exit(code=130) from None
    files = {"trials.csv": outcome.trials.to_csv(index=False, float_format="%.10g")}
    from smartbeam_cli.output import parquet_bytes

    parquet = parquet_bytes(outcome.trials)
    if parquet is not None:
        files["trials.parquet"] = parquet
    doc = {"command": command, "scenario": str(scenario), "overrides": list(set_ or []),
           "batch": batch, "statistic": statistic,
           "objectives": [o.__dict__ for o in plan.objectives],
           "constraints": [c.text for c in plan.constraints], "seeds": plan.seeds,
           "validation_seeds": plan.validation_seeds, "sampler": sampler,
           "storage": storage_url, "trials": len(outcome.trials),
           "complete": outcome.n_complete, "seconds": outcome.seconds,
           "optimiser_seconds": outcome.optimiser_seconds, "best": outcome.best,
           "importances": outcome.importances}
    files["best.json"] = to_json(doc)
    if outcome.best:
        files["tuned.yaml"] = tuned_yaml(plan, outcome.best[0], command)
    if figures:
        try:
            files.update(_tune_figures(plan, outcome, name, scenario, set_))
        except SmartbeamError as exc:  # a figure's run failed: the tables still stand
            _print_error(exc)
    if len(plan.objectives) > 1:
        rows = [{"trial": b["number"], **b["params"],
                 **{f"search_{k}": v for k, v in b["search"].items()},
                 **{f"validated_{o.metric}": b["validation"].get(o.metric, {}).get("mean")
                    for o in plan.objectives}} for b in outcome.best]
        import pandas as pd

        files["pareto.csv"] = pd.DataFrame(rows).to_csv(index=False, float_format="%.10g")
    try:
        # The last study's best, front or figures must not stay beside this study's.
        write_owned_files(out, files, remove=TUNE_FILES)
    except SmartbeamError as exc:
        raise _fail(exc) from None
    if json_:  # best.json's document, and where it went
        print(json.dumps({**json.loads(files["best.json"]), "folder": str(out),
                          "files": sorted(files)}, indent=2))
    else:
        _print_tune(plan, outcome, out, sorted(files))
    if not outcome.best:
        err_console.print("no trial was feasible: every candidate failed or broke a constraint "
                          "(trials.csv says why)", highlight=False, markup=False)
        raise typer.Exit(code=EXIT_FAILED_RUN)


def _no_finished_trial(storage_url: str) -> bool:
    """The study in ``storage_url`` has no finished trial (or is not even made yet)."""
    try:
        import optuna
        from optuna.trial import TrialState

        for summary in optuna.study.get_all_study_summaries(storage_url):
            study = optuna.load_study(study_name=summary.study_name, storage=storage_url)
            if study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,
                                                        TrialState.FAIL)):
                return False
    except Exception:  # noqa: BLE001 - a half-made SQLite file: nothing finished in it
        return True
    return True


def _tune_figures(plan, outcome, name: str, scenario: Path, set_) -> dict[str, bytes]:
    """The optimisation history, and the scenario's own loop against the tuned one."""
    from smartbeam_cli.experiment import build, run
    from smartbeam_cli.figures import tune_front, tune_history, tune_importances, tuned_vs_default
    from smartbeam_cli.scenario import scenario_from_dict

    cols = [f"{plan.statistic}_{o.metric}" for o in plan.objectives]
    over = f"{plan.statistic} over {len(plan.seeds)} realisations"
    files = tune_history(outcome.trials, cols, [o.direction == "maximize"
                                                for o in plan.objectives], f"{name}: {over}")
    if outcome.importances:
        files.update(tune_importances(outcome.importances, f"{name}: parameter importances "
                                      f"(Optuna's PED-ANOVA, {outcome.n_complete} trials)"))
    if len(cols) > 1 and outcome.best:
        files.update(tune_front(outcome.trials, cols, [b["number"] for b in outcome.best],
                                f"{name}: {over}, the search's Pareto front"))
    if outcome.best:
        from smartbeam_cli import frf
        from smartbeam_cli.experiment import case

        seed = plan.seeds[0]
        loops, responses = [], []
        for overrides in (list(set_ or []), plan.point_overrides(outcome.best[0]["params"])):
            sc = scenario_from_dict(plan.raw, source=str(scenario), overrides=overrides,
                                    text=plan.text)
            experiment = build(sc, source=str(scenario))
            loops.append(run(experiment, seed, engine="compiled")[0])
            # Stepped sine with the sensor noise the objective was measured with: noise-
            # free, the observer's gains would not show; H1 of a random drive was the
            # noise's own ratio nearly everywhere.
            responses.append(frf.measure(case(experiment), points=40, noise=True,
                                         seed=seed))
        files.update(tuned_vs_default(
            *loops, f"{name}: the scenario's values and the tuned ones (trial "
            f"{outcome.best[0]['number']}), seed {seed}",
            (responses[0].open_loop, responses[0].closed_loop, responses[1].closed_loop),
            f"FRF y/d, stepped sine of {responses[0].amplitude:g} V with the sensor noise "
            f"(seed {seed})"))
    return files


#: What tune writes into its folder (beside Optuna's study.db).
TUNE_FILES = ("trials.csv", "trials.parquet", "best.json", "tuned.yaml", "pareto.csv",
              "history.png", "history.svg", "tuned.png", "tuned.svg", "importance.png",
              "importance.svg", "pareto.png", "pareto.svg")


def _print_tune(plan, outcome, out: Path, names: list[str]) -> None:
    table = Table(title=f"tune: {outcome.n_complete} complete of {len(outcome.trials)} trials "
                        f"in {outcome.seconds:.1f} s ({outcome.optimiser_seconds:.1f} s in "
                        "Optuna)")
    table.add_column("trial", justify="right")
    for p in plan.params:
        table.add_column(escape(p.key), justify="right")
    for o in plan.objectives:
        table.add_column(escape(f"{o.metric} ({o.direction[:3]}): search"), justify="right")
        table.add_column("validated, 95 % interval", justify="right")
    for b in outcome.best[:20]:
        cells = [str(b["number"]), *(f"{b['params'][p.key]:.6g}"
                                     if isinstance(b["params"][p.key], float)
                                     else escape(str(b["params"][p.key])) for p in plan.params)]
        for o in plan.objectives:
            v = b["validation"].get(o.metric)
            cells.append(f"{b['search'][o.metric]:.6g}")
            cells.append("failed" if v is None else
                         f"{v['mean']:.6g} [{v['ci_low']:.6g}, {v['ci_high']:.6g}]")
        table.add_row(*cells)
    console.print(table)
    console.print(f"wrote {', '.join(names)} to {out}/", highlight=False, markup=False)
    if "trials.parquet" not in names:
        _say_no_parquet("trials.parquet")


def _say_no_parquet(name: str) -> None:
    """Say that ``name`` was not written and what would give it (pyarrow, an extra)."""
    from smartbeam_cli.output import PARQUET_NEEDS

    # soft_wrap: the command to type stays on one line.
    console.print(f"({name}, every double exact, needs {PARQUET_NEEDS})", highlight=False,
                  markup=False, soft_wrap=True)


def _count(n: int, noun: str) -> str:
    """``n`` and the noun, plural unless n is 1 ("1 point", "3 points")."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


@app.command()
def frf(
    scenario: ScenarioArg,
    method: Annotated[Literal["stepped-sine", "chirp", "random"], typer.Option(
        "--method", help="stepped-sine (one run per frequency), chirp or random (H1 with "
        "coherence).")] = "stepped-sine",
    fmin: Annotated[float, typer.Option("--fmin", help="Lowest frequency, Hz.")] = 1.0,
    fmax: Annotated[float | None, typer.Option(
        "--fmax", help="Highest frequency, Hz (default: 90 % of Nyquist).",
        show_default=False)] = None,
    points: Annotated[int, typer.Option("--points", help="Stepped-sine frequencies (log "
                                        "spaced).")] = 100,
    amplitude: Annotated[float | None, typer.Option(
        "--amplitude", help="Drive amplitude, V (default: the scenario drive's peak).",
        show_default=False)] = None,
    noise: Annotated[bool, typer.Option("--noise/--no-noise", help="Keep the sensor noise.")]
    = False,
    set_: SetOpt = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Results folder (default: results/frf-<scenario name>).",
        show_default=False)] = None,
    json_: JsonOpt = False,
) -> None:
    """Frequency response d -> y, open and closed loop: frf.csv, frf.json, bode.png/svg.

    --json prints frf.json's document (the resonances, the largest amplification, the
    settings) with "folder" and "files".

    Example: smartbeam frf scenarios/fused_hosm.yaml --method random --noise
    """
    from smartbeam_cli.atomic import write_folder_atomically
    from smartbeam_cli.errors import ScenarioError
    from smartbeam_cli.experiment import case
    from smartbeam_cli.frf import measure, table
    from smartbeam_cli.output import to_json

    try:
        if not 3 <= points <= 10_000:
            raise ScenarioError(f"must be from 3 to 10000, got {points}", source="--points")
        if amplitude is not None and not (math.isfinite(amplitude) and amplitude > 0):
            raise ScenarioError(f"must be a positive number of volts, got {amplitude}",
                                source="--amplitude")
        experiment = _load(scenario, set_)
        name = experiment.scenario.name
        target = out if out is not None else Path("results") / f"frf-{name}"
        from smartbeam_cli.atomic import check_replaceable

        check_replaceable(target)
        with err_console.status(f"measuring the frequency response ({method})"):
            study = measure(case(experiment), method, fmin, fmax, points, amplitude, noise,
                            experiment.scenario.seed)
            files = _frf_files(study, name, table, to_json)
        write_folder_atomically(target, files)
    except SmartbeamError as exc:
        raise _fail(exc.located(source=str(scenario))) from None
    if json_:
        print(json.dumps({**json.loads(files["frf.json"]), "folder": str(target),
                          "files": sorted(files)}, indent=2))
        return
    out_table = Table(title=f"{name}: resonances of the open loop and the closed loop there "
                            f"({study.method}, {study.amplitude:g} V)")
    for col in ("open-loop peak, Hz", "open loop, dB", "closed loop, dB", "attenuation, dB"):
        out_table.add_column(col, justify="right")
    for m in study.modes:
        out_table.add_row(f"{m['open_loop_peak_hz']:.5g}", f"{m['open_loop_peak_db']:.2f}",
                          f"{m['closed_loop_db']:.2f}", f"{m['attenuation_db']:+.2f}")
    console.print(out_table)
    worst = study.largest_amplification
    band = f"{study.open_loop.frequency[0]:.4g}-{study.open_loop.frequency[-1]:.4g} Hz"
    if experiment.loop.controller.kind == "none":
        console.print("the scenario has no controller: its closed loop is the open loop (0 dB)",
                      highlight=False, markup=False)
    elif not math.isfinite(worst["db"]):
        console.print(f"no frequency in {band} where d and y are coherent (>= 0.9): no "
                      "amplification can be measured", highlight=False, markup=False)
    else:
        word = "amplifies" if worst["db"] > 0 else "attenuates everywhere; least"
        console.print(f"the closed loop {word} {abs(worst['db']):.1f} dB at "
                      f"{worst['frequency_hz']:.4g} Hz (largest closed/open-loop ratio in "
                      f"{band}: {worst['found']})", highlight=False, markup=False)
    if worst["coherent_fraction"] < 0.5:
        err_console.print(f"warning: {escape(str(scenario))}: only "
                          f"{100 * worst['coherent_fraction']:.0f} % of the frequencies have a "
                          "coherence of at least 0.9: the noise dominates the estimate (try "
                          "--no-noise or --method stepped-sine)", highlight=False, soft_wrap=True)
    if len(study.modes) < 2 and study.method == "stepped-sine" and points < 40:
        err_console.print(f"warning: {escape(str(scenario))}: {len(study.modes)} resonance(s) "
                          f"found with --points {points}: too few frequencies may miss one",
                          highlight=False, soft_wrap=True)
    console.print(f"wrote {', '.join(sorted(files))} to {target}/", highlight=False,
                  markup=False)




def _frf_files(study, name, table, to_json) -> dict:
    from smartbeam_cli._json import finite_or_none
    from smartbeam_cli.figures import bode

    doc = {"scenario": name, "method": study.method, "amplitude_v": study.amplitude,
           "settling_samples": study.settling_samples,
           "analytic": {"open_loop": study.analytic_open_loop is not None,
                        "closed_loop": study.analytic_closed_loop is not None},
           "modes": study.modes,
           "largest_amplification": {k: v if isinstance(v, str) else finite_or_none(v)
                                     for k, v in study.largest_amplification.items()}}
    files = {"frf.csv": table(study).to_csv(index=False, float_format="%.10g"),
             "frf.json": to_json(doc)}
    files.update(bode(study, f"{name}: d -> y ({study.conditions})"))
    return files


@app.command()
def export(scenario: ScenarioArg,
           target: Annotated[Literal["c", "python-control", "mat", "json"], typer.Option(
               "--target", help="c (C99 header and source, checked in the loop), "
               "python-control (state-space systems), mat (MATLAB/Octave) or json.")] = "c",
           precision: Annotated[Literal["double", "single"], typer.Option(
               "--precision", help="C target: double or float throughout.")] = "double",
           out: Annotated[Path, typer.Option("--out", help="Folder for OUT/<name>/.")]
           = Path("export"),
           seed: SeedOpt = None, set_: SetOpt = None, json_: JsonOpt = False) -> None:
    """Export the designed controller for hardware or another tool; write OUT/<name>/.

    With --target c the scenario is also run with the compiled code as the controller
    and compared with the reference loop (export.json); if that run fails (the design
    diverges), the code is still written and the exit code is 1.

    Examples: smartbeam export scenarios/fused_hosm.yaml --precision single;
    smartbeam export scenarios/baselines/lqg_fused.yaml --target python-control
    """
    from smartbeam_cli.atomic import write_folder_atomically
    from smartbeam_cli.experiment import case, realisation
    from smartbeam_cli.export import files

    try:
        experiment = _load(scenario, set_)
        seed = experiment.scenario.seed if seed is None else seed
        c = case(realisation(experiment, seed))
        written, doc = files(c, seed, target, precision, experiment.scenario.name)
        folder = out / experiment.scenario.name
        write_folder_atomically(folder, written)
    except SmartbeamError as exc:
        raise _fail(exc.located(source=str(scenario))) from None
    sil = doc.get("software_in_the_loop", {})
    if json_:
        print(json.dumps({**doc, "folder": str(folder), "files": sorted(written)}, indent=2))
        if "failed" in sil:
            raise typer.Exit(code=EXIT_FAILED_RUN)
        return
    if "failed" in sil:
        alike = ("the compiled step fails it alike" if sil["failed_alike"] else
                 "and the compiled step does NOT fail it alike")
        err_console.print(f"[yellow]warning:[/] {escape(str(scenario))}: the scenario's run "
                          f"fails ({escape(sil['failed'])}); {alike}: the code is the "
                          "design's, check the design", highlight=False, soft_wrap=True)
    elif sil:
        worst = max(sil["max_relative_difference_from_reference"].values())
        same = ("equals the reference loop's exactly" if worst == 0 else
                f"is within {worst:.2g} of the reference loop's (relative)")
        console.print(f"in the loop (double precision, seed {sil['seed']}): every signal "
                      f"{same}; attenuation {_fmt(sil['attenuation_db'], 4)} dB",
                      highlight=False, markup=False, soft_wrap=True)
        if "single_precision" in sil and "failed" not in sil["single_precision"]:
            sp = sil["single_precision"]
            console.print(f"single precision: attenuation {_fmt(sp['attenuation_db'], 4)} dB "
                          f"({sp['attenuation_difference_db']:+.2g} dB from double), largest "
                          f"|u - u_double| {sp['max_abs_u_difference_V']:.3g} V",
                          highlight=False, markup=False, soft_wrap=True)
    if "time_per_step_ns" in doc:
        console.print(f"sb_step: {doc['time_per_step_ns']:.0f} ns on this machine "
                      f"({doc['fraction_of_sample_period']:.2g} of the sample period)",
                      highlight=False, markup=False, soft_wrap=True)
    if "note" in doc:
        console.print(doc["note"], highlight=False, markup=False, soft_wrap=True)
    console.print(f"wrote {folder}/ ({', '.join(sorted(written))})", highlight=False,
                  markup=False, soft_wrap=True)
    if "failed" in sil:  # written, as compare keeps its other results, but not a success
        raise typer.Exit(code=EXIT_FAILED_RUN)


@app.command()
def identify(
        data: Annotated[Path | None, typer.Argument(help="CSV file of the measured record.",
                                                    show_default=False)] = None,
        input_: Annotated[list[str] | None, typer.Option(
            "--input", help="An input column: COL, u=COL (the control input) or d=COL (the "
            "disturbance); repeat for each. Unnamed: the first is u, the second d.",
            show_default=False)] = None,
        output: Annotated[list[str] | None, typer.Option(
            "--output", help="An output column (a sensor's reading); repeat for each.",
            show_default=False)] = None,
        order: Annotated[int | None, typer.Option(
            "--order", help="States of the model (2 per mode).", show_default=False)] = None,
        frf_file: Annotated[Path | None, typer.Option(
            "--frf", help="Fit modes to a measured frequency response instead (a CSV of "
            "frequency, magnitude in dB and phase in degrees, as smartbeam frf writes).",
            show_default=False)] = None,
        modes: Annotated[int | None, typer.Option(
            "--modes", help="With --frf: the number of modes to fit.", show_default=False)]
        = None,
        frequency_column: Annotated[str, typer.Option(
            "--frequency-column", help="With --frf: frequency, Hz.")] = "frequency_hz",
        magnitude_column: Annotated[str, typer.Option(
            "--magnitude-column", help="With --frf: magnitude, dB.")]
        = "open_loop_magnitude_db",
        phase_column: Annotated[str, typer.Option(
            "--phase-column", help="With --frf: phase, degrees.")] = "open_loop_phase_deg",
        horizon: Annotated[int | None, typer.Option(
            "--horizon", help="Block rows of the Hankel matrices (default max(2 order, 20)).",
            show_default=False)] = None,
        tau: Annotated[float | None, typer.Option(
            "--tau", help="Sampling interval, s (default: from the time column; beside a "
            "time column, the two must agree).",
            show_default=False)] = None,
        time_column: Annotated[str, typer.Option("--time-column", help="Time column, s.")]
        = "t",
        validation: Annotated[float, typer.Option(
            "--validation", help="Share of the record, at its end, held out for validation.")]
        = 0.3,
        method: Annotated[Literal["moesp"], typer.Option(
            "--method", help="Subspace method: past-output MOESP.")] = "moesp",
        out: Annotated[Path, typer.Option("--out", help="Folder for OUT/identify-<file>/.")]
        = Path("results"),
        json_: JsonOpt = False) -> None:
    """Identify a state-space model from measured inputs and outputs (subspace method).

    Writes model.yaml (a plant: block a scenario can use), identify.json (fit, singular
    values, modes) and figures into OUT/identify-<file name>/. With --frf, fits modes to
    a measured frequency response instead (frf_fit.json and a figure).

    Examples: smartbeam identify record.csv --input u --input d --output z_sensor_I
    --order 4; smartbeam identify --frf results/frf-hosm_fused/frf.csv --modes 2 --tau 0.01
    """
    import numpy as np

    from smartbeam_cli.atomic import write_folder_atomically
    from smartbeam_cli.errors import DesignError
    from smartbeam_cli.excitation import read_columns
    from smartbeam_cli.figures import identification
    from smartbeam_cli.identify import check_tau, even_step, model_yaml, parse_inputs, study

    if (data is None) == (frf_file is None):
        raise _fail(SmartbeamError("give either a DATA file (a record) or --frf FILE (a "
                                   "frequency response)", source="identify"))
    if frf_file is not None:
        _identify_frf(frf_file, modes, tau, frequency_column, magnitude_column, phase_column,
                      out, json_)
        return
    source = str(data)
    missing = [n for n, v in (("--input", input_), ("--output", output), ("--order", order))
               if not v]
    if missing:
        raise _fail(SmartbeamError(f"a record needs {', '.join(missing)}", source=source))

    try:
        inputs = parse_inputs(input_)
        both = next((c for c, _ in inputs if c in output), None)
        if both is not None:
            raise DesignError(f"the column {both!r} is both an input and an output",
                              key="--output")
        wanted = [(c, "--input") for c, _ in inputs] + [(c, "--output") for c in output]
        wanted.append((time_column, "--time-column"))
        if tau is not None and not (math.isfinite(tau) and tau > 0):
            raise DesignError(f"must be a finite number > 0, got {tau}", key="--tau")
        # With --tau the time column may be absent; present, it must agree with --tau.
        columns = read_columns(data, wanted, key="DATA", named=False,
                               optional=() if tau is None else (time_column,))
        u = np.column_stack(columns[:len(inputs)])
        y = np.column_stack(columns[len(inputs):len(inputs) + len(output)])
        if tau is None:
            tau = even_step(columns[-1], "--time-column")
        elif columns[-1] is not None and len(columns[-1]) > 1:
            check_tau(tau, columns[-1], time_column)
        model, doc = study(u, y, tau, order, inputs, output, validation, horizon)
        doc["data"] = source
        name = f"identify-{data.stem}"
        text = model_yaml(model, doc, data.name)  # records in doc whether it was written
        files = {"identify.json": json.dumps(doc, indent=2, allow_nan=False) + "\n"}
        if text is not None:
            files["model.yaml"] = text
        files.update(identification(model, doc, u, y, data.name))
        folder = out / name
        write_folder_atomically(folder, files)
    except SmartbeamError as exc:
        raise _fail(exc.located(source=source)) from None
    if json_:
        print(json.dumps({**doc, "folder": str(folder), "files": sorted(files)}, indent=2))
        return
    _print_modes(f"{data.name}: order {order}, {doc['method']}", doc["modes"])
    for part in ("estimation", "validation"):
        if f"fit_{part}" in doc:
            fits = ", ".join(f"{o} {v:.1f} %" for o, v in zip(
                output, doc[f"fit_{part}"]["nrmse_fit"], strict=True))
            console.print(f"fit on the {part} part (NRMSE): {fits}", highlight=False,
                          markup=False, soft_wrap=True)
    sv = doc["singular_values"]
    console.print("singular values: " + ", ".join(f"{v:.3g}" for v in sv[:order + 3])
                  + (" ..." if len(sv) > order + 3 else ""), highlight=False, markup=False,
                  soft_wrap=True)
    if text is None:
        err_console.print(f"[yellow]warning:[/] {escape(source)}: model.yaml "
                          f"{escape(doc['model_yaml'])}", highlight=False, soft_wrap=True)
    console.print(f"wrote {folder}/", highlight=False, markup=False)


def _numbers(text: str, key: str) -> list[float]:
    from smartbeam_cli.errors import DesignError

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise DesignError(f"must be numbers separated by commas, got {text!r}",
                          key=key) from None
    if not all(math.isfinite(v) for v in values):
        raise DesignError(f"must be finite numbers, got {text!r}", key=key)
    return values


def _identified_targets(path: Path, count: int | None) -> tuple[list[float], list[float]]:
    """The first ``count`` oscillating modes (frequency, damping) of an identify.json."""
    from smartbeam_cli.errors import DesignError, ScenarioError
    from smartbeam_cli.scenario import read_limited

    try:
        doc = json.loads(read_limited(path, MAX_PROVENANCE_BYTES).decode("utf-8"))
        modes = [(float(m["frequency_hz"]), float(m["damping_ratio"])) for m in doc["modes"]]
    except ScenarioError as exc:  # missing, not a file, too large
        raise DesignError(exc.reason, key="--targets", source=str(path)) from None
    except (ValueError, KeyError, TypeError, UnicodeDecodeError, OSError):
        raise DesignError("not an identify.json: no list of modes with frequency_hz and "
                          "damping_ratio", key="--targets", source=str(path)) from None
    # The oscillating modes: a real pole (damping 1) or a non-finite entry is none.
    modes = [(f, z) for f, z in modes if math.isfinite(f) and f > 0 and 0 <= z < 1]
    if count is not None:
        modes = modes[:count]
    if not modes:
        raise DesignError("has no oscillating mode to calibrate to", key="--targets",
                          source=str(path))
    return [f for f, _ in modes], [z for _, z in modes]


def _print_modes(title: str, modes: list[dict]) -> None:
    """Each mode's frequency and damping ratio, as a table."""
    table = Table(title=title)
    for col in ("mode", "frequency (Hz)", "damping ratio"):
        table.add_column(col, justify="right")
    for i, m in enumerate(modes, 1):
        table.add_row(str(i), _fmt(m["frequency_hz"], 6), _fmt(m["damping_ratio"], 4))
    console.print(table)


def _identify_frf(path: Path, modes, tau, f_col, mag_col, phase_col, out, json_) -> None:
    """``identify --frf``: modes fitted to a measured frequency response."""
    import numpy as np

    from smartbeam_cli.atomic import write_folder_atomically
    from smartbeam_cli.errors import DesignError
    from smartbeam_cli.excitation import read_columns
    from smartbeam_cli.figures import modal_fit_figure
    from smartbeam_cli.identify import modal_fit

    source = str(path)
    try:
        if modes is None:
            raise DesignError("give the number of modes to fit", key="--modes")
        if tau is not None and not (math.isfinite(tau) and tau > 0):
            raise DesignError(f"must be a finite number > 0, got {tau}", key="--tau")
        f, mag_db, phase = read_columns(path, [(f_col, "--frequency-column"),
                                              (mag_col, "--magnitude-column"),
                                              (phase_col, "--phase-column")], key="--frf",
                                        named=False)
        h = 10 ** (mag_db / 20) * np.exp(1j * np.deg2rad(phase))
        doc = modal_fit(f, h, modes, tau)
        fitted = doc.pop("fitted")
        doc.update(frf=source, columns=[f_col, mag_col, phase_col])
        files = {"frf_fit.json": json.dumps(doc, indent=2, allow_nan=False) + "\n",
                 **modal_fit_figure(f, h, fitted, path.name)}
        folder = out / f"identify-{path.stem}"
        write_folder_atomically(folder, files)
    except SmartbeamError as exc:
        raise _fail(exc.located(source=source)) from None
    if json_:
        print(json.dumps({**doc, "folder": str(folder), "files": sorted(files)}, indent=2))
        return
    _print_modes(f"{path.name}: {modes} modes, {doc['domain']}", doc["modes"])
    console.print(f"relative RMS error of the fit: {doc['relative_rms_error']:.3g}",
                  highlight=False, markup=False)
    console.print(f"wrote {folder}/", highlight=False, markup=False)


@app.command()
def calibrate(
        scenario: ScenarioArg,
        free: Annotated[list[str], typer.Option(
            "--free", help="A parameter to adjust: plant.beam.KEY, plant.patches.I.KEY or "
            "plant.patches.*.KEY, optionally =LOW:HIGH (default: half to twice its value).",
            show_default=False)],
        target_frequencies: Annotated[str | None, typer.Option(
            "--target-frequencies", help="The first modes' frequencies, Hz: F1,F2,...",
            show_default=False)] = None,
        target_damping: Annotated[str | None, typer.Option(
            "--target-damping", help="Their damping ratios (written into the calibrated "
            "scenario as they are).", show_default=False)] = None,
        targets: Annotated[Path | None, typer.Option(
            "--targets", help="Take the targets from an identify.json.", show_default=False)]
        = None,
        target_modes: Annotated[int | None, typer.Option(
            "--target-modes", min=1, help="With --targets: its first N modes only (default: "
            "every oscillating mode).", show_default=False)] = None,
        uncertainty: Annotated[float, typer.Option(
            "--target-uncertainty", help="Relative standard deviation of each target "
            "frequency, for the standard errors.")] = 0.01,
        out: OutOpt = Path("results"), set_: SetOpt = None, json_: JsonOpt = False) -> None:
    """Update a finite-element beam until its modes match targets (least squares).

    Writes calibrated.yaml (the scenario with the estimates) and calibrate.json
    (estimates, standard errors, residual per mode, identifiability) into
    OUT/<name>_calibrated/.

    Example: smartbeam calibrate scenarios/physical/spillover_lqg.yaml --free
    plant.beam.thickness --target-frequencies 5.54,30.39
    """
    import yaml

    from smartbeam_cli.atomic import write_folder_atomically
    from smartbeam_cli.calibrate import calibrate as fit
    from smartbeam_cli.calibrate import parse_free, with_values
    from smartbeam_cli.errors import DesignError
    from smartbeam_cli.scenario import load_scenario, scenario_from_dict

    try:
        sc = load_scenario(scenario, set_)
        if (target_frequencies is None) == (targets is None):
            raise DesignError("give the targets: --target-frequencies F1,F2,... or --targets "
                              "identify.json", key="--target-frequencies")
        if targets is not None:
            freqs, damping = _identified_targets(targets, target_modes)
            damping = damping if target_damping is None else _numbers(
                target_damping, "--target-damping")
        else:
            freqs = _numbers(target_frequencies, "--target-frequencies")
            damping = None if target_damping is None else _numbers(target_damping,
                                                                   "--target-damping")
        if damping is not None and (len(damping) != len(freqs) or not all(
                0 <= z < 1 for z in damping)):
            raise DesignError(f"must be {len(freqs)} damping ratios in [0, 1)",
                              key="--target-damping")
        if not (math.isfinite(uncertainty) and uncertainty > 0):
            raise DesignError(f"must be a finite number > 0, got {uncertainty}",
                              key="--target-uncertainty")
        if sc.plant.model != "beam":
            raise DesignError("calibrate updates a finite-element beam: the plant must be "
                              "model: beam", key="plant.model")
        frees = [parse_free(f, sc.plant) for f in free]
        doc = fit(sc.plant, freqs, frees, uncertainty)
        calibrated = with_values(sc.plant, {p["key"]: p["estimate"]
                                            for p in doc["parameters"]})
        if damping is not None:
            calibrated = calibrated.model_copy(update={"damping": damping})
        resolved = sc.model_dump(mode="json", exclude_unset=True)
        resolved["name"] = f"{sc.name}_calibrated"
        resolved["plant"] = calibrated.model_dump(mode="json", exclude_none=True)
        header = (f"# {scenario} calibrated by smartbeam calibrate to "
                  f"{', '.join(f'{f:g}' for f in freqs)} Hz; free: "
                  f"{', '.join(p['key'] for p in doc['parameters'])}.\n")
        text = header + yaml.safe_dump(resolved, sort_keys=False)
        scenario_from_dict(yaml.safe_load(text), source="calibrated.yaml")  # it loads back
        doc = {"scenario": sc.name, "targets_hz": freqs, "target_damping": damping, **doc}
        for i, seg in enumerate(sc.excitation):
            before = [f["before_hz"] for f in doc["frequencies"]]
            near = [k for k, f in enumerate(before)
                    if seg.kind == "sine" and abs(seg.frequency - f) <= 0.01 * f]
            if near:
                k = near[0]
                doc["warnings"].append(
                    f"excitation.{i} drives the uncalibrated beam's mode {k + 1} "
                    f"({seg.frequency:g} Hz); the calibrated mode is at "
                    f"{doc['frequencies'][k]['after_hz']:.4g} Hz: move the sine there to "
                    "drive the calibrated beam at resonance")
        folder = out / f"{sc.name}_calibrated"
        write_folder_atomically(folder, {
            "calibrated.yaml": text,
            "calibrate.json": json.dumps(doc, indent=2, allow_nan=False) + "\n"})
    except SmartbeamError as exc:
        raise _fail(exc.located(source=str(scenario))) from None
    if json_:
        print(json.dumps({**doc, "folder": str(folder)}, indent=2))
        return
    where = escape(str(scenario))
    for text in doc["warnings"]:
        err_console.print(f"[yellow]warning:[/] {where}: {escape(text)}", highlight=False,
                          soft_wrap=True)
    table = Table(title=f"{sc.name}: calibrated")
    for col in ("parameter", "start", "estimate", "change %", "std. error"):
        table.add_column(col, justify="right")
    for p in doc["parameters"]:
        table.add_row(p["key"], _fmt(p["start"]), _fmt(p["estimate"]),
                      f"{p['change_percent']:+.3g}", _fmt(p["standard_error"], 3))
    console.print(table)
    modes = Table(title="modes")
    for col in ("mode", "target (Hz)", "before (Hz)", "after (Hz)", "residual %"):
        modes.add_column(col, justify="right")
    for f in doc["frequencies"]:
        modes.add_row(str(f["mode"]), _fmt(f["target_hz"]), _fmt(f["before_hz"]),
                      _fmt(f["after_hz"]), f"{f['residual_percent']:+.3g}")
    console.print(modes)
    console.print(f"wrote {folder}/", highlight=False, markup=False)


@app.command()
def design(scenario: ScenarioArg, set_: SetOpt = None, json_: JsonOpt = False) -> None:
    """Print the derived design (no simulation): matrices, gains, eigenvalues, checks."""
    from smartbeam_cli.experiment import describe

    try:
        report = describe(_load(scenario, set_))
    except SmartbeamError as exc:
        raise _fail(exc) from None
    if json_:
        print(json.dumps(report, indent=2))
        return
    console.rule(f"design of {report['scenario']}")
    for block in ("plant", "design_model", "observer_input", "observer", "controller"):
        if block not in report:
            continue
        table = Table(title=block, show_header=False)
        table.add_column("name")
        table.add_column("value")
        for key, value in report[block].items():
            table.add_row(key, _matrix_text(value, complex_=key.endswith(_COMPLEX_KEYS)))
        console.print(table)
    checks = Table(title="checks")
    for col in ("block", "check", "passed", "value"):
        checks.add_column(col)
    for c in report["checks"]:
        mark = "[green]yes[/]" if c["passed"] else ("[yellow]no (soft)[/]" if c.get("soft")
                                                      else "[red]no[/]")
        checks.add_row(c["block"], c["name"], mark, _fmt(c["value"]))
    console.print(checks)


@app.command()
def model(scenario: ScenarioArg, set_: SetOpt = None, json_: JsonOpt = False,
          out: Annotated[Path | None, typer.Option(
              "--out", help="Also write model.json and the mode-shape figure modes.png/svg "
              "to OUT/<name>/.", show_default=False)] = None) -> None:
    """Modal analysis of the plant (and the design model): frequencies, damping, gains."""
    from smartbeam_cli.experiment import design_spec, fe_model, model_report
    from smartbeam_cli.scenario import load_scenario

    try:
        sc = load_scenario(scenario, set_)
        report = {"scenario": sc.name, "plant": model_report(sc.plant)}
        if sc.design_model is not None:
            report["design_model"] = model_report(design_spec(sc.plant, sc.design_model))
        files = None
        if out is not None:
            from smartbeam_cli.atomic import write_folder_atomically
            from smartbeam_cli.output import to_json

            files = {"model.json": to_json(report)}
            if sc.plant.model == "beam":
                from smartbeam_cli.figures import mode_shapes

                files.update(mode_shapes(fe_model(sc.plant), max(sc.plant.modes, 3),
                                         f"{sc.name}: mode shapes of the beam"))
            write_folder_atomically(out / sc.name, files)
    except SmartbeamError as exc:
        # A design error (the beam's model) names no file of its own: this scenario's.
        raise _fail(exc.located(source=str(scenario))) from None
    if json_:
        print(json.dumps(report, indent=2))
        return
    for which in ("plant", "design_model"):
        if which not in report:
            continue
        r = report[which]
        table = Table(title=f"{sc.name}: {which} ({r['model']}"
                            + (f", {r['elements']} elements)" if "elements" in r else ")"))
        table.add_column("mode", justify="right")
        table.add_column("frequency (Hz)", justify="right")
        table.add_column("damping", justify="right")
        gains = {**{f"{k} gain": v for k, v in r.get("actuator_gains", {}).items()},
                 **{f"{k} gain": v for k, v in r.get("sensor_gains", {}).items()}}
        for name in gains:
            table.add_column(name, justify="right")
        for i, f in enumerate(r["frequencies_hz"]):
            table.add_row(str(i + 1), f"{f:.4g}", f"{r['damping'][i]:.3g}",
                          *(f"{g[i]:.3g}" for g in gains.values()))
        if gains:
            table.caption = ("gains of the mass-normalised modes: actuators N/(V sqrt(kg)), "
                             "sensors V/(m sqrt(kg))")
        console.print(table)
        for row in r.get("paper", []):
            console.print(f"mode {row['mode']}: {row['smartbeam_hz']:.3f} Hz against the paper's "
                          f"{row['paper_hz']} Hz ({row['difference_hz']:+.3f} Hz, "
                          f"{row['difference_percent']:+.1f} %)", highlight=False)
    if files is not None:
        console.print(f"wrote {out / sc.name}/", highlight=False, markup=False)




@app.command()
def validate(scenarios: Annotated[list[Path], typer.Argument(help="Scenario YAML files.")],
             set_: SetOpt = None, json_: JsonOpt = False) -> None:
    """Check scenarios (schema and design) without running them; exit 2 if any fails.

    --json prints one entry per file: {"file", "ok", "error", "warnings"}.
    """
    from smartbeam_cli.experiment import warnings

    failed, report = 0, []
    for path in scenarios:
        try:
            experiment = _load(path, set_)
        except SmartbeamError as exc:
            failed += 1
            report.append({"file": str(path), "ok": False, "error": exc.one_line(),
                           "warnings": []})
            if not json_:
                _print_error(exc)
        else:
            report.append({"file": str(path), "ok": True, "error": None,
                           "warnings": warnings(experiment)})
            if not json_:
                _warn_soft_checks(experiment, path)
                console.print(f"ok: {path}", highlight=False, markup=False)
    if json_:
        print(json.dumps(report, indent=2))
    if failed:
        raise typer.Exit(code=2)


@app.command()
def init(folder: Annotated[Path, typer.Argument(help="Where to put scenarios/.")] = Path("."),
         json_: JsonOpt = False) -> None:
    """Copy the example scenarios (the paper's, baselines, hardware, physical) to FOLDER/scenarios/.

    The scenarios every example in the documentation uses, so that they run outside a
    checkout: `smartbeam init && smartbeam run scenarios/fused_hosm.yaml`. An existing
    FOLDER/scenarios/ is never touched.
    """
    from smartbeam_cli.examples_copy import copy_examples

    try:
        target, names = copy_examples(folder)
    except SmartbeamError as exc:
        raise _fail(exc) from None
    if json_:
        print(json.dumps({"folder": str(target), "files": names}, indent=2))
        return
    console.print(f"wrote {len(names)} scenarios to {target}/ (try: smartbeam run "
                  f"{target / 'fused_hosm.yaml'})", highlight=False, markup=False,
                  soft_wrap=True)


@app.command()
def schema() -> None:
    """Print the JSON Schema of scenario files (for editor autocompletion)."""
    from smartbeam_cli.scenario import scenario_schema

    print(json.dumps(scenario_schema(), indent=2))


#: Design-report keys whose lists hold complex numbers as [re, im] pairs.
_COMPLEX_KEYS = ("eigenvalues", "zeros", "poles")


def _matrix_text(value, complex_: bool = False) -> str:
    if isinstance(value, list) and value and isinstance(value[0], list) and not complex_:
        return "\n".join(" ".join(f"{v:>12.6g}" for v in row) for row in value)
    if isinstance(value, list):
        return "[" + ", ".join(_scalar_text(v) for v in value) + "]"
    return _scalar_text(value)


def _scalar_text(v) -> str:
    if isinstance(v, list) and len(v) == 2:
        return f"{v[0]:.6g}{v[1]:+.6g}j"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _version(value: bool) -> None:
    if value:
        print(f"smartbeam {__version__}")
        raise typer.Exit()


@app.callback()
def _main(ctx: typer.Context,
          version: Annotated[bool, typer.Option("--version", callback=_version,
                                                is_eager=True, help="Show the version.")]
          = False) -> None:
    """Simulate active vibration control of a piezo-actuated smart structure."""
    # Floating-point warnings are silenced for the command, for the user: every value they
    # warn of is checked where it matters (a design's overflow is a DesignError, a run's a
    # SimulationError), and a numpy warning of several lines is no message. Here rather
    # than in main(), so that `smartbeam --help` does not import numpy; as resources of the
    # command's context, so that a test calling the app in-process gets its state back.
    import warnings

    import numpy as np

    ctx.with_resource(np.errstate(all="ignore"))
    ctx.with_resource(warnings.catch_warnings())
    warnings.simplefilter("ignore", RuntimeWarning)


def _only_the_command_asked_for() -> list:
    """The registered commands, narrowed to the one ``sys.argv`` names, if it names one.

    Typer builds every command's Click parameters from its signature at each start (~20
    ms for the fourteen); a run needs only its own. ``smartbeam --help``, no command or an
    unknown one keep them all (the list, suggestions and errors are the same).
    """
    every = list(app.registered_commands)
    name = sys.argv[1] if len(sys.argv) > 1 else None
    chosen = [c for c in every
              if (c.name or typer.main.get_command_name(c.callback.__name__)) == name]
    if len(chosen) == 1:
        app.registered_commands[:] = chosen
    return every


def main() -> None:
    """Console-script entry point."""
    every = _only_the_command_asked_for()
    try:
        app()
    except OSError as exc:
        # Standard output that cannot be written (a full disk, a closed pipe): the
        # results were written; say so in one line instead of a traceback.
        import errno

        if exc.errno == errno.EPIPE:
            sys.exit(1)
        try:
            # Not bad input (exit 2: nothing written): the command ran; only its report to
            # standard output failed.
            sys.stderr.write(f"error: the command ran (its files, if any, are written), but "
                             f"standard output cannot be written: {exc.strerror or exc}\n")
        except OSError:
            pass
        sys.exit(1)
    finally:
        app.registered_commands[:] = every
