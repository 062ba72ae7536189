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
