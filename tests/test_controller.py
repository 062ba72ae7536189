"""Reaching-law DSMC: gains from Eq. 19, the reaching law Eq. 15 verified in closed loop."""

import numpy as np
import pytest

from smartbeam_cli.controllers import ReachingLawDSMC
from smartbeam_cli.errors import DesignError

C_PAPER = [-0.045, -0.255, -0.05, 1.0]


def dsmc(plant, **kw):
    args = {"c": C_PAPER, "q_tau": 0.01, "eps_tau": 0.001} | kw
    return ReachingLawDSMC(plant, **args)


def test_reaching_law_holds_with_exact_state(plant):
    # Independent check of Eq. 15: s(k+1) - s(k) = -q tau s(k) - eps tau sgn(s(k)).
    ctrl = dsmc(plant)
    c = np.array(C_PAPER)
    x = np.array([0.02, -0.01, 0.03, 0.01])
    for _ in range(200):
        u, s = ctrl.control(x, 0.0)
        x_next = plant.step(x, u, 0.0)
        assert c @ x_next - s == pytest.approx(-0.01 * s - 0.001 * np.sign(s), abs=1e-12)
        x = x_next


def test_measured_feedforward_cancels_disturbance_in_s(plant):
    ctrl = dsmc(plant, feedforward="measured")
    c = np.array(C_PAPER)
    x = np.array([0.02, -0.01, 0.03, 0.01])
    for d in np.linspace(-1, 1, 50):
        u, s = ctrl.control(x, d)
        x = plant.step(x, u, d)
        assert c @ x == pytest.approx(0.99 * s - 0.001 * np.sign(s), abs=1e-12)


def test_gains_and_printed_law(plant, paper):
    """The derived F and gamma reproduce the printed law's s coefficient and Eq. 15.

    The printed law u(k) = -[c Phi x - 0.0634 d - 0.99 s - 0.001 sgn(s)] (its factor
    (c Gamma)^-1 and the sign of its switching term misprinted, docs/paper-notes.md):
    at any state, (c Gamma) u + c Phi x must be 0.99 s (the printed coefficient) minus
    eps tau sgn(s) = 0.001 sgn(s) (Eq. 15's sign).
    """
    ctrl = dsmc(plant)
    c = np.array(C_PAPER)
    cG = c @ plant.Gamma[:, 0]
    printed = paper["controller"]["printed_law"]
    rng = np.random.default_rng(0)
    for x in rng.standard_normal((20, 4)):
        u, s = ctrl.control(x, 0.0)
        assert s == pytest.approx(c @ x, rel=1e-12)
        assert cG * u + c @ plant.Phi @ x == pytest.approx(
            printed["s_coefficient"] * s - 0.001 * np.sign(s), rel=1e-10, abs=1e-14)
    assert ctrl.gamma * cG == pytest.approx(-0.001, rel=1e-12)
    # Eq. 20's disturbance gain: (c Gamma) g_d = -c E_tau, so that c x(k+1) does not see d(k).
    assert ctrl.d_gain * cG == pytest.approx(-(c @ plant.E_d[:, 0]), rel=1e-12)
    x = np.array([0.02, -0.01, 0.03, 0.01])
    with_ff = dsmc(plant, feedforward="measured")
    u0, _ = with_ff.control(x, 0.0)
    u1, _ = with_ff.control(x, 1.0)
    assert c @ (plant.step(x, u1, 1.0) - plant.step(x, u0, 0.0)) == pytest.approx(0, abs=1e-15)
    # Its size: |c E / c Gamma| = 0.00123 (docs/paper-notes.md), 50 x below the printed
    # 0.0634, which no combination of the paper's quantities gives.
    assert abs(ctrl.d_gain) == pytest.approx(0.00123, rel=5e-3)
    assert printed["d_coefficient"] / abs(ctrl.d_gain) > 50


def test_closed_loop_eigenvalues_are_sliding_ones_plus_reaching_rate(plant):
    ctrl = dsmc(plant)
    cl = np.sort_complex(ctrl.closed_loop_eigenvalues)
    sliding = ctrl.sliding_eigenvalues
    # One sliding eigenvalue is 0 (the projection); it is replaced by 1 - q tau.
    expected = np.sort_complex(np.append(sliding[np.abs(sliding) > 1e-9], 1 - 0.01))
    np.testing.assert_allclose(cl, expected, atol=1e-9)
    assert np.all(np.abs(cl) < 1)


@pytest.mark.parametrize("kw,match", [
    ({"q_tau": 1.0}, "1 - q_tau"),
    ({"q_tau": -0.1}, "q_tau must be > 0"),
    ({"eps_tau": -1e-3}, "eps_tau must be >= 0"),
    ({"c": [1.0, 0.0, 0.0]}, "4 entries"),
    ({"feedforward": "magic"}, "feedforward"),
], ids=["q_tau-1", "q_tau-negative", "eps-negative", "c-short", "ff-unknown"])
def test_bad_parameters_are_refused(plant, kw, match):
    with pytest.raises(DesignError, match=match):
        dsmc(plant, **kw)


def test_zero_switching_gain_is_the_linear_state_feedback(plant):
    # eps_tau = 0 (allowed: the loop is then linear, see smartbeam frf): u = F x exactly.
    ctrl = dsmc(plant, eps_tau=0.0)
    assert ctrl.gamma == 0
    x = np.array([0.3, -0.1, 0.02, 0.5])
    u, s = ctrl.control(x, 0.0)
    assert u == pytest.approx(ctrl.F @ x, rel=1e-15) and s == pytest.approx(ctrl.c @ x)


def test_c_orthogonal_to_gamma_is_refused(plant):
    g = plant.Gamma[:, 0]
    c = np.array([g[1], -g[0], 0.0, 0.0])
    with pytest.raises(DesignError, match="Gamma_tau = 0"):
        dsmc(plant, c=c)


def test_unstable_sliding_surface_is_refused(plant):
    with pytest.raises(DesignError, match="unstable design"):
        dsmc(plant, c=[0.0, 0.0, 0.0, 1.0], q_tau=0.01)
