"""Fuzzing the scenario loader through the CLI: exit 0, or exit 2 with one line; never a crash."""

import copy
import os
import tempfile
from pathlib import Path

import yaml
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from smartbeam_cli.cli import app
from tests.conftest import SCENARIOS

#: CI runs the counts below; SMARTBEAM_FUZZ_SCALE=20 runs twenty times as many locally.
SCALE = float(os.environ.get("SMARTBEAM_FUZZ_SCALE", "1"))
BASE = yaml.safe_load((SCENARIOS / "fused_hosm.yaml").read_text())
runner = CliRunner()

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-10**12, 10**12),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
)
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=10)


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


PATHS = [p for p in _paths(BASE) if p]


@st.composite
def mutated(draw):
    raw = copy.deepcopy(BASE)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(PATHS))
        node = raw
        try:
            for part in path[:-1]:
                node = node[part]
            action = draw(st.sampled_from(["replace", "delete", "add"]))
            if action == "replace":
                node[path[-1]] = draw(values)
            elif action == "delete":
                del node[path[-1]]
            elif isinstance(node, dict):
                node[draw(st.text(min_size=1, max_size=8))] = draw(values)
        except (KeyError, IndexError, TypeError):
            pass  # an earlier mutation removed or retyped this path
    return yaml.safe_dump(raw).encode()


documents = st.one_of(mutated(), st.binary(max_size=200),
                      st.text(max_size=200).map(lambda t: t.encode("utf-8")))


def check_cli(tmp_path, data, command, *extra):
    path = tmp_path / "fuzz.yaml"
    path.write_bytes(data)
    res = runner.invoke(app, [command, str(path), *extra], env={"COLUMNS": "120"})
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert res.exit_code in (0, 2), (res.exit_code, res.output)
    if res.exit_code == 2:
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert "Traceback" not in res.output
    return res


def short_enough(data: bytes) -> bool:
    """Keep `run` examples quick: at most 100 s of excitation (1e4 samples at 10 ms)."""
    try:
        raw = yaml.safe_load(data)
        total = sum(float(seg["duration"]) for seg in raw["excitation"])
        tau = float(raw["plant"]["tau"])
    except Exception:  # malformed in some other way: it fails fast
        return True
    return not (total > 100 or (tau > 0 and total / tau > 20_000))


@settings(max_examples=int(150 * SCALE), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=documents)
def test_validate_never_crashes(tmp_path, data):
    check_cli(tmp_path, data, "validate")


@settings(max_examples=int(60 * SCALE), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=mutated())
def test_design_never_crashes(tmp_path, data):
    check_cli(tmp_path, data, "design")


@settings(max_examples=int(40 * SCALE), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=mutated())
def test_run_never_crashes(tmp_path, data):
    assume(short_enough(data))
    out = Path(tempfile.mkdtemp(dir=tmp_path)) / "out"  # tmp_path is shared by examples
    res = check_cli(tmp_path, data, "run", "--out", str(out))
    if res.exit_code == 2:  # a failed run writes nothing
        assert not out.exists() or not any(out.iterdir())


def test_control_characters_in_keys_stay_on_one_line(tmp_path):
    # Found by the fuzzer: a YAML key "\x1e" split the message into two lines.
    data = b'"\\x1E": null\n"a\\nb": 1\n' + (SCENARIOS / "fused_hosm.yaml").read_bytes()
    check_cli(tmp_path, data, "validate")
    res = runner.invoke(app, ["validate", str(tmp_path / "fuzz.yaml")])
    assert "\\x1e" in res.stderr and "a\\nb" in res.stderr
