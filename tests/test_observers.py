"""Observers: gains against the paper, closed-form error dynamics, the HOSM requirement."""

import numpy as np
import pytest
import scipy.signal

from smartbeam_cli.controllers import OpenLoop
from smartbeam_cli.engine import Loop, simulate
from smartbeam_cli.errors import DesignError
from smartbeam_cli.excitation import Schedule, Segment
from smartbeam_cli.fusion import SingleSensor
from smartbeam_cli.observers import HOSMObserver, LuenbergerObserver
from smartbeam_cli.observers.hosm import invariant_zeros, supertwisting_rate_bound
from smartbeam_cli.observers.super_twisting import implicit_super_twisting_step
from smartbeam_cli.plant import DiscretePlant
from smartbeam_cli.sensors import Sensor, SensorArray
from tests.conftest import assert_close_except

POLES = [0.3, 0.8, -0.3, -0.8]


def hosm(plant, A22s=0.05):
    return HOSMObserver(plant, plant.C[0], A22s, 14, 4, 0.5)


def paper_disturbance(amplitude, tau=0.01):
    return Schedule([Segment("sine", 5.0, amplitude, 5.5),
                     Segment("sine", 5.0, amplitude, 30.4)]).signal(tau)


def noiseless_loop(plant, observer, controller=None):
    # Variance 1e-300 V^2: noise far below double precision of the signals.
    sensors = SensorArray([Sensor("s", plant.C[0], 1e-300)])
    return Loop(plant, sensors, SingleSensor(sensors, "s"), observer, controller or OpenLoop())


# ------------------------------------------------------------------ conventional


def test_luenberger_gain_matches_printed(plant, paper):
    obs = LuenbergerObserver(plant, plant.C[0], paper["Ke"]["poles"])
    assert_close_except(obs.Ke, paper["Ke"]["value"], paper["Ke"]["abs_tol"])


def test_luenberger_error_decays_by_its_eigenvalues(plant):
    obs = LuenbergerObserver(plant, plant.C[0], POLES)
    np.testing.assert_allclose(np.sort(obs.eigenvalues.real), np.sort(POLES), atol=1e-9)
    # Closed form: with no disturbance and no noise, e(k) = (Phi - Ke C)^k e(0).
    e0 = np.array([0.1, -0.2, 0.05, 0.3])
    result = simulate(noiseless_loop(plant, obs), np.zeros(30), np.random.default_rng(0),
                      x0=np.zeros(4), x_hat0=e0)
    A_err = plant.Phi - np.outer(obs.Ke, plant.C[0])
    for k in (1, 5, 29):
        np.testing.assert_allclose(result.x_hat[k] - result.x[k],
                                   np.linalg.matrix_power(A_err, k) @ e0, atol=1e-12)


def test_luenberger_refuses_poles_outside_unit_circle(plant):
    with pytest.raises(DesignError, match="unit circle"):
        LuenbergerObserver(plant, plant.C[0], [0.3, 0.8, -0.3, 1.2])
    with pytest.raises(DesignError, match="needs 4 poles"):
        LuenbergerObserver(plant, plant.C[0], [0.3, 0.8])


# ------------------------------------------------------------------ HOSM design


def test_hosm_gains_match_printed_with_A22s_005(plant, paper):
    obs = hosm(plant, 0.05)
    assert_close_except(obs.Gl, paper["G_l"]["value"], paper["G_l"]["abs_tol"])
    # The printed G_n is C E_tau times Eq. 8's G_n, i.e. E_tau (sign misprint in element 3).
    assert paper["G_n"]["misprints"] == [2]
    assert_close_except(obs.Gn * obs.CE, paper["G_n"]["value"], paper["G_n"]["abs_tol"],
                        {2: "sign"})


def test_printed_Gl_is_not_matched_by_nearby_A22s(plant, paper):
    # A22s is identified, not merely compatible: 0.04 and 0.06 miss the printed G_l.
    for a in (0.04, 0.06):
        assert np.max(np.abs(hosm(plant, a).Gl - paper["G_l"]["value"])) > 0.005


def test_hosm_construction_identities(plant):
    obs = hosm(plant)
    # C T^-1 = [0 1], T E = [0, C E]: the canonical form of Eq. 5.
    np.testing.assert_allclose(plant.C @ obs.T_inv, [[0, 0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose((obs.T @ plant.E_d)[:3, 0], 0, atol=1e-15)
    # Eq. 8 collapses for p = 1 to G_l = (Phi - A22s I) G_n with G_n = E / (C E).
    np.testing.assert_allclose(obs.Gn, plant.E_d[:, 0] / obs.CE, rtol=1e-10)
    np.testing.assert_allclose(obs.Gl, (plant.Phi - 0.05 * np.eye(4)) @ obs.Gn, atol=1e-10)


def test_invariant_zeros_against_transfer_function_zeros(plant):
    # Independent reference: zeros of the transfer function E -> y (scipy.signal.ss2tf).
    num, _ = scipy.signal.ss2tf(plant.Phi, plant.E_d, plant.C, np.zeros((1, 1)))
    reference = np.roots(np.trim_zeros(num[0], "f"))
    obs = hosm(plant)
    np.testing.assert_allclose(np.sort_complex(obs.zeros), np.sort_complex(reference),
                               atol=1e-8)
    # And A11 of the canonical form carries them as eigenvalues (Eq. 7: e1' = A11 e1).
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(obs.A11)),
                               np.sort_complex(reference), atol=1e-8)
    assert np.all(np.abs(reference) < 1)


def test_hosm_refuses_when_rank_CE_is_zero():
    Phi = np.array([[0.5, 1.0], [0.0, 0.4]])
    p = DiscretePlant(Phi, np.array([[0.0], [1.0]]), np.array([[0.0], [1.0]]),
                      np.array([[1.0, 0.0]]), 0.01)
    with pytest.raises(DesignError, match=r"rank\(C E_tau\)"):
        HOSMObserver(p, p.C[0], 0.05, 14, 4, 0.5)


def test_hosm_refuses_nonminimum_phase_triple():
    # E -> y has its zero at z = 2: outside the unit circle.
    Phi = np.array([[0.5, 1.0], [0.0, 0.4]])
    E = np.array([[1.0], [-2.0 + 0.4]])
    p = DiscretePlant(Phi, np.array([[0.0], [1.0]]), E, np.array([[1.0, 0.0]]), 0.01)
    assert np.abs(invariant_zeros(Phi, E, p.C)).max() > 1
    with pytest.raises(DesignError, match="invariant zeros"):
        HOSMObserver(p, p.C[0], 0.05, 14, 4, 0.5)


@pytest.mark.parametrize("kw,match", [
    ({"A22s": 1.0}, "A22s"), ({"lam": 0.0}, "lam"), ({"W": -1.0}, "W"),
    ({"rho": 0.7}, "rho"),
], ids=["A22s-unstable", "lam-zero", "W-negative", "rho-too-large"])
def test_hosm_refuses_bad_parameters(plant, kw, match):
    args = {"A22s": 0.05, "lam": 14, "W": 4, "rho": 0.5} | kw
    with pytest.raises(DesignError, match=match):
        HOSMObserver(plant, plant.C[0], **args)


def test_eq11_rate_bound_solves_both_conditions():
    lam, W = 14.0, 4.0
    phi = supertwisting_rate_bound(lam, W)
    assert W > phi
    assert lam**2 == pytest.approx(4 * phi * (W + phi) / (W - phi), rel=1e-10)


# ------------------------------------------------------------------ implicit super-twisting


@pytest.mark.parametrize("rho", [0.5, 0.3])
@pytest.mark.parametrize("e_free", [1e-6, -0.02, 0.5, 3.0])
def test_implicit_step_solves_the_implicit_equations(e_free, rho):
    tau, lam, W, z = 0.01, 14.0, 4.0, 0.3
    e, v, z_new = implicit_super_twisting_step(e_free, z, tau, lam, W, rho)
    assert e == pytest.approx(e_free + tau * v, abs=1e-15)
    sigma = (z - z_new) / (tau * W)
    assert -1 - 1e-12 <= sigma <= 1 + 1e-12
    if e != 0:
        assert sigma == pytest.approx(np.sign(e))
    # v = -lam |e|^rho sigma + z_new, evaluated at the new error: the implicit scheme.
    assert v == pytest.approx(-lam * abs(e) ** rho * sigma + z_new, abs=1e-9)


def test_implicit_super_twisting_does_not_chatter_where_explicit_does():
    # Constant perturbation f on de/dt = f + v at the paper's gains and tau.
    tau, lam, W, f = 0.01, 14.0, 4.0, 0.5
    e_imp, z_imp, e_exp, z_exp = 0.05, 0.0, 0.05, 0.0
    tail_imp, tail_exp = [], []
    for k in range(2000):
        e_imp, _, z_imp = implicit_super_twisting_step(e_imp + tau * f, z_imp, tau, lam, W, 0.5)
        v = -lam * np.sqrt(abs(e_exp)) * np.sign(e_exp) + z_exp
        z_exp = z_exp - tau * W * np.sign(e_exp)
        e_exp = e_exp + tau * (f + v)
        if k >= 1000:
            tail_imp.append(float(e_imp))
            tail_exp.append(e_exp)
    assert np.max(np.abs(tail_imp)) == 0.0  # exact sliding, no residual oscillation
    assert z_imp == pytest.approx(-f)  # the integral term is the equivalent injection
    assert np.max(np.abs(tail_exp)) > 1e-5  # explicit Euler keeps chattering
    assert np.mean(np.diff(np.sign(tail_exp)) != 0) > 0.2


# ------------------------------------------------------------------ the HOSM requirement


def test_hosm_beats_conventional_by_100x_and_reconstructs_d(plant):
    d = paper_disturbance(0.4)
    runs = {}
    for name, obs in (("hosm", hosm(plant)),
                      ("conventional", LuenbergerObserver(plant, plant.C[0], POLES))):
        r = simulate(noiseless_loop(plant, obs), d, np.random.default_rng(0))
        runs[name] = r
    rms = {k: np.sqrt(np.mean(np.sum((r.x_hat - r.x) ** 2, axis=1))) for k, r in runs.items()}
    assert rms["conventional"] > 1e-5  # the conventional observer does see the disturbance
    assert rms["hosm"] * 100 <= rms["conventional"]
    d_hat = runs["hosm"].d_hat
    assert np.max(np.abs(d_hat - d)) < 0.01 * 0.4  # within 1 % of the amplitude, every sample


def test_hosm_beats_conventional_outside_eq11_too(plant):
    # At 1 V the 30.4 Hz segment exceeds Eq. 11's bound; the observer degrades but stays
    # far ahead of the conventional one.
    d = paper_disturbance(1.0)
    r_h = simulate(noiseless_loop(plant, hosm(plant)), d, np.random.default_rng(0))
    r_c = simulate(noiseless_loop(plant, LuenbergerObserver(plant, plant.C[0], POLES)), d,
                   np.random.default_rng(0))
    err = [np.sqrt(np.mean(np.sum((r.x_hat - r.x) ** 2, axis=1))) for r in (r_h, r_c)]
    assert err[0] * 100 <= err[1]


def test_prediction_form_lags_by_one_sample(plant):
    # Same gains, injection computed from e_y(k) and applied to x_hat(k+1): the error
    # stays of the order of C E_tau times the disturbance's change per sample.
    obs = hosm(plant)
    d = paper_disturbance(0.4)
    x = np.zeros(4)
    xh = np.zeros(4)
    z = 0.0
    errs = []
    for k in range(len(d)):
        e_y = xh @ plant.C[0] - x @ plant.C[0]
        _, v, z = implicit_super_twisting_step(e_y, z, 0.01, 14, 4, 0.5)
        errs.append(np.linalg.norm(xh - x))
        xh = xh @ plant.Phi.T - e_y * obs.Gl + 0.01 * v * obs.Gn
        x = plant.step(x, 0.0, d[k])
    r = simulate(noiseless_loop(plant, obs), d, np.random.default_rng(0))
    current = np.sqrt(np.mean(np.sum((r.x_hat - r.x) ** 2, axis=1)))
    assert np.sqrt(np.mean(np.square(errs))) > 100 * max(current, 1e-12)


# ------------------------------------------------------------------ contract


@pytest.mark.parametrize("make", [
    lambda p: LuenbergerObserver(p, p.C[0], POLES),
    lambda p: hosm(p),
], ids=["luenberger", "hosm"])
def test_observer_contract_converges_without_disturbance(plant, make):
    obs = make(plant)
    assert obs.form in ("prediction", "current")
    state = obs.initial_state(np.zeros(4))
    assert state.shape == (obs.n_state,)
    x_hat0 = np.array([0.01, -0.02, 0.0, 0.01])
    r = simulate(noiseless_loop(plant, obs), np.zeros(300), np.random.default_rng(0),
                 x0=np.zeros(4), x_hat0=x_hat0)
    first = np.linalg.norm(r.x_hat[0] - r.x[0])
    last = np.linalg.norm(r.x_hat[-1] - r.x[-1])
    assert last < 1e-3 * max(first, 1e-3)
    if obs.has_disturbance_estimate:
        assert np.all(np.isfinite(r.d_hat))
    else:
        assert np.all(np.isnan(r.d_hat))
