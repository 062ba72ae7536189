"""The shipped baselines (scenarios/baselines/): the paper's experiment, weights set by rule."""

from pathlib import Path

import numpy as np
import pytest

from smartbeam_cli.experiment import build, describe, run
from smartbeam_cli.scenario import load_scenario

from .conftest import SCENARIOS
from .doc_claims import assert_shows, sci

BASELINES = sorted((SCENARIOS / "baselines").glob("*.yaml"))
PAPER_FUSED = SCENARIOS / "paper" / "hosm_fused.yaml"


def test_the_four_baselines_of_the_issue_are_shipped():
    kinds = {(s.observer.kind, getattr(s.observer, "measurement", "fused"), s.controller.kind)
             for s in map(load_scenario, BASELINES)}
    assert kinds == {("kalman", "fused", "dsmc"), ("kalman", "vector", "dsmc"),
                     ("kalman", "fused", "lqr"), ("hosm", "fused", "lqr")}


@pytest.mark.parametrize("path", BASELINES, ids=lambda p: Path(p).stem)
def test_a_baseline_is_the_papers_experiment_but_for_its_blocks(path):
    paper, own = load_scenario(PAPER_FUSED), load_scenario(path)
    for key in ("seed", "plant", "sensors", "fusion", "excitation"):
        assert getattr(own, key) == getattr(paper, key), key
    if own.observer.kind == "hosm":
        assert own.observer == paper.observer
    if own.controller.kind == "dsmc":
        assert own.controller == paper.controller


def test_kalman_process_variance_follows_its_rule():
    # auto: the drive's mean power; two 0.4 V sines have A^2 / 2 = 0.08 V^2.
    exp = build(load_scenario(SCENARIOS / "baselines" / "lqg_fused.yaml"))
    report = describe(exp)["observer"]
    assert report["process_variance"] == pytest.approx(0.4**2 / 2, rel=1e-3)
    assert report["process_variance"] == pytest.approx(np.mean(exp.disturbance**2), rel=1e-12)


def test_lqr_weight_follows_brysons_rule():
    # r = (y_max / u_max)^2 relative to q_output = 1: the open loop's peak output and the
    # peak control of the paper's HOSM + DSMC on fused data, to the 3 digits shipped.
    _, paper = run(build(load_scenario(PAPER_FUSED)), engine="reference")
    rule = (paper["open_loop_max_abs_output"] / paper["max_abs_control"]) ** 2
    for name in ("lqg_fused", "hosm_lqr"):
        spec = load_scenario(SCENARIOS / "baselines" / f"{name}.yaml").controller
        assert spec.q_output == 1.0 and spec.q_state == 0.0
        assert spec.r == pytest.approx(rule, rel=2e-3)
    assert_shows("docs/scenario-format.md", f"(y_max / u_max)^2 = {sci(rule, 3)} from the open")
