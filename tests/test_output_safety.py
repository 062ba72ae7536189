"""No command may remove or damage a result it did not just make.

Covers: result names that are not one safe path component, ``--out`` folders holding a
user's own files, tables never replaced by a partial set, sweep journals that are
damaged or foreign, concurrent writers of one folder with a reader polling it, and a
writer killed (SIGKILL) at every stage of a folder swap, during ``compare`` and during
``reproduce``.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from smartbeam_cli import atomic
from smartbeam_cli.atomic import MANIFEST, STAGE_MARK, STAGING_PREFIX, write_folder_atomically
from smartbeam_cli.cli import app
from smartbeam_cli.errors import SmartbeamError
from tests.conftest import ROOT, SCENARIOS

runner = CliRunner()
MAIN = SCENARIOS / "fused_hosm.yaml"
PAPER = sorted((SCENARIOS / "paper").glob("*.yaml"))


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args], env={"COLUMNS": "120"})


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` but staging entries (relative path -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file() and STAGING_PREFIX not in str(p)}


def snapshot_all(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder``, staging entries included (relative path -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob(f"{STAGING_PREFIX}*"))


@pytest.fixture()
def results(tmp_path):
    """A results folder holding a complete earlier result and a user's own file."""
    out = tmp_path / "results"
    assert invoke("run", MAIN, "--out", out).exit_code == 0
    (out / "notes.txt").write_text("my notes")
    return out


# --------------------------------------------------------------------------- names

BAD_NAMES = [".", "..", "", "a/b", "../escape", "/abs", "a\\b", "x\ny", "tab\tname",
             ".hidden", "-rf", "n" * 101, "sp ace", "caf\u00e9"]


@pytest.mark.parametrize("name", BAD_NAMES, ids=repr)
def test_a_name_that_is_not_one_safe_path_component_is_refused(results, name):
    before = snapshot(results.parent)
    res = invoke("run", MAIN, "--out", results, "--set", f"name={json.dumps(name)}")
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "name" in lines[0] and "Traceback" not in res.output
    assert snapshot(results.parent) == before


def test_the_longest_allowed_name_runs(tmp_path):
    res = invoke("run", MAIN, "--out", tmp_path, "--set", f"name={'n' * 100}")
    assert res.exit_code == 0, res.output
    assert (tmp_path / ("n" * 100) / "metrics.json").is_file()


# --------------------------------------------------------------------------- foreign folders


def test_run_never_replaces_a_folder_holding_a_users_files(tmp_path):
    mine = tmp_path / "fused_hosm"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    (mine / "metrics.json").write_text("{}")
    before = snapshot(tmp_path)
    res = invoke("run", MAIN, "--out", tmp_path)
    assert res.exit_code == 2
    assert "thesis.tex" in res.stderr and "refusing to replace it" in res.stderr
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []


def test_reproduce_refuses_the_current_folder_before_any_work(tmp_path, monkeypatch):
    (tmp_path / "keep.py").write_text("print('mine')")
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path)
    res = invoke("reproduce", "--out", ".", "--scenarios", SCENARIOS / "paper",
                 "--open-loop", SCENARIOS / "open_loop.yaml", "--seeds", "2",
                 "--noise-seeds", "2", "--no-figures")
    assert res.exit_code == 2 and "refusing to replace it" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert snapshot(tmp_path) == before and leftovers(tmp_path.parent) == []


def test_sweep_refuses_a_folder_holding_a_users_files(results):
    before = snapshot(results)
    res = invoke("sweep", MAIN, "--grid", "observer.lam=10,14", "--out", results)
    assert res.exit_code == 2 and "refusing to replace it" in res.stderr
    assert snapshot(results) == before


@pytest.mark.parametrize("command,folder,name", [
    (["run", MAIN], "fused_hosm", "metrics.json"),
    (["frf", MAIN, "--points", "10"], "f", "frf.json"),
    (["sweep", MAIN, "--grid", "observer.lam=10,14"], "s", "sweep.json"),
])
def test_a_users_file_with_smartbeams_name_is_never_replaced(tmp_path, command, folder, name):
    mine = tmp_path / folder
    mine.mkdir()
    (mine / name).write_text("precious")
    out = ["--out", tmp_path] if command[0] == "run" else ["--out", mine]
    res = invoke(*command, *out)
    assert res.exit_code == 2 and "may be a user's" in res.stderr, res.output
    assert (mine / name).read_text() == "precious" and leftovers(tmp_path) == []


def test_a_symbolic_link_is_never_replaced(tmp_path):
    real = tmp_path / "real"
    real.mkdir()
    (real / "metrics.json").write_text("{}")
    (tmp_path / "fused_hosm").symlink_to(real)
    res = invoke("run", MAIN, "--out", tmp_path)
    assert res.exit_code == 2 and "symbolic link" in res.stderr
    assert (real / "metrics.json").read_text() == "{}"


# ------------------------------------------------------- only what smartbeam can prove it wrote


def test_a_users_folder_named_like_a_result_file_is_never_removed(tmp_path):
    """Issue 24: a folder ``metrics.csv/`` of the user's inside a run's folder was rmtree'd."""
    assert invoke("run", MAIN, "--out", tmp_path).exit_code == 0
    mine = tmp_path / "fused_hosm" / "metrics.csv"
    (tmp_path / "fused_hosm" / "metrics.csv").unlink()
    mine.mkdir()
    (mine / "data.txt").write_text("a week of measurements")
    before = snapshot(tmp_path)
    res = invoke("run", MAIN, "--out", tmp_path)
    assert res.exit_code == 2 and "'metrics.csv'" in res.stderr, res.output
    assert len(res.stderr.strip().splitlines()) == 1
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []


def test_reproduce_never_replaces_a_folder_whose_user_files_match_its_names(tmp_path):
    """Issue 24: a user's CSV in a reproduction's --out was deleted (it matched ``*.csv``)."""
    mine = tmp_path / "paper"
    mine.mkdir()
    (mine / "measurements.csv").write_text("t,y\n0,1\n")
    (mine / "claims.json").write_text('{"realisations": 1, "claims": []}')  # smartbeam-like
    before = snapshot(tmp_path)
    res = invoke("reproduce", "--out", mine, "--seeds", "2", "--noise-seeds", "2")
    assert res.exit_code == 2 and "measurements.csv" in res.stderr, res.output
    assert "may be a user's" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("change", ["edited", "added", "unlisted"])
def test_a_result_folder_is_replaced_only_when_its_manifest_accounts_for_everything(
        tmp_path, change):
    """The manifest lists each file's SHA-256: an edited file, an added one or a folder
    from before the manifests is the user's, and the folder stays as it is."""
    target = tmp_path / "r"
    write_folder_atomically(target, {"a.csv": "1\n", "b.csv": "2\n"})
    manifest = json.loads((target / MANIFEST).read_text())
    assert set(manifest) == {"a.csv", "b.csv"}
    if change == "edited":
        (target / "a.csv").write_text("1\nmy own row\n")
    elif change == "added":
        (target / "c.csv").write_text("mine")
    else:
        (target / MANIFEST).unlink()
    before = snapshot(tmp_path)
    with pytest.raises(SmartbeamError, match="may be a user's"):
        write_folder_atomically(target, {"a.csv": "new"})
    assert snapshot(tmp_path) == before
    # Unchanged, the same folder is smartbeam's to replace.
    write_folder_atomically(tmp_path / "s", {"a.csv": "1"})
    write_folder_atomically(tmp_path / "s", {"a.csv": "2"})
    assert (tmp_path / "s" / "a.csv").read_text() == "2"


@pytest.mark.parametrize("kind", ["file", "folder", "empty-marker"])
def test_an_entry_a_user_named_like_smartbeams_staging_is_never_removed(tmp_path, kind):
    """Issue 24: any unlocked ``.smartbeam-tmp-*`` beside an output was deleted."""
    theirs = tmp_path / f"{STAGING_PREFIX}mine"
    if kind == "file":
        theirs.write_text("precious")
    else:
        theirs.mkdir()
        (theirs / "data.txt").write_text("precious")
        if kind == "empty-marker":  # a mark file with other content is not smartbeam's
            (theirs / STAGE_MARK).write_text("")
    before = snapshot_all(tmp_path)
    write_folder_atomically(tmp_path / "r", {"a.csv": "1"})
    write_folder_atomically(tmp_path / "r", {"a.csv": "2"})
    assert {k: v for k, v in snapshot_all(tmp_path).items() if not k.startswith("r/")} == before


@pytest.mark.parametrize("state", ["marked", "empty", "old-folder"])
def test_a_dead_writers_staging_folder_is_recognised_and_removed(tmp_path, state):
    """What a killed smartbeam leaves (a marked stage; an empty one, killed between
    making and marking it; an exchanged old folder with its manifest) is removed by the
    next write beside it, and never blocks a command."""
    stage = tmp_path / f"{STAGING_PREFIX}r.abc123"
    if state == "old-folder":
        write_folder_atomically(stage, {"a.csv": "old"})
    else:
        stage.mkdir()
        if state == "marked":
            (stage / STAGE_MARK).write_text(atomic._MARK_TEXT)
            (stage / "half-written.csv").write_text("1,2")
    write_folder_atomically(tmp_path / "r", {"a.csv": "1"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


def test_a_sweep_killed_as_its_journal_starts_can_be_run_again(tmp_path):
    """Issue 24: SIGKILL as a sweep stages its journal left a staging folder in the sweep's
    folder, and every later sweep there was refused."""
    out = tmp_path / "sw"
    out.mkdir()
    stage = out / f"{STAGING_PREFIX}.journal.x1y2z3"
    stage.mkdir()
    (stage / STAGE_MARK).write_text(atomic._MARK_TEXT)
    res = invoke("sweep", MAIN, "--grid", "observer.lam=10,14", "--seeds", "2", "--out", out)
    assert res.exit_code == 0, res.output
    assert leftovers(out) == [] and (out / "sweep.csv").is_file()


def test_a_failed_write_leaves_no_folder_it_made(tmp_path, monkeypatch):
    """Issue 24: a disk-full failure left the parent folders it had created."""
    import errno

    def full(path, content):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(atomic, "_write", full)
    with pytest.raises(SmartbeamError, match="No space left"):
        write_folder_atomically(tmp_path / "new" / "deeper" / "r", {"a.csv": "1"})
    with pytest.raises(SmartbeamError, match="No space left"):
        atomic.write_owned_files(tmp_path / "made" / "here", {"t.csv": "1"})
    assert list(tmp_path.iterdir()) == []


def test_compare_whose_scenarios_all_fail_keeps_the_tables(results, tmp_path):
    assert invoke("compare", *PAPER, "--out", results).exit_code == 0
    before = snapshot(results)
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [\n")
    res = invoke("compare", bad, bad, "--out", results)
    assert res.exit_code == 2 and "tables not written" in res.stderr
    assert snapshot(results) == before
    assert json.loads((results / "table4.json").read_text()) != {}


@pytest.mark.parametrize("how", ["users-own", "edited-since"])
def test_compare_never_replaces_a_table_file_it_did_not_write(tmp_path, how):
    out = tmp_path / "results"
    if how == "users-own":
        out.mkdir()
        (out / "table3.csv").write_text("my own table")
    else:
        assert invoke("compare", *PAPER, "--out", out).exit_code == 0
        with open(out / "table4.csv", "a") as fh:
            fh.write("my note\n")
    before = snapshot(out)
    res = invoke("compare", *PAPER, "--out", out)
    assert res.exit_code == 2 and "refusing to replace it" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert snapshot(out) == before  # refused before anything ran: no folder written either


# --------------------------------------------------------------------------- sweep journal


def _unfinished_sweep(tmp_path, monkeypatch):
    """A sweep of 2 tasks interrupted after its first task; returns its folder."""
    import smartbeam_cli.sweep as sweep

    monkeypatch.setattr(sweep, "RUNS_PER_TASK", 2)
    out = tmp_path / "sw"
    real = sweep._Journal.save
    calls = []

    def save_then_stop(self, task, frame):
        real(self, task, frame)
        calls.append(task)
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep._Journal, "save", save_then_stop)
    res = invoke("sweep", MAIN, "--grid", "observer.lam=10,14", "--seeds", "2", "--out", out)
    assert res.exit_code == 130 and calls == [0]
    monkeypatch.setattr(sweep._Journal, "save", real)
    return out


def _foreign_task(journal: Path):
    doc = json.loads((journal / "task-000000.json").read_text())
    doc["fingerprint"] = "0" * 64
    (journal / "task-000000.json").write_text(json.dumps(doc))


def _short_task(journal: Path):
    doc = json.loads((journal / "task-000000.json").read_text())
    doc["data"] = [column[:-1] for column in doc["data"]]
    (journal / "task-000000.json").write_text(json.dumps(doc))


def _renamed_task(journal: Path):
    (journal / "task-000000.json").rename(journal / "task-000001.json")


@pytest.mark.parametrize("damage,reason", [
    (lambda j: (j / "task-000000.json").write_bytes(
        (j / "task-000000.json").read_bytes()[:200]), "unreadable task file"),
    (_foreign_task, "another sweep or task"),
    (_short_task, "rows, not"),
    (_renamed_task, "another sweep or task"),
    (lambda j: (j / "task-9.json").write_text("x"), "not a task file of this sweep"),
    (lambda j: (j / "stray.txt").write_text("x"), "not a task file of this sweep"),
    (lambda j: (j / "manifest.json").write_text("{garbage"), "unreadable sweep manifest"),
    (lambda j: (j / "manifest.json").write_text("[1, 2]"), "not a smartbeam sweep manifest"),
    (lambda j: (j / "manifest.json").unlink(), "without a manifest"),
], ids=["truncated", "foreign", "short", "misnamed", "unknown", "stray", "garbage-manifest",
        "wrong-manifest", "no-manifest"])
def test_a_damaged_journal_is_refused_never_merged_or_discarded(tmp_path, monkeypatch, damage,
                                                                reason):
    out = _unfinished_sweep(tmp_path, monkeypatch)
    damage(out / ".journal")
    before = snapshot(out)
    res = invoke("sweep", MAIN, "--grid", "observer.lam=10,14", "--seeds", "2", "--out", out,
                 "--resume")
    assert res.exit_code == 2, res.output
    assert reason in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert snapshot(out) == before


def test_an_intact_journal_resumes(tmp_path, monkeypatch):
    out = _unfinished_sweep(tmp_path, monkeypatch)
    res = invoke("sweep", MAIN, "--grid", "observer.lam=10,14", "--seeds", "2", "--out", out,
                 "--resume")
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST, "summary.csv", "sweep.csv",
                                                     "sweep.json", "sweep.parquet"]


# --------------------------------------------------------------------------- concurrency

WRITER = textwrap.dedent("""
    import hashlib, sys
    from smartbeam_cli.atomic import write_folder_atomically
    target, who, times = sys.argv[1], sys.argv[2], int(sys.argv[3])
    for i in range(times):
        tag = f"{who}-{i}"
        body = (tag + "\\n") * 20000  # ~100 kB a file: a write takes a while
        files = {name: body for name in ("metrics.json", "metrics.csv", "timeseries.csv")}
        files["tag"] = tag
        write_folder_atomically(target, files)
""")


def _look(target: Path):
    """One look at the folder, as a careful reader makes it.

    The reader opens the folder once and reads every file relative to it, then checks
    that the folder it read is still the one at ``target``. If it is not, a writer
    replaced it during the look (and is removing it): the look is 'replaced' and a new
    look reads the new folder. Anything else than 'ok' or 'replaced' is a failure.
    """
    try:
        fd = os.open(target, os.O_RDONLY)
    except FileNotFoundError:
        return "missing", None
    try:
        kind, tags = _read_all(fd)
        try:
            same = os.stat(target).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            return "missing", None
        return (kind, tags) if same else ("replaced", None)
    finally:
        os.close(fd)


def _read_all(fd):
    names = sorted(n for n in os.listdir(fd) if n != MANIFEST)
    if names != ["metrics.csv", "metrics.json", "tag", "timeseries.csv"]:
        return "incomplete", names
    tags = set()
    for name in names:
        try:
            f = os.open(name, os.O_RDONLY, dir_fd=fd)
        except FileNotFoundError:
            return "incomplete", name
        with os.fdopen(f, encoding="utf-8") as fh:
            text = fh.read()
        lines = set(text.splitlines())
        if len(lines) != 1 or (name != "tag" and len(text) != 20000 * (len(next(iter(lines)))
                                                                        + 1)):
            return "torn", name
        tags |= lines
    return ("ok" if len(tags) == 1 else "mixed"), tags


def test_concurrent_writers_and_a_polling_reader(tmp_path):
    from smartbeam_cli import atomic

    probe = (tmp_path / "probe-a", tmp_path / "probe-b")
    for p in probe:
        p.mkdir()
    if not atomic._exchange(*probe):
        pytest.skip("this file system has no RENAME_EXCHANGE: a replaced folder is missing "
                    "between its two renames, which a polling reader may see")
    target = tmp_path / "out" / "result"
    names = ("metrics.json", "metrics.csv", "timeseries.csv")
    write_folder_atomically(target, dict.fromkeys(names, "init-0\n" * 20000) | {"tag": "init-0"})
    counts: dict[str, int] = {}
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            kind, _ = _look(target)
            counts[kind] = counts.get(kind, 0) + 1

    thread = threading.Thread(target=reader)
    thread.start()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    writers = [subprocess.Popen([sys.executable, "-c", WRITER, str(target), f"w{w}", "50"],
                                env=env, stderr=subprocess.PIPE) for w in range(4)]
    errors = [p.communicate()[1].decode() for p in writers]
    stop.set()
    thread.join()
    assert [p.returncode for p in writers] == [0, 0, 0, 0], errors
    print("looks:", counts)
    # Enough looks to have met many swaps (the counts vary with the machine's load: on a
    # clean-clone CI run 9 of 147 looks were whole and 138 saw the folder replaced under
    # them, both safe outcomes; the test is that none is missing, incomplete, mixed or torn).
    assert counts.get("ok", 0) >= 1 and sum(counts.values()) >= 50, counts
    for bad in ("missing", "incomplete", "mixed", "torn"):
        assert counts.get(bad, 0) == 0, counts
    kind, tags = _look(target)
    assert kind == "ok" and tags.pop().endswith("-49")
    assert os.listdir(target.parent) == ["result"]


# --------------------------------------------------------------------------- SIGKILL

KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys
    import smartbeam_cli.atomic as output
    target, stage = sys.argv[1], sys.argv[2]

    def die(*a, **k):
        os.kill(os.getpid(), signal.SIGKILL)

    if stage == "writing":          # half the files staged
        real = output._write
        n = [0]
        def write(path, content):
            n[0] += 1
            if n[0] == 2:
                die()
            real(path, content)
        output._write = write
    elif stage == "before-swap":    # staged, old folder still in place
        output._exchange = die
    elif stage == "after-swap":     # new folder in place, old one not yet removed
        real = output._exchange
        def exchange(a, b):
            real(a, b)
            die()
        output._exchange = exchange
    elif stage == "removing-old":   # half-way through removing the old folder
        real = output._remove
        def remove(path):
            for f in [f for f in sorted(os.listdir(path)) if f != output.STAGE_MARK][:1]:
                os.unlink(os.path.join(path, f))
            die()
        output._remove = remove
    output.write_folder_atomically(target, {n: "new\\n" for n in ("a.csv", "b.csv", "c.csv")})
""")


@pytest.mark.parametrize("stage", ["writing", "before-swap", "after-swap", "removing-old"])
def test_a_writer_killed_during_a_swap_leaves_a_whole_folder(tmp_path, stage):
    target = tmp_path / "result"
    write_folder_atomically(target, dict.fromkeys(("a.csv", "b.csv", "c.csv"), "old\n"))
    (tmp_path / "other").mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(target), stage], env=env)
    assert proc.returncode == -signal.SIGKILL
    files = snapshot(target)
    assert sorted(files) == [MANIFEST, "a.csv", "b.csv", "c.csv"]
    assert len({files[n] for n in ("a.csv", "b.csv", "c.csv")}) == 1
    expected = b"new\n" if stage in ("after-swap", "removing-old") else b"old\n"
    assert files["a.csv"] == expected
    assert leftovers(tmp_path)  # the killed writer's staging folder
    # The next write in the same parent folder removes it; nothing else is touched.
    write_folder_atomically(tmp_path / "next", {"x.csv": "x"})
    assert leftovers(tmp_path) == []
    assert sorted(os.listdir(tmp_path)) == ["next", "other", "result"]
    assert snapshot(target) == files


KILL_ON_WRITE = textwrap.dedent("""
    import os, signal, sys
    import smartbeam_cli.atomic as output
    from smartbeam_cli.cli import main
    real, n, at = output._write, [0], int(os.environ["KILL_AT_WRITE"])
    def write(path, content):
        n[0] += 1
        if n[0] == at:
            os.kill(os.getpid(), signal.SIGKILL)
        real(path, content)
    output._write = write
    sys.argv = ["smartbeam", *sys.argv[1:]]
    main()
""")


def _killed_cli(args, at, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT), KILL_AT_WRITE=str(at))
    return subprocess.run([sys.executable, "-c", KILL_ON_WRITE, *map(str, args)], env=env,
                          cwd=cwd, capture_output=True)


def test_compare_killed_while_writing_keeps_every_older_result_whole(tmp_path):
    out = tmp_path / "results"
    assert invoke("compare", *PAPER, "--out", out).exit_code == 0
    before = snapshot(out)
    # 6 scenarios x 3 files, then the tables: killed in the 4th scenario's folder, then
    # while writing the third table file.
    for at, untouched in ((11, [p.stem for p in PAPER[3:]] + ["table"]), (21, [])):
        proc = _killed_cli(["compare", *PAPER, "--out", out, "--seed", "99"], at, tmp_path)
        assert proc.returncode == -signal.SIGKILL
        now = snapshot(out)
        assert set(now) == set(before)
        for name, data in now.items():
            if name.endswith(".json"):
                json.loads(data)  # every file whole, old or new
        for name in now:
            if name.startswith(tuple(untouched)):
                assert now[name] == before[name], name
    assert leftovers(tmp_path)
    assert invoke("compare", *PAPER, "--out", out).exit_code == 0
    assert leftovers(tmp_path) == [] and snapshot(out) == before


@pytest.mark.extended  # the same kill as compare's above, on a 15 s reproduction
def test_reproduce_killed_while_writing_keeps_the_older_reproduction(tmp_path):
    args = ["reproduce", "--out", tmp_path / "paper", "--scenarios", SCENARIOS / "paper",
            "--open-loop", SCENARIOS / "open_loop.yaml", "--seeds", "4", "--noise-seeds", "2",
            # What is killed is the writing: the studies beyond the tables only add time.
            "--amplitude-seeds", "0", "--no-frf", "--no-beyond", "--no-hardware", "--no-physical",
            "--no-figures"]
    assert invoke(*args).exit_code == 0
    before = snapshot(tmp_path / "paper")
    proc = _killed_cli([*args[:-1], "--figures"], 5, tmp_path)
    assert proc.returncode == -signal.SIGKILL
    assert snapshot(tmp_path / "paper") == before
    assert leftovers(tmp_path)
    assert invoke(*args).exit_code == 0
    assert leftovers(tmp_path) == [] and snapshot(tmp_path / "paper") == before


def test_yaml_round_trip_of_the_main_scenario_keeps_its_name():
    # The schema's name rule admits every shipped scenario.
    for path in [MAIN, *PAPER, SCENARIOS / "open_loop.yaml"]:
        name = yaml.safe_load(path.read_text())["name"]
        assert invoke("validate", path).exit_code == 0, name
