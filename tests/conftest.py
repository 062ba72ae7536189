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
_emulated: dict = {}


def pytest_collection_modifyitems(session, config, items):
    """Where the emulated-CPU test runs: its reproduction runs beside other tests.

    In one process: last, its process started once a third of the tests ran. Under
    pytest-xdist (the default: pyproject.toml): first, so that one worker waits for it
    while the other runs the suite.
    """
    it = [i for i in items if i.name == _EMULATED_TEST]
    rest = [i for i in items if i.name != _EMULATED_TEST]
    xdist = bool(os.environ.get("PYTEST_XDIST_WORKER"))
    items[:] = it + rest if xdist else rest + it
    _emulated["selected"] = bool(it) and not xdist
    _emulated["start_after"] = len(items) // 3
    _emulated["finished"] = 0


def _start_emulated() -> None:
    """Start the emulated-CPU reproduction in a process of its own (about a minute).

    Started once a third of the tests ran: by then the suite has compiled the loops it
    shares with the reproduction (numba's cache), so the process loads them instead of
    compiling them beside the suite.
    """
    import os
    import subprocess
    import sys
    import tempfile

    out = Path(tempfile.mkdtemp(prefix="smartbeam-emulated-")) / "r"
    code = ("import sys; from pathlib import Path; from tests.test_reproduce import "
            "write_small; write_small(Path(sys.argv[1]))")
    log = open(out.parent / "log.txt", "w")  # noqa: SIM115 - closed by the fixture
    env = {**os.environ, **EMULATED_CPU, "PYTHONPATH": str(ROOT)}
    _emulated.update(out=out, log=log, proc=subprocess.Popen(
        [sys.executable, "-c", code, str(out)], cwd=ROOT, env=env, stdout=log,
        stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL))


def pytest_runtest_logfinish(nodeid, location):
    if not _emulated.get("selected") or "proc" in _emulated:
        return
    _emulated["finished"] += 1
    if _emulated["finished"] >= _emulated["start_after"]:
        _start_emulated()


@pytest.fixture(scope="session")
def emulated_small():
    """A callable that waits for the emulated-CPU reproduction and returns its folder."""

    def wait() -> Path:
        if "proc" not in _emulated:
            _start_emulated()
        proc = _emulated["proc"]
        code = proc.wait(timeout=900)
        _emulated["log"].close()
        log = (_emulated["out"].parent / "log.txt").read_text()
        assert code == 0, f"the emulated-CPU reproduction failed:\n{log[-3000:]}"
        return _emulated["out"]

    yield wait
    proc = _emulated.get("proc")
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()


def pytest_unconfigure(config):
    proc = _emulated.get("proc")
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()


def is_one_error(stderr: str) -> bool:
    """One error line, or a file's several errors: ``N errors:``, then N indented lines."""
    import re

    lines = stderr.strip().splitlines()
    if len(lines) == 1:
        return lines[0].startswith("error: ")
    head = re.match(r"error: .*: (\d+) errors:$", lines[0]) if lines else None
    return bool(head) and int(head.group(1)) == len(lines) - 1 and all(
        ln.startswith("  ") and ln.strip() for ln in lines[1:])
