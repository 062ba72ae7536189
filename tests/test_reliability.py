"""Issue 24's silent wrong results: each is now refused or said (one line each)."""

import json

import pytest
import yaml
from typer.testing import CliRunner

from smartbeam_cli.cli import app

from .conftest import SCENARIOS

MAIN = SCENARIOS / "fused_hosm.yaml"
runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args], env={"COLUMNS": "200"})


def drive_scenario(tmp_path, values):
    (tmp_path / "drive.csv").write_text("t,v\n" + "".join(f"{i * 0.5},{v}\n"
                                                           for i, v in enumerate(values)))
    raw = yaml.safe_load(MAIN.read_text())
    raw["excitation"] = [{"kind": "file", "path": "drive.csv", "column": "v",
                          "time_column": "t"}]
    (tmp_path / "case.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    return tmp_path / "case.yaml"


def test_sweep_resume_refuses_a_journal_made_with_another_drive_file(tmp_path, monkeypatch):
    import smartbeam_cli.sweep as sweep

    case = drive_scenario(tmp_path, [0, 0.1, -0.1, 0.05, 0])
    out = tmp_path / "sw"
    args = ["sweep", case, "--grid", "observer.lam=10,14,18", "--seeds", "2", "--out", out]
    real, calls = sweep._Journal.save, []

    def save_then_stop(self, task, frame):
        real(self, task, frame)
        calls.append(task)
        raise KeyboardInterrupt  # the first task is journaled, then Ctrl-C

    monkeypatch.setattr(sweep, "_tasks", lambda plan: [[i] for i in range(len(plan.points))])
    monkeypatch.setattr(sweep._Journal, "save", save_then_stop)
    assert invoke(*args).exit_code == 130
    monkeypatch.setattr(sweep._Journal, "save", real)
    drive_scenario(tmp_path, [0, 0.2, -0.2, 0.05, 0])  # the drive file changed
    res = invoke(*args, "--resume")
    assert res.exit_code == 2 and "drive-file content" in res.stderr, res.output
    assert len(res.stderr.strip().splitlines()) == 1
    assert not (out / "sweep.csv").exists()
    drive_scenario(tmp_path, [0, 0.1, -0.1, 0.05, 0])  # back as it was: resumes
    assert invoke(*args, "--resume").exit_code == 0


def test_run_from_refuses_a_provenance_whose_run_sha256_was_removed(tmp_path):
    assert invoke("run", MAIN, "--out", tmp_path).exit_code == 0
    doc_path = tmp_path / "fused_hosm" / "metrics.json"
    doc = json.loads(doc_path.read_text())
    del doc["provenance"]["run_sha256"]
    doc["provenance"]["seed"] = 12345
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps(doc))
    res = invoke("run", "--from", edited, "--out", tmp_path / "again")
    assert res.exit_code == 2 and "no run_sha256" in res.stderr, res.output
    assert not (tmp_path / "again").exists()
    forced = invoke("run", "--from", edited, "--out", tmp_path / "again", "--force")
    assert forced.exit_code == 0, forced.output


def test_a_fault_after_the_end_and_a_delay_longer_than_the_run_are_said(tmp_path):
    res = invoke("run", MAIN, "--out", tmp_path, "--set",
                 "sensors.0.faults=[{kind: bias, start: 1000, duration: 1, value: 0.1}]")
    assert res.exit_code == 0, res.output
    assert "sensors.0.faults.0: starts at 1000 s, at or after the run's end" in res.stderr
    res = invoke("run", MAIN, "--out", tmp_path, "--set", "excitation.0.duration=1",
                 "--set", "excitation.1.duration=1", "--set", "loop.delay=500")
    assert res.exit_code == 0, res.output
    assert "loop.delay: 500 samples is as long as the run" in res.stderr
    quiet = invoke("run", MAIN, "--out", tmp_path, "--set", "loop.delay=1")
    assert "loop.delay" not in quiet.stderr


def test_yaml_merge_keys_are_read_and_sets_and_list_keys_refused(tmp_path):
    text = MAIN.read_text()
    merged = text.replace("sensors:", "x-common: &noise {variance: 0.001}\nsensors:", 1)
    (tmp_path / "m.yaml").write_text(merged)
    raw = yaml.safe_load(merged)
    assert "x-common" in raw  # an unknown key: validate says so, not "malformed YAML"
    res = invoke("validate", tmp_path / "m.yaml")
    assert "malformed YAML" not in res.output
    from smartbeam_cli.scenario import parse_yaml

    assert parse_yaml("a: &b {x: 1, y: 2}\nc: {<<: *b, y: 3}\n", "t")["c"] == {"x": 1, "y": 3}
    for bad, words in (("plant:\n  x0: !!set {1, 2}\n", "a YAML set (!!set) has no order"),
                       ("? [1, 2]\n: 3\n", "a list or a mapping cannot be a key")):
        (tmp_path / "b.yaml").write_text(bad)
        res = invoke("validate", tmp_path / "b.yaml")
        assert res.exit_code == 2 and words in res.stderr, res.output
        assert "Traceback" not in res.output and len(res.stderr.strip().splitlines()) == 1


def test_unicode_digits_deep_nesting_and_alias_bombs_in_set_and_grid_are_one_line(tmp_path):
    bomb = "&a [1,1,1,1,1,1,1,1,1]" + "".join(
        f", &{chr(98 + i)} [*{chr(97 + i)},*{chr(97 + i)},*{chr(97 + i)},*{chr(97 + i)}]"
        for i in range(12))
    cases = [
        ("run", "--set", "sensors.0²=1", "list index"),
        ("run", "--set", "sensors.٣.variance=1", "list index"),
        ("sweep", "--grid", "observer.lam=1:2:³", "whole number"),
        ("sweep", "--grid", "observer.lam=" + "[" * 200 + "1" + "]" * 200, "nested"),
        ("sweep", "--grid", f"observer.poles=[{bomb}]", "values"),
    ]
    for command, option, value, words in cases:
        extra = ["--seeds", "2"] if command == "sweep" else []
        res = invoke(command, MAIN, option, value, "--out", tmp_path / "o", *extra)
        assert res.exit_code == 2, (value[:40], res.output[-500:])
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and words in lines[0], (value[:40], lines)
        assert "Traceback" not in res.output and not (tmp_path / "o").exists()


def test_a_drive_file_spanning_1e308_s_and_a_tiny_fmin_are_one_line(tmp_path):
    (tmp_path / "drive.csv").write_text("t,v\n0,0\n1e308,1\n")
    raw = yaml.safe_load(MAIN.read_text())
    raw["excitation"] = [{"kind": "file", "path": "drive.csv", "column": "v",
                          "time_column": "t"}]
    (tmp_path / "case.yaml").write_text(yaml.safe_dump(raw))
    res = invoke("run", tmp_path / "case.yaml", "--out", tmp_path / "o")
    assert res.exit_code == 2 and "spans 1e+308 s" in res.stderr, res.output
    assert len(res.stderr.strip().splitlines()) == 1
    # With a duration, the file's start is used: a long recording is not an error.
    raw["excitation"][0]["duration"] = 2.0
    (tmp_path / "drive.csv").write_text("t,v\n0,0\n3,1\n1e308,1\n")
    (tmp_path / "case.yaml").write_text(yaml.safe_dump(raw))
    assert invoke("validate", tmp_path / "case.yaml").exit_code == 0
    res = invoke("frf", MAIN, "--fmin", "1e-300", "--out", tmp_path / "f")
    assert res.exit_code == 2 and "needs runs of 1e+303 samples" in res.stderr, res.output
    assert len(res.stderr) < 300


def test_clear_messages_for_a_defaulted_list_and_a_misshapen_q(tmp_path):
    cases = [
        (["--set", "plant.damping.1=0.1"], "plant.damping: is not given in the scenario (its "
         "default applies), so plant.damping.1 has no list to index"),
        (["--set", "observer={kind: kalman, Q: [[1,0,0],[0,1,0],[0,0,1],[0,0,0]]}"],
         "Q must be 4 x 4, got 4 x 3"),
        (["--set", "observer={kind: kalman, Q: [[1,0,0,0],[0,1],[0,0,1,0],[0,0,0,1]]}"],
         "Q must be 4 x 4, got 4 rows of 2, 4 entries"),
    ]
    for args, words in cases:
        res = invoke("run", MAIN, *args, "--out", tmp_path / "o")
        assert res.exit_code == 2 and words in res.stderr, res.output
        assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


def test_an_interrupt_inside_a_callback_from_c_is_not_lost():
    """CI caught it: Ctrl-C landing in llvmlite's ctypes callback while numba loaded its
    code printed "Exception ignored on calling ctypes callback function" with a traceback,
    and the run went on to exit 0. Here a command's ctypes callback gets the SIGINT; the
    entry point must deliver it again: one line, exit 130, within the command's next
    steps."""
    import subprocess
    import sys

    code = ("import ctypes, os, signal, time\n"
            "import smartbeam_cli.cli as cli\n"
            "CALLBACK = ctypes.CFUNCTYPE(None)\n"
            "def inside():\n"
            "    os.kill(os.getpid(), signal.SIGINT)\n"
            "    time.sleep(0.2)\n"
            "def command():\n"
            "    CALLBACK(inside)()\n"
            "    for _ in range(100):\n"
            "        time.sleep(0.05)\n"
            "    print('went on')\n"
            "cli.main = command\n"
            "from smartbeam_cli._entry import main\n"
            "main()\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 130, (res.stdout, res.stderr)
    assert res.stderr == "interrupted (no result was left half-written)\n"
    assert "went on" not in res.stdout


def test_an_interrupt_that_an_import_turns_into_importerror_is_still_an_interrupt():
    """CI caught it: Ctrl-C landing inside numba's import came out as "ImportError:
    numba._devicearray failed to import", a traceback and exit 1. Here the command gets the
    SIGINT and raises that ImportError; the entry point must still say one line, exit 130.
    An ImportError with no interrupt behind it stays an error (traceback, exit 1)."""
    import subprocess
    import sys

    code = ("import os, signal, time\n"
            "import smartbeam_cli.cli as cli\n"
            "def command():\n"
            "    try:\n"
            "        if {kill}:\n"
            "            os.kill(os.getpid(), signal.SIGINT)\n"
            "        time.sleep(0.5)\n"
            "    except KeyboardInterrupt:\n"
            "        pass\n"
            "    raise ImportError('numba._devicearray failed to import')\n"
            "cli.main = command\n"
            "from smartbeam_cli._entry import main\n"
            "main()\n")
    hit = subprocess.run([sys.executable, "-c", code.format(kill=True)], capture_output=True,
                         text=True, timeout=60)
    assert hit.returncode == 130, hit.stderr
    assert hit.stderr == "interrupted (no result was left half-written)\n"
    plain = subprocess.run([sys.executable, "-c", code.format(kill=False)],
                           capture_output=True, text=True, timeout=60)
    assert plain.returncode == 1 and "ImportError" in plain.stderr


def test_one_sigint_at_any_moment_of_run_is_exit_130_and_one_line(tmp_path):
    """From the CLI's imports to the written result: 130 and one line, or 0 where the run
    had finished; never a traceback, never a lost interrupt. (Before any code of ours
    runs, Python's own start-up, ~20 ms on a quiet machine, prints its traceback.)"""
    import os
    import signal
    import subprocess
    import sys
    import time

    code = "from smartbeam_cli._entry import main; import sys; sys.argv[0] = 'smartbeam'; main()"
    seen = set()
    for delay in (0.3, 0.8, 1.5):
        proc = subprocess.Popen([sys.executable, "-c", code, "run", str(MAIN), "--out",
                                 str(tmp_path / "o"), "--set", "excitation.0.duration=300"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "COLUMNS": "200"})
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=30)
        assert time.monotonic() - t0 < 2.0  # one SIGINT ends it within 2 s
        assert proc.returncode in (0, 130) and "Traceback" not in err, (delay, err[-500:])
        if proc.returncode == 130:
            assert err.strip().splitlines() == ["interrupted (no result was left "
                                                "half-written)"], (delay, err)
        seen.add(proc.returncode)
    assert 130 in seen


def test_a_full_stdout_says_the_command_ran_and_a_misplaced_key_of_a_fault_is_named(tmp_path):
    import subprocess
    import sys

    code = "from smartbeam_cli._entry import main; import sys; sys.argv[0] = 'smartbeam'; main()"
    with open("/dev/full", "w") as full:
        proc = subprocess.run([sys.executable, "-c", code, "run", str(MAIN), "--out",
                               str(tmp_path)], stdout=full, stderr=subprocess.PIPE, text=True)
    assert proc.returncode == 1, proc.stderr  # not 2: that is bad input, nothing written
    assert "the command ran" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert (tmp_path / "fused_hosm" / "metrics.json").is_file()
    res = invoke("run", MAIN, "--out", tmp_path / "o", "--set",
                 "sensors.0.faults=[{kind: bias, start: 1, duration: 1, value: 0.1, rate: 2}]")
    assert res.exit_code == 2 and "'rate' belongs to other kinds" in res.stderr, res.output


def test_models_design_errors_name_the_file():
    spill = SCENARIOS / "physical" / "spillover_lqg.yaml"
    res = invoke("model", spill, "--set", "plant.beam={length: 0.01}")
    assert res.exit_code == 2, res.output
    assert res.stderr.startswith(f"error: {spill}: plant.patches.0.position: must lie on")


COMMANDS = {
    "compare": ["compare", *map(str, sorted((SCENARIOS / "paper").glob("*.yaml")))],
    "sweep": ["sweep", str(MAIN), "--grid", "observer.lam=8:20:40", "--seeds", "20"],
    "frf": ["frf", str(MAIN), "--points", "30"],
    "reproduce": ["reproduce", "--seeds", "4", "--noise-seeds", "2", "--amplitude-seeds", "0",
                  "--no-frf", "--no-figures"],
    "tune": ["tune", str(MAIN), "--param", "observer.lam=5:40", "--objective", "output_ise",
             "--seeds", "2", "--trials", "200", "--batch", "2"],
    "design": ["design", str(MAIN)],
    "model": ["model", str(SCENARIOS / "physical" / "spillover_lqg.yaml")],
}


@pytest.mark.extended
@pytest.mark.parametrize("name", COMMANDS)
@pytest.mark.parametrize("delay", [0.4, 1.5])
def test_one_sigint_ends_every_command_with_130_and_one_line(tmp_path, name, delay):
    import os
    import signal
    import subprocess
    import sys
    import time

    code = "from smartbeam_cli._entry import main; import sys; sys.argv[0] = 'smartbeam'; main()"
    out = [] if name in ("design", "model") else ["--out", str(tmp_path / "o")]
    proc = subprocess.Popen([sys.executable, "-c", code, *COMMANDS[name], *out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=SCENARIOS.parent, env={**os.environ, "COLUMNS": "200"})
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=60)
    assert time.monotonic() - t0 < 2.0, name
    assert proc.returncode in (0, 130) and "Traceback" not in err, (name, err[-600:])
    if proc.returncode == 130:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("interrupted"), (name, lines)
