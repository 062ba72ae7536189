"""Writing results: atomic folders and the paper-style tables."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import pandas as pd

from smartbeam_cli.errors import OutputError, SmartbeamError
from smartbeam_cli.metrics import DEFINITIONS

#: Columns of the paper's tables, in the paper's order.
TABLE3_METRICS = ("observer_ise", "observer_iae")
CLOSED_LOOP_METRICS = ("output_ise", "output_iae", "max_abs_output", "max_abs_control")
#: Which observer kind fills which closed-loop table (paper: Table 4 HOSM, Table 5 conventional).
CLOSED_LOOP_TABLES = {"table4": "hosm", "table5": "luenberger"}


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: Mode of written files: what a plain open() would give (mkstemp's is 0600).
FILE_MODE = 0o666 & ~_umask()


def _write(path, content: str | bytes) -> None:
    """Write text (UTF-8, no newline translation) or bytes, flush to disk, set FILE_MODE."""
    if isinstance(content, bytes):
        fh = open(path, "wb")
    else:
        fh = open(path, "w", encoding="utf-8", newline="")
    with fh:
        fh.write(content)
        fh.flush()
        os.fsync(fh.fileno())
    os.chmod(path, FILE_MODE)


def _output_error(exc: OSError, where: Path) -> OutputError:
    return OutputError(f"cannot write results: {exc.strerror or exc}", source=str(where))


def write_folder_atomically(target: Path, files: dict[str, str | bytes]) -> None:
    """Write ``files`` (name -> text or bytes) as the folder ``target``, replacing it as a whole.

    The files are written into a temporary folder beside ``target`` and renamed
    into place, so a reader sees either the old folder or the new one, never a
    half-written mix; an interruption leaves only a hidden temporary folder.
    """
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise OutputError("exists and is not a folder; refusing to replace it", source=str(target))
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    except OSError as exc:
        raise _output_error(exc, target) from None
    try:
        for name, content in files.items():
            _write(staging / name, content)
        old = None
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old.", dir=target.parent))
            os.rename(target, old / target.name)
        os.rename(staging, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except OSError as exc:
        shutil.rmtree(staging, ignore_errors=True)
        raise _output_error(exc, target) from None
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def write_files_atomically(folder: Path, files: dict[str, str | bytes]) -> None:
    """Write each file of ``files`` into ``folder`` by temp file + rename (per file)."""
    folder = Path(folder)
    for name, content in files.items():
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{name}.", dir=folder)
        except OSError as exc:
            raise _output_error(exc, folder) from None
        os.close(fd)
        try:
            _write(tmp, content)
            os.replace(tmp, folder / name)
        except OSError as exc:
            Path(tmp).unlink(missing_ok=True)
            raise _output_error(exc, folder / name) from None
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def to_json(obj) -> str:
    """Strict JSON (no NaN), indented, newline-terminated."""
    return json.dumps(obj, indent=2, allow_nan=False) + "\n"


def metrics_frame(metrics: dict[str, float]) -> pd.DataFrame:
    """``metric, value, unit, definition`` rows in the order of DEFINITIONS."""
    return pd.DataFrame(
        [{"metric": k, "value": metrics[k], "unit": DEFINITIONS[k][0],
          "definition": DEFINITIONS[k][1]} for k in DEFINITIONS]
    )


def long_frame(runs: list[dict]) -> pd.DataFrame:
    """Tidy table of every metric of every run; ``runs`` are metrics.json documents."""
    rows = []
    for doc in runs:
        for metric, value in doc["metrics"].items():
            rows.append({"scenario": doc["scenario"], "observer": doc["observer"],
                         "observer_input": doc["observer_input"],
                         "controller": doc["controller"], "seed": doc["seed"],
                         "metric": metric, "value": value})
    return pd.DataFrame(rows)


def paper_tables(runs: list[dict]) -> dict[str, pd.DataFrame]:
    """Tables 3, 4 and 5 laid out like the paper's: rows = observer input.

    Table 3 has one column per (observer kind, index); Tables 4 and 5 hold the
    closed-loop indices of the HOSM and the conventional observer runs. Open-loop
    runs appear in none of them (see the long table).

    Raises
    ------
    SmartbeamError
        If two runs would fill the same cell.
    """
    seen: dict[tuple, str] = {}
    for doc in runs:
        key = (doc["observer"], doc["observer_input"], doc["controller"] != "none")
        if key in seen:
            raise SmartbeamError(f"scenarios {seen[key]!r} and {doc['scenario']!r} both fill "
                                 f"the table cells of observer {key[0]!r}, input {key[1]!r}",
                                 source="compare")
        seen[key] = doc["scenario"]
    closed = [d for d in runs if d["controller"] != "none"]
    order = _input_order([d["observer_input"] for d in closed])

    t3 = {}
    # The paper's column order: HOSM first, then the conventional observer.
    kinds = ["hosm", "luenberger"]
    closed.sort(key=lambda d: kinds.index(d["observer"]) if d["observer"] in kinds else 2)
    for doc in closed:
        for metric in TABLE3_METRICS:
            t3.setdefault(f"{doc['observer']}_{metric}", {})[doc["observer_input"]] = \
                doc["metrics"][metric]
    tables = {"table3": _frame(t3, order)}
    for name, kind in CLOSED_LOOP_TABLES.items():
        cols: dict = {}
        for doc in (d for d in closed if d["observer"] == kind):
            for metric in CLOSED_LOOP_METRICS:
                cols.setdefault(metric, {})[doc["observer_input"]] = doc["metrics"][metric]
        tables[name] = _frame(cols, order)
    return tables


def _input_order(labels: list[str]) -> list[str]:
    """Sensors in the order first met, then the fused input last (as in the paper)."""
    unique = list(dict.fromkeys(labels))
    return [x for x in unique if x != "fused"] + (["fused"] if "fused" in unique else [])


def _frame(columns: dict, order: list[str]) -> pd.DataFrame:
    df = pd.DataFrame(columns)
    df = df.reindex([o for o in order if o in df.index])
    df.index.name = "observer_input"
    return df


def table_json(df: pd.DataFrame) -> str:
    """A table as ``{row: {column: value}}`` JSON, nulls for empty cells."""
    data = {str(row): {str(c): (None if pd.isna(v) else float(v)) for c, v in vals.items()}
            for row, vals in df.to_dict(orient="index").items()}
    return to_json(data)
