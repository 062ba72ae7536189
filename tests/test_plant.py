"""Plant: ZOH discretisation and observable canonical form against scipy and the paper."""

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from smartbeam_cli.errors import DesignError
from smartbeam_cli.plant import ContinuousPlant, DiscretePlant, paper_beam
from tests.conftest import assert_close_except


def test_zoh_matches_matrix_exponential():
    # Independent reference: the block matrix exponential of [[A, B], [0, 0]] tau.
    cont = paper_beam()
    tau = 0.01
    n = cont.n
    M = np.zeros((n + 2, n + 2))
    M[:n, :n] = cont.A
    M[:n, n:] = np.hstack([cont.B, cont.E])
    expM = scipy.linalg.expm(M * tau)
    d = cont.discretize(tau)
    np.testing.assert_allclose(d.Phi, expM[:n, :n], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(d.Gamma[:, 0], expM[:n, n], rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(d.E_d[:, 0], expM[:n, n + 1], rtol=1e-9, atol=1e-14)


def test_canonical_form_structure(plant):
    n = plant.n
    np.testing.assert_allclose(plant.Phi[: n - 1, 1:], np.eye(n - 1))
    np.testing.assert_allclose(plant.Phi[:, 1:][n - 1], 0)
    np.testing.assert_allclose(plant.C, [[1, 0, 0, 0]])


def test_canonical_form_keeps_the_transfer_functions(plant):
    # Markov parameters C Phi^k [Gamma E] are invariant under a change of coordinates.
    original = paper_beam().discretize(0.01)
    for k in range(8):
        a = original.C @ np.linalg.matrix_power(original.Phi, k) @ np.hstack(
            [original.Gamma, original.E_d])
        b = plant.C @ np.linalg.matrix_power(plant.Phi, k) @ np.hstack([plant.Gamma, plant.E_d])
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-14)
    T = plant.transform
    np.testing.assert_allclose(T @ original.Phi @ np.linalg.inv(T), plant.Phi, atol=1e-10)


def test_modes_match_table1():
    # Table 1: first and second mode at 5.5 Hz and 30.4 Hz.
    freqs = np.sort(np.abs(np.linalg.eigvals(paper_beam().A)) / (2 * np.pi))[::2]
    np.testing.assert_allclose(freqs, [5.5, 30.4], rtol=0.01)


def test_discrete_matrices_match_printed(plant, paper):
    p = paper
    phi = p["Phi_tau_first_column"]
    # The misprints the data file lists, each with its kind (docs/paper-notes.md).
    assert phi["misprints"] == [1] and p["E_tau"]["misprints"] == [1, 2]
    assert_close_except(plant.Phi[:, 0], phi["value"], phi["abs_tol"], {1: "last_digit"})
    assert_close_except(plant.Gamma[:, 0], p["Gamma_tau"]["value"], p["Gamma_tau"]["abs_tol"])
    assert_close_except(plant.E_d[:, 0], p["E_tau"]["value"], p["E_tau"]["abs_tol"],
                        {1: "tenfold", 2: "sign"})


def test_printed_E_tau_misprints_are_what_notes_say(plant, paper):
    printed = paper["E_tau"]["value"]
    derived = plant.E_d[:, 0]
    assert derived[1] == pytest.approx(printed[1] / 10, rel=0.01)  # decimal slip
    assert derived[2] == pytest.approx(-printed[2], rel=0.01)  # sign


def test_step_matches_dlsim(plant):
    rng = np.random.default_rng(3)
    u = rng.standard_normal(50)
    d = rng.standard_normal(50)
    x = np.zeros(plant.n)
    ys = []
    for k in range(50):
        ys.append(plant.C[0] @ x)
        x = plant.step(x, u[k], d[k])
    sys = (plant.Phi, np.hstack([plant.Gamma, plant.E_d]), plant.C, np.zeros((1, 2)), plant.tau)
    _, y_ref, _ = scipy.signal.dlsim(sys, np.column_stack([u, d]))
    np.testing.assert_allclose(ys, y_ref[:, 0], rtol=1e-10, atol=1e-15)


def test_step_broadcasts_over_a_batch_axis(plant):
    x = np.arange(8.0).reshape(2, 4)
    batch = plant.step(x, np.array([1.0, -1.0]), np.array([0.5, 0.0]))
    one = plant.step(x[1], -1.0, 0.0)
    np.testing.assert_allclose(batch[1], one)


def test_unobservable_plant_is_refused():
    p = DiscretePlant(np.diag([0.5, 0.6]), np.ones((2, 1)), np.ones((2, 1)),
                      np.array([[1.0, 0.0]]), 0.01)
    with pytest.raises(DesignError, match="not observable"):
        p.to_observable_canonical()


@pytest.mark.parametrize("bad", [
    {"A": [[1, 2, 3]]},
    {"B": [1, 2, 3]},
    {"C": [1.0, float("nan")]},
], ids=["A-not-square", "B-wrong-length", "C-nan"])
def test_bad_continuous_model_is_refused(bad):
    kw = {"A": [[0, 1], [-1, -0.1]], "B": [0, 1], "E": [0, 1], "C": [1, 0]}
    kw.update(bad)
    with pytest.raises(DesignError):
        ContinuousPlant(**kw)


def test_nonpositive_tau_is_refused():
    with pytest.raises(DesignError, match="sampling interval"):
        paper_beam().discretize(0.0)
