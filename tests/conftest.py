from pathlib import Path

import numpy as np
import pytest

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


#: The emulated older machine of test_change_detector_passes_on_an_emulated_older_cpu:
#: OpenBLAS's Prescott (SSE3) kernels and numpy without its AVX2/AVX-512 code paths.
EMULATED_CPU = {"OPENBLAS_CORETYPE": "Prescott",
                "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"}
_EMULATED_TEST = "test_change_detector_passes_on_an_emulated_older_cpu"
_emulated: dict = {}


def pytest_collection_finish(session):
    """Start the emulated-CPU reproduction as soon as its test is collected.

    It takes about a minute on one core; started here it runs beside the rest of the
    suite (which leaves the second core mostly idle) instead of after it.
    """
    if not any(item.name == _EMULATED_TEST for item in session.items):
        return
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


@pytest.fixture(scope="session")
def emulated_small():
    """A callable that waits for the emulated-CPU reproduction and returns its folder."""

    def wait() -> Path:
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
