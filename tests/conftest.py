import os
from pathlib import Path

import numpy as np
import pytest

# Rich fixes a console's width from COLUMNS when the console is made (at smartbeam_cli.cli's
# import); pytest-xdist's workers inherit a COLUMNS of 80. Without it, each CliRunner call's
# own COLUMNS decides, as in a single process.
os.environ.pop("COLUMNS", None)

from smartbeam_cli.plant import paper_beam

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


@pytest.fixture(scope="session")
def paper():
    """The paper's printed values (smartbeam_cli/data/paper_values.yaml)."""
    from smartbeam_cli.paper import paper_values

    return paper_values()


@pytest.fixture(scope="session")
def plant():
    """The paper's beam, ZOH at 0.01 s, in observable canonical form."""
    return paper_beam().discretize(0.01).to_observable_canonical()


#: How a printed value can be misprinted, and what the derived value must then be (tol:
#: the printed precision): the sign flipped, a decimal slip by ten, or one unit off in a
#: printed digit (more than tol away, at most 10 tol).
MISPRINT_KINDS = {
    "sign": lambda derived, printed, tol: abs(derived + printed) <= tol,
    "tenfold": lambda derived, printed, tol: abs(derived - printed / 10) <= tol / 10,
    "last_digit": lambda derived, printed, tol: tol < abs(derived - printed) <= 10 * tol,
}


def assert_close_except(derived, printed, tol, misprints=()):
    """Compare element-wise at the printed precision; each misprint must be of its kind.

    ``misprints`` maps an element's index to its kind (:data:`MISPRINT_KINDS`): a listed
    element must differ from the printed value *and* be explained by that kind (the sign
    of the printed value flipped, ten times too large, a last digit off), so an
    arbitrary wrong derivation of it still fails.
    """
    derived = np.asarray(derived, dtype=float)
    printed = np.asarray(printed, dtype=float)
    tol = np.broadcast_to(np.asarray(tol, dtype=float), printed.shape)
    misprints = dict(misprints)
    for i in range(printed.size):
        if i in misprints:
            assert abs(derived[i] - printed[i]) > tol[i], f"element {i} is no misprint"
            assert MISPRINT_KINDS[misprints[i]](derived[i], printed[i], tol[i]), (
                f"element {i}: derived {derived[i]:.6g} is not the printed {printed[i]:.6g} "
                f"with a {misprints[i]} misprint")
        else:
            assert abs(derived[i] - printed[i]) <= tol[i], (i, derived[i], printed[i])


@pytest.fixture(autouse=True, scope="session")
def _private_cache(tmp_path_factory):
    """Keep the tests' scipy-result cache (smartbeam_cli.cache) out of the user's home."""
    import os

    os.environ["SMARTBEAM_CACHE_DIR"] = str(tmp_path_factory.mktemp("smartbeam-cache"))
    # The suite prefers the looped compiled loop for small runs of every shape
    # (batch.kernel_for's rule 4), as a machine where it is compiled does: one compile
    # serves the registry's dozen shapes, instead of ~15 s each.
    from smartbeam_cli import batch, cache

    cache.mark("kernel", batch._kernel_key(None))


#: The emulated older machine of test_change_detector_passes_on_an_emulated_older_cpu:
#: OpenBLAS's Prescott (SSE3) kernels and numpy without its AVX2/AVX-512 code paths.
EMULATED_CPU = {"OPENBLAS_CORETYPE": "Prescott",
                "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"}
_EMULATED_TEST = "test_change_detector_passes_on_an_emulated_older_cpu"
#: Where the emulated-CPU reproduction writes (``r/``), logs (``log.txt``) and, when it
#: ends, its exit code (``done``). Made by the process that starts pytest, so that its
#: xdist workers share it.
_EMULATED_DIR = "SMARTBEAM_EMULATED_DIR"
_emulated: dict = {}


def pytest_configure(config):
    if _EMULATED_DIR not in os.environ:
        import tempfile

        os.environ[_EMULATED_DIR] = tempfile.mkdtemp(prefix="smartbeam-emulated-")
        _emulated["owner"] = True


def pytest_collection_modifyitems(session, config, items):
    """The emulated-CPU test runs last; its reproduction, started beside the other tests
    once a third of them ran (see :func:`_start_emulated`), has ended by then."""
    it = [i for i in items if i.name == _EMULATED_TEST]
    items[:] = [i for i in items if i.name != _EMULATED_TEST] + it
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        _emulated["start_after"] = len(items) // 3 if it else None
        _emulated["finished"] = 0


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_node_collection_finished(node, ids):
    # The process that starts the xdist workers runs no test: it counts their reports.
    if "start_after" not in _emulated:
        selected = any(i.endswith("::" + _EMULATED_TEST) for i in ids)
        _emulated["start_after"] = len(ids) // 3 if selected else None
        _emulated["finished"] = 0


def _start_emulated() -> bool:
    """Start the emulated-CPU reproduction in a process of its own (about a minute cold),
    unless another process of this run started it. True if this call started it.

    Started once a third of the tests ran: by then the suite has compiled the loops it
    shares with the reproduction (numba's cache), so the process loads them instead of
    compiling them beside the suite (two compiles, ~35 s of a cold run's CPU).
    """
    import subprocess
    import sys

    folder = Path(os.environ[_EMULATED_DIR])
    try:
        os.close(os.open(folder / "started", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    # Its own smartbeam cache (never the user's), preferring the looped loop as the
    # suite's does (_private_cache).
    code = ("import sys; from pathlib import Path; from tests.test_reproduce import write_small\n"
            "from smartbeam_cli import batch, cache\n"
            "cache.mark('kernel', batch._kernel_key(None))\n"
            "folder = Path(sys.argv[1]); rc = 1\n"
            "try:\n    write_small(folder / 'r'); rc = 0\n"
            "finally:\n    (folder / 'done').write_text(str(rc))")
    log = open(folder / "log.txt", "w")  # noqa: SIM115 - closed at the end of the session
    env = {**os.environ, **EMULATED_CPU, "PYTHONPATH": str(ROOT),
           "SMARTBEAM_CACHE_DIR": str(folder / "cache")}
    _emulated.update(log=log, proc=subprocess.Popen(
        [sys.executable, "-c", code, str(folder)], cwd=ROOT, env=env, stdout=log,
        stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL))
    return True


def pytest_runtest_logreport(report):
    if report.when != "teardown" or not _emulated.get("start_after") or "proc" in _emulated:
        return
    _emulated["finished"] += 1
    if _emulated["finished"] >= _emulated["start_after"]:
        _start_emulated()


@pytest.fixture(scope="session")
def emulated_small():
    """A callable that waits for the emulated-CPU reproduction and returns its folder."""

    def wait() -> Path:
        import time

        folder = Path(os.environ[_EMULATED_DIR])
        _start_emulated()
        deadline = time.monotonic() + 900
        while not (folder / "done").exists():
            assert time.monotonic() < deadline, "the emulated-CPU reproduction took > 900 s"
            time.sleep(0.2)
        log = (folder / "log.txt").read_text()
        assert (folder / "done").read_text() == "0", (
            f"the emulated-CPU reproduction failed:\n{log[-3000:]}")
        return folder / "r"

    return wait


def pytest_unconfigure(config):
    proc = _emulated.get("proc")
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()
    if _emulated.get("log"):
        _emulated["log"].close()
    if _emulated.get("owner"):
        import shutil

        shutil.rmtree(os.environ.pop(_EMULATED_DIR), ignore_errors=True)


def is_one_error(stderr: str) -> bool:
    """One error line, or a file's several errors: ``N errors:``, then N indented lines."""
    import re

    lines = stderr.strip().splitlines()
    if len(lines) == 1:
        return lines[0].startswith("error: ")
    head = re.match(r"error: .*: (\d+) errors:$", lines[0]) if lines else None
    return bool(head) and int(head.group(1)) == len(lines) - 1 and all(
        ln.startswith("  ") and ln.strip() for ln in lines[1:])
