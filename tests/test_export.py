"""The exported C controller in the loop (software in the loop) against the reference loop.

Every block combination of the engines' registry (tests/test_batch.py: every observer,
controller and input variant, and every hardware block with two observers) is exported,
compiled with the system C compiler under -Werror, and run as the loop's digital part:
every recorded signal must equal the compiled engine's bit for bit (the C step does the
same operations in the same order) and the reference loop's to 1e-12 of its size. A kind
registered without a C form fails here the moment it is registered.
"""

import shutil

import numpy as np
import pytest

from smartbeam_cli import export
from smartbeam_cli.batch import simulate_one
from smartbeam_cli.engine import simulate

from .test_batch import (
    COMBOS,
    CONTROLLER_SETS,
    HARDWARE,
    HARDWARE_OBSERVERS,
    INPUTS,
    OBSERVER_SETS,
    SIGNALS,
    assert_signals_agree,
    case_for,
    reference,
)

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")


def in_the_loop(case, seed=7, precision="double"):
    controller = export.compiled(case.loop, case.x_hat0, precision)
    return simulate(case.loop, case.disturbance, np.random.default_rng(seed), case.x0,
                    case.x_hat0, case.state_bound, case.segments, controller=controller)


#: Where the reference loop itself differs from the compiled engine by more than 1e-12: the
#: rate-limited vector Kalman filter amplifies the difference between numpy's (BLAS)
#: grouping of the 5 x 5 products and a left-to-right sum to 8.1e-12 of x (the compiled
#: engine, whose numbers the C step reproduces bit for bit, shows the same 8.1e-12).
REFERENCE_RTOL = {("limits", "kalman_vector_walk"): 2e-11}


def assert_same_run(case, key=()):
    ref = reference(case, seed=7)
    sil = in_the_loop(case)
    fast = simulate_one(case, seed=7)
    for name in (*SIGNALS, "u_command"):
        np.testing.assert_array_equal(getattr(sil, name), getattr(fast, name), err_msg=name)
    rtol = REFERENCE_RTOL.get(key, 1e-12)
    assert_signals_agree(ref, sil, rtol=rtol)
    np.testing.assert_allclose(sil.u_command, ref.u_command, rtol=0,
                               atol=rtol * np.max(np.abs(ref.u_command)))
    assert sil.saturation_fraction == ref.saturation_fraction
    if ref.rejected_fraction is not None:
        np.testing.assert_array_equal(sil.rejected_fraction, ref.rejected_fraction)


@pytest.mark.parametrize(("obs", "inp", "ctrl"), COMBOS)
def test_exported_controller_runs_the_reference_loop_on_every_block(obs, inp, ctrl):
    assert_same_run(case_for(*OBSERVER_SETS[obs], *INPUTS[inp], *CONTROLLER_SETS[ctrl]))


@pytest.mark.parametrize("obs", HARDWARE_OBSERVERS)
@pytest.mark.parametrize("hw", HARDWARE)
def test_exported_controller_runs_the_reference_loop_with_hardware(hw, obs):
    assert_same_run(case_for(*HARDWARE_OBSERVERS[obs], *HARDWARE[hw]), (hw, obs))


def test_the_signals_compared_are_every_recorded_signal():
    assert {"x", "x_hat", "u", "s", "d_hat", "innovation", "y_meas", "z"} <= set(SIGNALS)
