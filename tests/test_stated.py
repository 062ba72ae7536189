"""The paper's six cases at the covariances it states (scenarios/paper/stated/).

Each file must be its calibrated twin in scenarios/paper/ with only the name and the
sensor variances changed, and those variances must be the paper's (Section 4, as
transcribed in smartbeam_cli/data/paper_values.yaml).
"""

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from smartbeam_cli.cli import app
from smartbeam_cli.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper"
STATED = sorted((PAPER / "stated").glob("*.yaml"))
PRINTED = yaml.safe_load((ROOT / "smartbeam_cli" / "data" / "paper_values.yaml").read_text())


def test_there_is_a_stated_twin_of_every_case():
    assert [p.name for p in STATED] == sorted(p.name for p in PAPER.glob("*.yaml"))
    assert len(STATED) == 6


@pytest.mark.parametrize("path", STATED, ids=lambda p: p.stem)
def test_a_stated_case_differs_from_its_twin_only_in_name_and_noise(path):
    stated, twin = load_scenario(path), load_scenario(PAPER / path.name)
    assert [s.variance for s in stated.sensors] == PRINTED["sensor_variances"]
    assert stated.name == twin.name + "_stated"
    a = stated.model_dump(exclude={"name", "sensors"})
    b = twin.model_dump(exclude={"name", "sensors"})
    assert a == b
    assert [s.name for s in stated.sensors] == [s.name for s in twin.sensors]


def test_compare_lays_out_the_tables_as_printed(tmp_path):
    r = CliRunner().invoke(app, ["compare", *map(str, STATED), "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    docs = [json.loads(p.read_text()) for p in tmp_path.glob("*/metrics.json")]
    assert len(docs) == 6
    # Noise-dominated, as the reproduction reports: every case vibrates more than the
    # open loop at the stated covariances.
    assert all(d["metrics"]["attenuation_db"] < 0 for d in docs)
