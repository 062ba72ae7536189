"""Frequency responses against values computed here, not through smartbeam's FRF class.

An audit (issue 29) planted bugs in frf.py's post-processing that the suite missed: the
other tests compare a measured FRF with frf.analytic through the same FRF.magnitude_db
(a wrong dB cancels out), measure() only as a noise-free stepped sine, and never assert
H1's phase, the coherence gating or the largest amplification. Here every expected value
comes from numpy on the plant's own matrices or from scipy.signal, and every dB and angle
is computed in the test.
"""

import numpy as np
import pytest
from scipy import signal

from smartbeam_cli import frf
from smartbeam_cli.experiment import build, case
from smartbeam_cli.scenario import load_scenario
from tests.conftest import SCENARIOS

MAIN = SCENARIOS / "fused_hosm.yaml"
LINEAR = ["observer={kind: luenberger, poles: [0.3, 0.8, -0.3, -0.8]}",
          "controller.eps_tau=0", "controller.feedforward=none"]
F = np.linspace(2.0, 44.0, 12)
#: Sensor noise (V^2) at which the linear closed loop's d and y are coherent at some
#: frequencies and not at others (at the shipped noise, nowhere).
NOISY = ["sensors.0.variance=1e-8", "sensors.1.variance=5e-8"]


def db(h):
    return 20.0 * np.log10(np.abs(h))


def angle_error_deg(a, b):
    return np.degrees(np.abs(np.angle(np.asarray(a) / np.asarray(b))))


def plant_response(loop, f):
    """y over d of the plant alone: C (zI - Phi)^-1 E_d at z = exp(j 2 pi f tau)."""
    p = loop.plant
    z = np.exp(2j * np.pi * np.asarray(f) * p.tau)
    n = p.Phi.shape[0]
    return np.array([(p.C[0] @ np.linalg.solve(zk * np.eye(n) - p.Phi, p.E_d[:, 0]))
                     for zk in z])


def closed_loop_response(loop, f):
    """scipy's dfreqresp of the linear closed loop's state-space model (frf.linear_loop)."""
    import warnings

    A, B, C = frf.linear_loop(loop)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy goes through a transfer function
        _, h = signal.dfreqresp(signal.StateSpace(A, B, C, np.zeros((1, 1)),
                                                  dt=loop.plant.tau),
                                w=2 * np.pi * np.asarray(f) * loop.plant.tau)
    return np.ravel(h)


def test_magnitude_is_20_log10_and_phase_the_unwrapped_angle():
    theta = np.linspace(0.0, 3 * np.pi, 61)  # crosses -180 degrees: unwrapping matters
    gain_db = np.linspace(-40.0, 20.0, 61)
    h = 10.0 ** (gain_db / 20.0) * np.exp(-1j * theta)
    got = frf.FRF(np.linspace(1, 40, 61), h)
    np.testing.assert_allclose(got.magnitude_db, gain_db, atol=1e-12)
    np.testing.assert_allclose(got.phase_deg, -np.degrees(theta), atol=1e-9)
    # The sign convention: a response that leads the drive by a quarter period is +90.
    assert frf.FRF(np.array([1.0]), np.array([1j])).phase_deg[0] == pytest.approx(90.0)


def test_stepped_sine_of_the_plant_is_its_transfer_function_in_gain_and_phase():
    c = frf.without_noise(case(build(load_scenario(MAIN))))
    got = frf.stepped_sine(frf.open_loop_case(c), F, 0.4).response
    want = plant_response(c.loop, F)
    assert np.max(np.abs(db(got) - db(want))) < 0.05
    assert np.max(angle_error_deg(got, want)) < 0.5


@pytest.mark.parametrize("method", ["chirp", "random"])
def test_h1_has_the_plants_gain_and_phase_where_coherent(method):
    c = frf.without_noise(case(build(load_scenario(MAIN))))
    got = frf.h1(frf.open_loop_case(c), 1.0, 45.0, method, 0.4)
    want = plant_response(c.loop, got.frequency)
    good = got.coherence > 0.99
    assert good.mean() > 0.8
    # Away from the band's ends, where the chirp leaks (0.6 dB, 7.6 degrees at 1 Hz).
    inner = good & (got.frequency > 3.0) & (got.frequency < 42.0)
    assert np.max(np.abs(db(got.response[inner]) - db(want[inner]))) < 0.5
    assert np.max(angle_error_deg(got.response[inner], want[inner])) < 3.0


def test_h1_with_sensor_noise_still_finds_the_linear_closed_loop():
    """The closed loop's own sensor noise reaches y through the controller: H1 (noise
    uncorrelated with the drive) still estimates the loop where d and y are coherent."""
    c = case(build(load_scenario(MAIN, LINEAR + NOISY)))
    study = frf.measure(c, method="random", noise=True, seed=3)
    cl = study.closed_loop
    want = closed_loop_response(c.loop, cl.frequency)
    good = cl.coherence >= frf.COHERENT
    assert 0.2 < good.mean() < 0.8  # the noise shows, somewhere
    # H1's random error at coherence 0.9 over Welch's ~58 segments (Bendat & Piersol:
    # sqrt(1 - g2) / (sqrt(g2) sqrt(2 n)) = 0.044, 0.38 dB), 3.5 sigma over ~700 points.
    assert np.max(np.abs(db(cl.response[good]) - db(want[good]))) < 1.5


def test_largest_amplification_is_the_largest_closed_over_open_gain_where_coherent():
    c = case(build(load_scenario(MAIN, LINEAR + NOISY)))
    study = frf.measure(c, method="random", noise=True, seed=3)
    ol, cl = study.open_loop, study.closed_loop
    usable = (ol.coherence >= frf.COHERENT) & (cl.coherence >= frf.COHERENT)
    gain = db(cl.response) - db(ol.response)
    k = np.flatnonzero(usable)[np.argmax(gain[usable])]
    got = study.largest_amplification
    assert got["frequency_hz"] == cl.frequency[k]
    assert got["db"] == pytest.approx(gain[k], abs=1e-9)
    assert got["coherent_fraction"] == pytest.approx(usable.mean())
    # Ungated, the noise's own ratio would be the largest: the gating chose this one.
    assert gain.max() > gain[k] + 1.0


def test_largest_amplification_of_a_stepped_sine_against_scipy_with_its_sign():
    c = frf.without_noise(case(build(load_scenario(MAIN, LINEAR))))
    from scipy.optimize import minimize_scalar

    # From 8 Hz: below, this loop's gain rises to the band's edge (+25.9 dB at 1 Hz, the
    # low-frequency drift), which no search between grid points refines.
    study = frf.measure(c, fmin=8.0, points=40)
    edge = frf.measure(c, points=12).largest_amplification
    assert edge["frequency_hz"] == 1.0 and edge["found"].startswith("the largest over")

    def gain(f):
        f = np.atleast_1d(f)
        return db(closed_loop_response(c.loop, f)) - db(plant_response(c.loop, f))

    # The true largest gain: a dense grid of the independent responses, then Brent.
    dense = np.geomspace(8.0, 45.0, 20_000)
    k = int(np.argmax(gain(dense)))
    true = minimize_scalar(lambda f: -gain(f)[0],
                           bounds=(dense[max(k - 1, 0)], dense[min(k + 1, len(dense) - 1)]),
                           method="bounded", options={"xatol": 1e-6})
    got = study.largest_amplification
    # Refined (a 40-point grid alone is 1.1 Hz apart there): within 0.05 dB of the truth.
    assert got["db"] == pytest.approx(-true.fun, abs=0.05)
    assert got["frequency_hz"] == pytest.approx(true.x, abs=0.05)
    assert got["found"].startswith("refined") and got["coherent_fraction"] == 1.0
    assert np.sign(got["db"]) == np.sign(-true.fun)


# --- what the mutation run of frf.py found untested ----------------------------------------

def test_noise_free_measurement_ignores_the_sensors_noise_and_noisy_one_does_not():
    c = case(build(load_scenario(MAIN, LINEAR)))  # the shipped sensor noise
    free = frf.measure(c, points=6)
    same = frf.measure(frf.without_noise(c), points=6)
    np.testing.assert_array_equal(free.closed_loop.response, same.closed_loop.response)
    noisy = frf.measure(c, points=6, noise=True)
    f = np.geomspace(1.0, 45.0, 6)
    pick = [np.flatnonzero(np.isclose(x.closed_loop.frequency, f[:, None]).any(axis=0))
            for x in (noisy, free)]
    assert not np.allclose(noisy.closed_loop.response[pick[0]],
                           free.closed_loop.response[pick[1]], rtol=1e-6)
    assert not free.noise and noisy.noise


def test_the_band_and_the_frequencies_are_checked_at_their_edges():
    from smartbeam_cli.errors import DesignError

    c = frf.without_noise(case(build(load_scenario(MAIN, LINEAR))))
    for fmin, fmax in ((5.0, 5.0), (1.0, 50.0), (0.0, 10.0)):  # equal; Nyquist; zero
        with pytest.raises(DesignError, match="need 0 < fmin < fmax < 50") as err:
            frf.measure(c, fmin=fmin, fmax=fmax, points=3)
        assert err.value.key == "--fmin/--fmax"
    with pytest.raises(DesignError) as err:
        frf.measure(c, method="sweep")
    assert err.value.key == "--method"
    for f in ([0.0, 1.0], [1.0, 50.0]):  # 0 Hz and the Nyquist frequency itself
        with pytest.raises(DesignError, match=r"must lie in \(0, 50\) Hz"):
            frf.stepped_sine(c, f, 0.4)
    assert frf.stepped_sine(c, [1e-3 + 1.0, 49.9], 0.4).response.shape == (2,)


def test_a_drive_of_zero_measures_at_one_volt():
    c = frf.without_noise(case(build(load_scenario(MAIN, [*LINEAR, "excitation=[{kind: sine, "
                                                          "frequency: 5.5, amplitude: 0.0, "
                                                          "duration: 1.0}]"]))))
    assert frf.measure(c, points=3).amplitude == 1.0
    assert frf.measure(frf.without_noise(case(build(load_scenario(MAIN, LINEAR)))),
                       points=3).amplitude == 0.4
