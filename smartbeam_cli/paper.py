"""The paper's printed values, for comparison only (never used to compute anything)."""

from __future__ import annotations

from functools import cache
from importlib import resources

import yaml


@cache
def paper_values() -> dict:
    """The transcription in ``smartbeam_cli/data/paper_values.yaml`` (with section numbers)."""
    text = resources.files("smartbeam_cli").joinpath("data/paper_values.yaml").read_text(
        encoding="utf-8")
    return yaml.safe_load(text)


def printed_cell(table: str, observer: str, observer_input: str, metric: str) -> float:
    """One printed cell of Tables 3-5; ``observer`` is ``hosm`` or ``luenberger``."""
    values = paper_values()
    if table == "table3":
        return float(values["table3"][observer][observer_input][metric])
    return float(values[table][observer_input][metric])
