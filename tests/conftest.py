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


def assert_close_except(derived, printed, tol, misprints=()):
    """Compare element-wise at the printed precision, skipping listed misprints."""
    derived = np.asarray(derived, dtype=float)
    printed = np.asarray(printed, dtype=float)
    tol = np.broadcast_to(np.asarray(tol, dtype=float), printed.shape)
    for i in range(printed.size):
        if i in misprints:
            assert abs(derived[i] - printed[i]) > tol[i], f"element {i} is no misprint"
        else:
            assert abs(derived[i] - printed[i]) <= tol[i], (i, derived[i], printed[i])


@pytest.fixture(autouse=True, scope="session")
def _private_cache(tmp_path_factory):
    """Keep the tests' scipy-result cache (smartbeam_cli.cache) out of the user's home."""
    import os

    os.environ["SMARTBEAM_CACHE_DIR"] = str(tmp_path_factory.mktemp("smartbeam-cache"))
