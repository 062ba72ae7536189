"""Result documents and the paper-style tables (pandas); writing them safely is :mod:`atomic`.

A single ``run`` writes its CSVs with :func:`columns_csv` and :func:`metrics_csv`
(numpy and the csv module): importing pandas costs about 0.3 s, more than the rest of
a run's start-up, so pandas is imported only by the functions that build tables.
"""

from __future__ import annotations

import csv
import io
import json
from typing import TYPE_CHECKING

import numpy as np

from smartbeam_cli.errors import SmartbeamError
from smartbeam_cli.metrics import definition

if TYPE_CHECKING:
    import pandas as pd

#: What a table written as Parquet needs, and how to get it (the extra of pyproject.toml).
PARQUET_NEEDS = "pyarrow: pip install 'smartbeam[parquet]'"


def parquet_bytes(frame: pd.DataFrame) -> bytes | None:
    """``frame`` as a Parquet file (every double exact), or None where pyarrow is missing.

    pyarrow (~170 MB installed) is an optional extra: without it, the CSV files beside
    (10 significant digits) are the tables.
    """
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return None
    buf = io.BytesIO()
    frame.to_parquet(buf, index=False)
    return buf.getvalue()


#: Columns of the paper's tables, in the paper's order.
TABLE3_METRICS = ("observer_ise", "observer_iae")
CLOSED_LOOP_METRICS = ("output_ise", "output_iae", "max_abs_output", "max_abs_control")
#: Which observer kind fills which closed-loop table (paper: Table 4 HOSM, Table 5 conventional).
CLOSED_LOOP_TABLES = {"table4": "hosm", "table5": "luenberger", "table_kalman": "kalman"}
#: Row label of the open-loop baseline in Tables 4 and 5 (not a row of the paper's).
OPEN_LOOP_ROW = "open_loop"
#: Columns of the attenuation table, per observer kind.
ATTENUATION_METRICS = ("attenuation_db", "peak_attenuation_db")


def to_json(obj) -> str:
    """Strict JSON (no NaN), indented, newline-terminated."""
    return json.dumps(obj, indent=2, allow_nan=False) + "\n"


def metrics_frame(metrics: dict[str, float]) -> pd.DataFrame:
    """``metric, value, unit, definition`` rows in the order of ``metrics``."""
    import pandas as pd

    return pd.DataFrame(
        [{"metric": k, "value": v, "unit": definition(k)[0], "definition": definition(k)[1]}
         for k, v in metrics.items()]
    )


def metrics_csv(metrics: dict[str, float]) -> str:
    """``metrics.csv``: the text ``metrics_frame(metrics).to_csv(index=False)`` gives.

    Values are written as Python's shortest round-trip repr, NaN and None as an empty
    field, as pandas writes them.
    """
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(("metric", "value", "unit", "definition"))
    for name, value in metrics.items():
        missing = value is None or (isinstance(value, float) and value != value)
        writer.writerow((name, "" if missing else value, *definition(name)))
    return buf.getvalue()


def columns_csv(columns: dict[str, np.ndarray], float_format: str = "%.10g") -> str:
    """A CSV of equal-length numeric columns (NaN as an empty field).

    The text is that of ``pd.DataFrame(columns).to_csv(index=False,
    float_format=float_format)``.
    """
    data = np.column_stack([np.asarray(v, dtype=float) for v in columns.values()])
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(columns)
    if np.isnan(data).any():
        # Formatted in Python, not by np.char.mod: an interrupt that landed inside numpy's
        # string loop was lost there (the command ran on to its end: 8 of 260 Ctrl-Cs of
        # compare under load), and this is no slower.
        buf.writelines(",".join("" if v != v else float_format % v for v in values) + "\n"
                       for values in data.tolist())
    else:  # the common case, 2.5x faster: one %-format per row
        row = ",".join([float_format] * data.shape[1]) + "\n"
        buf.writelines(row % tuple(values) for values in data.tolist())
    return buf.getvalue()


def long_frame(runs: list[dict]) -> pd.DataFrame:
    """Tidy table of every metric of every run; ``runs`` are metrics.json documents."""
    import pandas as pd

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
    closed-loop indices of the HOSM and the conventional observer runs, and a last
    row :data:`OPEN_LOOP_ROW` (not in the paper) with the open-loop baseline's
    indices when the table's runs share one baseline (same plant, drive and initial
    state). ``attenuation`` (:func:`attenuation_frame`) has one row per closed-loop
    run. Open-loop runs appear in none of them (see the long table).

    Raises
    ------
    SmartbeamError
        If two runs would fill the same cell.
    """
    seen: dict[tuple, str] = {}
    for doc in runs:
        key = (doc["observer"], doc["observer_input"], doc["controller"])
        if key in seen:
            raise SmartbeamError(f"scenarios {seen[key]!r} and {doc['scenario']!r} both fill "
                                 f"the table cells of observer {key[0]!r}, input {key[1]!r}, "
                                 f"controller {key[2]!r}", source="compare")
        seen[key] = doc["scenario"]
    closed = [d for d in runs if d["controller"] != "none"]
    # With more than one controller kind (the baselines beside the paper's cases), a row is
    # an observer input and a controller.
    mixed = len({d["controller"] for d in closed}) > 1

    def label(doc):
        return doc["observer_input"] + (f" + {doc['controller']}" if mixed else "")

    order = _input_order([label(d) for d in closed])

    t3 = {}
    # The paper's column order: HOSM first, then the conventional observer.
    kinds = ["hosm", "luenberger"]
    closed.sort(key=lambda d: kinds.index(d["observer"]) if d["observer"] in kinds else 2)
    for doc in closed:
        for metric in TABLE3_METRICS:
            t3.setdefault(f"{doc['observer']}_{metric}", {})[label(doc)] = doc["metrics"][metric]
    tables = {"table3": _frame(t3, order)}
    for name, kind in CLOSED_LOOP_TABLES.items():
        cols: dict = {}
        members = [d for d in closed if d["observer"] == kind]
        for doc in members:
            for metric in CLOSED_LOOP_METRICS:
                cols.setdefault(metric, {})[label(doc)] = doc["metrics"][metric]
        base = _shared_baseline(members)
        if base is not None:
            for metric, value in base.items():
                cols.setdefault(metric, {})[OPEN_LOOP_ROW] = value
        tables[name] = _frame(cols, order + ([OPEN_LOOP_ROW] if base is not None else []))
    tables["attenuation"] = attenuation_frame(closed)
    return tables


def attenuation_frame(docs: list[dict]) -> pd.DataFrame:
    """One row per closed-loop run: observer, observer input, scenario, each attenuation."""
    import pandas as pd

    segments = sorted({k for d in docs for k in d["metrics"] if k.startswith("segment_")},
                      key=lambda k: int(k.split("_")[1]))
    rows = [{"observer": d["observer"], "observer_input": d["observer_input"],
             "controller": d["controller"], "scenario": d["scenario"],
             **{k: d["metrics"].get(k) for k in (*ATTENUATION_METRICS, *segments)}}
            for d in docs]
    columns = ["observer", "observer_input", "controller", "scenario", *ATTENUATION_METRICS,
               *segments]
    return pd.DataFrame(rows, columns=columns)


def _shared_baseline(docs: list[dict]) -> dict | None:
    """The open-loop row's cells if every run of ``docs`` has the same baseline, else None."""
    rows = {(m.get("open_loop_output_ise"), m.get("open_loop_output_iae"),
             m.get("open_loop_max_abs_output")) for m in (d["metrics"] for d in docs)}
    if len(rows) != 1 or None in next(iter(rows)):
        return None
    ise, iae, peak = rows.pop()
    return {"output_ise": ise, "output_iae": iae, "max_abs_output": peak,
            "max_abs_control": 0.0}


def _input_order(labels: list[str]) -> list[str]:
    """Sensors in the order first met, then the fused input last (as in the paper)."""
    unique = list(dict.fromkeys(labels))
    last = [x for x in unique if x.split(" + ")[0] in ("fused", "vector")]
    return [x for x in unique if x not in last] + last


def _frame(columns: dict, order: list[str]) -> pd.DataFrame:
    import pandas as pd

    df = pd.DataFrame(columns)
    df = df.reindex([o for o in order if o in df.index])
    df.index.name = "observer_input"
    return df


def records(df: pd.DataFrame) -> list[dict]:
    """The rows of ``df`` as JSON-ready dicts (NaN and infinities as null)."""
    from smartbeam_cli._json import finite_or_none

    return [{k: finite_or_none(v) if isinstance(v, float) else v for k, v in row.items()}
            for row in df.to_dict(orient="records")]


def table_json(df: pd.DataFrame) -> str:
    """A table as ``{row: {column: value}}`` JSON, nulls for empty cells."""
    import pandas as pd

    data = {str(row): {str(c): (None if pd.isna(v) else float(v)) for c, v in vals.items()}
            for row, vals in df.to_dict(orient="index").items()}
    return to_json(data)
