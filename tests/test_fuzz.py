"""Fuzzing the scenario loader through the CLI: exit 0, or exit 2 with one error; never a crash."""

import copy
import os
import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from smartbeam_cli.cli import app
from tests.conftest import SCENARIOS, is_one_error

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


def fuzzed(examples: int):
    """Hypothesis settings of every fuzz test here: ``examples`` x SCALE, no deadline."""
    return settings(max_examples=int(examples * SCALE), deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


documents = st.one_of(mutated(), st.binary(max_size=200),
                      st.text(max_size=200).map(lambda t: t.encode("utf-8")))


def check_cli(tmp_path, data, command, *extra):
    path = tmp_path / "fuzz.yaml"
    path.write_bytes(data)
    res = runner.invoke(app, [command, str(path), *extra], env={"COLUMNS": "120"})
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert res.exit_code in (0, 2), (res.exit_code, res.output)
    if res.exit_code == 2:
        assert is_one_error(res.stderr), res.stderr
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


def _validate(tmp_path, data):
    check_cli(tmp_path, data, "validate")


# The three longest fuzz tests run a third of their examples in the default run and all
# of them in the extended one (the same derandomised stream: CI sets CI, and Hypothesis's
# CI profile derandomises).
test_validate_never_crashes = fuzzed(50)(given(data=documents)(_validate))
test_validate_never_crashes_at_length = pytest.mark.extended(
    fuzzed(150)(given(data=documents)(_validate)))


@fuzzed(60)
@given(data=mutated())
def test_design_never_crashes(tmp_path, data):
    check_cli(tmp_path, data, "design")


@fuzzed(40)
@given(data=mutated())
def test_run_never_crashes(tmp_path, data):
    assume(short_enough(data))
    out = Path(tempfile.mkdtemp(dir=tmp_path)) / "out"  # tmp_path is shared by examples
    res = check_cli(tmp_path, data, "run", "--out", str(out))
    if res.exit_code in (1, 2):  # a failed run or bad input writes nothing
        assert not out.exists() or not any(out.iterdir())


def test_control_characters_in_keys_stay_on_one_line(tmp_path):
    # Found by the fuzzer: a YAML key "\x1e" split the message into two lines.
    data = b'"\\x1E": null\n"a\\nb": 1\n' + (SCENARIOS / "fused_hosm.yaml").read_bytes()
    check_cli(tmp_path, data, "validate")
    res = runner.invoke(app, ["validate", str(tmp_path / "fuzz.yaml")])
    assert "\\x1e" in res.stderr and "a\\nb" in res.stderr


# --------------------------------------------------------------------------- hostile text
# Issue 12's classes, generated: control bytes, duplicated lines (keys given twice), deep
# nesting, binary tags, extreme numbers and booleans, every excitation kind with random
# parameters, random --set overrides and option values.

BASE_TEXT = (SCENARIOS / "fused_hosm.yaml").read_text()
LINES = BASE_TEXT.splitlines(keepends=True)
extreme = st.sampled_from(["1e308", "-1e308", "5e-324", "1e12", "1.0000001e12", ".nan", ".inf",
                           "-.inf", "true", "false", "null", "~", "0x10", "1_000", "'1e-3'",
                           "18446744073709551616", "-1", "[]", "{}", "!!binary aGk="])


@st.composite
def hostile_text(draw):
    lines = list(LINES)
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        action = draw(st.sampled_from(["control", "duplicate", "deep", "number", "tag"]))
        if action == "control":
            ch = chr(draw(st.sampled_from([0, 1, 7, 8, 11, 12, 27, 127, 0x85, 0xFEFF])))
            pos = draw(st.integers(0, len(lines[i])))
            lines[i] = lines[i][:pos] + ch + lines[i][pos:]
        elif action == "duplicate":
            lines.insert(i, lines[i])
        elif action == "deep":
            depth = draw(st.sampled_from([31, 33, 200, 3000]))
            lines.append("description: " + "[" * depth + "]" * depth + "\n")
        elif action == "number" and ":" in lines[i]:
            key, _, _ = lines[i].partition(":")
            lines[i] = f"{key}: {draw(extreme)}\n"
        elif action == "tag" and ":" in lines[i]:
            key, _, rest = lines[i].partition(":")
            lines[i] = f"{key}: !!binary {rest.strip() or 'aGk='}\n"
    return "".join(lines).encode("utf-8", "surrogatepass")


finite = st.floats(-1e3, 1e3, allow_nan=False)
segments = st.one_of(
    st.fixed_dictionaries({"kind": st.just("chirp"), "f0": finite, "f1": finite,
                           "amplitude": finite, "duration": st.floats(-1, 5),
                           "method": st.sampled_from(["linear", "logarithmic", "cubic"])}),
    st.fixed_dictionaries({"kind": st.just("random"), "rms": finite,
                           "band": st.lists(finite, min_size=0, max_size=3),
                           "duration": st.floats(-1, 5)},
                          optional={"seed": st.one_of(st.integers(-5, 2**65), finite)}),
    st.fixed_dictionaries({"kind": st.just("impulse"), "amplitude": finite},
                          optional={"duration": finite}),
    st.fixed_dictionaries({"kind": st.just("step"), "amplitude": finite,
                           "duration": st.floats(-1, 5)}),
    st.fixed_dictionaries({"kind": st.just("file"), "path": st.sampled_from(
        ["nope.csv", "", "/dev/zero", ".", "~/x.csv", "fuzz.yaml"]),
        "column": st.text(max_size=3), "time_column": st.text(max_size=3)}),
    values,
)


@st.composite
def with_segments(draw):
    raw = copy.deepcopy(BASE)
    raw["excitation"] = draw(st.lists(segments, min_size=0, max_size=3))
    return yaml.safe_dump(raw).encode()


hostile = st.one_of(hostile_text(), with_segments())
test_hostile_files_never_crash = fuzzed(35)(given(data=hostile)(_validate))
test_hostile_files_never_crash_at_length = pytest.mark.extended(
    fuzzed(100)(given(data=hostile)(_validate)))


@fuzzed(30)
@given(data=with_segments())
def test_runs_of_random_segments_never_crash(tmp_path, data):
    out = Path(tempfile.mkdtemp(dir=tmp_path)) / "out"
    res = check_cli(tmp_path, data, "run", "--out", str(out))
    if res.exit_code == 2:
        assert not out.exists() or not any(out.iterdir())


override = st.tuples(st.sampled_from([".".join(map(str, p)) for p in PATHS] + ["name", "x.y"]),
                     st.one_of(extreme, st.text(max_size=8))).map(lambda kv: f"{kv[0]}={kv[1]}")


overrides_and_seeds = {
    "items": st.lists(override, min_size=1, max_size=3),
    "seed": st.one_of(st.none(), st.sampled_from(["-1", "1.5", "1e400", "x", "", "2**64",
                                                  "18446744073709551616", "0"]))}


def _overrides_and_options(tmp_path, items, seed):
    path = tmp_path / "fuzz.yaml"
    path.write_text(BASE_TEXT)
    args = ["validate", str(path)]
    for item in items:
        args += ["--set", item]
    res = runner.invoke(app, args, env={"COLUMNS": "120"})
    assert res.exit_code in (0, 2) and "Traceback" not in res.output, res.output
    if res.exit_code == 2:
        assert is_one_error(res.stderr), res.stderr
    if seed is not None:
        out = Path(tempfile.mkdtemp(dir=tmp_path)) / "out"  # tmp_path is shared by examples
        res = runner.invoke(app, ["run", str(path), "--out", str(out), "--seed", seed, "--json"])
        assert res.exit_code in (0, 2) and "Traceback" not in res.output, res.output
        if res.exit_code == 2:
            assert is_one_error(res.stderr) and not out.exists()


test_overrides_and_option_values_never_crash = fuzzed(20)(
    given(**overrides_and_seeds)(_overrides_and_options))
test_overrides_and_option_values_never_crash_at_length = pytest.mark.extended(
    fuzzed(60)(given(**overrides_and_seeds)(_overrides_and_options)))


# The API and the --set/--grid value parsers (issue 24): Unicode digits, nesting, aliases.
odd_text = st.one_of(
    st.text(alphabet=st.sampled_from("0123456789.-+e:,[]{}&*!²³٣١_ \n"), max_size=24),
    st.text(max_size=16))


@settings(max_examples=int(60 * SCALE), deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(key=st.sampled_from(["observer.lam", "sensors.0.variance", "plant.x0.1",
                            "excitation.0.amplitude", "observer.poles"]), text=odd_text)
def test_set_and_grid_values_never_raise_a_raw_exception(key, text):
    import smartbeam_cli.api as sb
    from smartbeam_cli.errors import SmartbeamError
    from smartbeam_cli.sweep import parse_grid

    try:
        sb.load(SCENARIOS / "fused_hosm.yaml", overrides=[f"{key}={text}"])
    except SmartbeamError as exc:
        assert "\n" not in exc.one_line()
    try:
        parse_grid(f"{key}={text}")
    except SmartbeamError as exc:
        assert "\n" not in exc.one_line()


@settings(max_examples=int(60 * SCALE), deadline=None)
@given(seed=st.one_of(st.integers(-2**70, 2**70), st.floats(), st.text(max_size=5),
                      st.booleans(), st.none(), st.lists(st.integers(), max_size=2)),
       overrides=st.one_of(st.none(), st.text(max_size=8), st.integers(),
                           st.lists(st.one_of(st.text(max_size=8), st.integers()), max_size=2)))
def test_api_arguments_never_raise_a_raw_exception(seed, overrides):
    import smartbeam_cli.api as sb
    from smartbeam_cli.errors import SmartbeamError

    try:
        sb._seed(seed)
    except SmartbeamError:
        pass
    try:
        sb.load(SCENARIOS / "fused_hosm.yaml", overrides=overrides)
    except SmartbeamError as exc:
        assert "\n" not in exc.one_line()
