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


# --- the second mutation pass (issue 29): what it showed no test noticed ---------------

def test_a_noisy_measurement_is_its_seeds():
    """With the sensor noise, each closed-loop run draws the noise of ``seed``: the same
    seed gives the same numbers bit for bit, another seed others (the open loop's y is
    the plant's own and does not depend on it)."""
    c = case(build(load_scenario(MAIN, LINEAR)))
    one, again, other = (frf.measure(c, points=5, noise=True, seed=s) for s in (3, 3, 4))
    np.testing.assert_array_equal(one.closed_loop.response, again.closed_loop.response)
    assert one.modes == again.modes and one.largest_amplification == again.largest_amplification
    assert not np.allclose(one.closed_loop.response, other.closed_loop.response, rtol=1e-9)
    grid = np.geomspace(1.0, 45.0, 5)  # measure's own grid: each point is seed 3's run
    on_grid = np.isin(one.closed_loop.frequency, grid)
    np.testing.assert_array_equal(one.closed_loop.response[on_grid],
                                  frf.stepped_sine(c, grid, one.amplitude, seed=3).response)
    f = [5.0, 30.0]
    np.testing.assert_array_equal(frf.stepped_sine(c, f, 0.4, seed=3).response,
                                  frf.stepped_sine(c, f, 0.4, seed=3).response)
    quiet = frf.without_noise(c)
    short = {"duration": 20.0, "nperseg": 512}
    np.testing.assert_array_equal(frf.h1(c, 1.0, 45.0, "random", 0.4, seed=3, **short).response,
                                  frf.h1(c, 1.0, 45.0, "random", 0.4, seed=3, **short).response)
    assert not np.allclose(frf.h1(c, 1.0, 45.0, "random", 0.4, seed=4, **short).response,
                           frf.h1(quiet, 1.0, 45.0, "random", 0.4, seed=4, **short).response)


def test_the_random_drive_has_the_sines_rms_and_the_case_keeps_its_bound(monkeypatch):
    """H1's band-limited drive has RMS A / sqrt 2 (a sine's of amplitude A), and its run
    keeps the scenario's state bound."""
    from smartbeam_cli import batch

    seen = []
    real = batch.simulate_one

    def spy(run, seed, with_baseline=True):
        seen.append(run)
        return real(run, seed, with_baseline=with_baseline)

    monkeypatch.setattr(batch, "simulate_one", spy)
    c = frf.without_noise(case(build(load_scenario(MAIN, [*LINEAR, "plant.state_bound=0.5"]))))
    frf.h1(c, 1.0, 45.0, "random", 0.4, duration=20.0, nperseg=512)
    (run,) = seen
    drive = run.disturbance[-round(20.0 / 0.01):]  # after the settling samples' zeros
    assert np.sqrt(np.mean(np.square(drive))) == pytest.approx(0.4 / np.sqrt(2), rel=1e-9)
    assert run.state_bound == 0.5


def test_a_stepped_sine_of_a_diverging_loop_fails_at_its_bound():
    """A loop without a steady state is refused before any run; a run that passes the
    scenario's state bound fails; a frequency at or past Nyquist names the key ``frf``."""
    from smartbeam_cli.errors import DesignError, SimulationError

    unstable = frf.without_noise(case(build(load_scenario(
        SCENARIOS / "physical" / "spillover_lqg.yaml", ["controller.r=1e-5"]))))
    assert np.max(np.abs(np.linalg.eigvals(frf.linear_loop(unstable.loop)[0]))) > 1
    with pytest.raises(DesignError):
        frf.stepped_sine(unstable, [24.6], 0.4)
    bounded = frf.without_noise(case(build(load_scenario(MAIN, [*LINEAR,
                                                                "plant.state_bound=1e-4"]))))
    with pytest.raises(SimulationError, match="exceeds the bound 0.0001"):
        frf.stepped_sine(bounded, [5.5], 0.4)
    with pytest.raises(DesignError) as err:
        frf.stepped_sine(bounded, [60.0], 0.4)
    assert err.value.key == "frf"


def test_the_measurement_window_is_whole_periods_and_long_enough():
    for f in (0.7, 1.0, 5.5, 13.0, 30.4, 44.0):
        n = frf._window(f, 0.01)
        periods = n * f * 0.01
        assert periods >= frf.MIN_PERIODS - 0.5 and n * 0.01 >= frf.MIN_WINDOW_S - 0.01 / f
        assert periods == pytest.approx(round(periods), abs=0.5)  # the nearest sample
    # At 44 Hz the 2-s minimum decides: ceil(2 s x 44 Hz) = 88 periods of 1 / 44 s.
    assert frf._window(44.0, 0.01) == round(88 / (44.0 * 0.01))


def test_peaks_are_those_of_the_prominence_given():
    """find_peaks with a prominence of 3 dB by default: a 3.5 dB bump is a peak, a 2.5 dB
    one is not (computed here on a synthetic response)."""
    f = np.linspace(1, 40, 400)
    level = np.zeros_like(f)
    for centre, height in ((10.0, 3.5), (25.0, 2.5)):
        level += height * np.exp(-0.5 * ((f - centre) / 0.5) ** 2)
    response = frf.FRF(f, 10 ** (level / 20))
    assert [round(f[i]) for i in frf.peaks(response)] == [10]
    assert [round(f[i]) for i in frf.peaks(response, prominence_db=2.0)] == [10, 25]


def test_merged_curves_keep_their_coherence_in_frequency_order():
    a = frf.FRF(np.array([1.0, 3.0]), np.array([1.0, 3.0]), np.array([0.1, 0.3]))
    b = frf.FRF(np.array([2.0]), np.array([2.0]), np.array([0.2]))
    m = a.merged(b)
    np.testing.assert_array_equal(m.frequency, [1, 2, 3])
    np.testing.assert_array_equal(m.response, [1, 2, 3])
    np.testing.assert_array_equal(m.coherence, [0.1, 0.2, 0.3])
    assert a.merged(frf.FRF(np.array([2.0]), np.array([2.0]))).coherence is None
    assert frf.FRF(np.array([2.0]), np.array([2.0])).merged(a).coherence is None


def test_the_study_says_its_method_and_has_its_linear_loops_analytic_response():
    c = frf.without_noise(case(build(load_scenario(MAIN, LINEAR))))
    study = frf.measure(c, method="random", fmin=2.0, fmax=40.0)
    assert study.method == "random"
    want = closed_loop_response(c.loop, study.closed_loop.frequency)
    np.testing.assert_allclose(study.analytic_closed_loop.response, want, rtol=1e-6)
    # A chirp or random drive's largest amplification is read off its own grid.
    assert study.largest_amplification["found"] == frf.ON_THE_GRID
    t = frf.table(study)
    np.testing.assert_array_equal(t["closed_loop_coherence"], study.closed_loop.coherence)
    np.testing.assert_allclose(t["analytic_closed_loop_phase_deg"],
                               np.degrees(np.unwrap(np.angle(want))), atol=1e-6)


def test_a_linear_loops_settling_is_that_of_the_whole_loop_and_an_unstable_one_has_none():
    """settling_samples against the eigenvalues of the loop's own state-space model
    (frf.linear_loop): with a design model unlike the plant (2 of its 6 modes) the
    design's eigenvalues differ from the loop's."""
    import math

    from smartbeam_cli.errors import DesignError

    c = case(build(load_scenario(SCENARIOS / "physical" / "spillover_lqg.yaml")))
    rho = np.max(np.abs(np.linalg.eigvals(frf.linear_loop(c.loop)[0])))
    assert frf.slowest_pole(c.loop) == pytest.approx(rho, rel=1e-12)
    assert frf.settling_samples(c.loop, 1e-5) == math.ceil(math.log(1e-5) / math.log(rho))
    unstable = case(build(load_scenario(SCENARIOS / "physical" / "spillover_lqg.yaml",
                                        ["controller.r=1e-5"])))
    assert 1 < frf.slowest_pole(unstable.loop) < 2
    with pytest.raises(DesignError):
        frf.settling_samples(unstable.loop)


def test_a_stepped_sine_too_long_for_its_lowest_frequency_is_refused():
    from smartbeam_cli.errors import DesignError

    c = frf.without_noise(case(build(load_scenario(MAIN, LINEAR))))
    with pytest.raises(DesignError, match="needs runs of .* samples") as err:
        frf.measure(c, fmin=1e-4, fmax=10.0, points=3)
    assert err.value.key == "--fmin"


def test_the_largest_amplification_at_either_end_of_the_grid():
    """Where the closed/open-loop gain is largest at fmin (1-20 Hz: the closed loop's slow
    drift) or at fmax (20-27 Hz, below the amplification peak near 28 Hz), the search
    between the end's two grid points finds it there: its value is the two loops'
    stepped sines' at the frequency found, and no grid point has more."""
    c = frf.without_noise(case(build(load_scenario(MAIN))))
    opened = frf.open_loop_case(c)
    for fmin, fmax, end in ((1.0, 20.0, 0), (20.0, 27.0, -1)):
        grid = np.geomspace(fmin, fmax, 8)
        study = frf.measure(c, fmin=fmin, fmax=fmax, points=8)
        worst = study.largest_amplification
        inner = grid[1] if end == 0 else grid[-2]
        assert min(inner, grid[end]) <= worst["frequency_hz"] <= max(inner, grid[end])
        f = [worst["frequency_hz"]]
        gain = (db(frf.stepped_sine(c, f, study.amplitude).response)
                - db(frf.stepped_sine(opened, f, study.amplitude).response))
        assert worst["db"] == pytest.approx(gain[0], abs=1e-9)
        on_grid = (db(frf.stepped_sine(c, grid, study.amplitude).response)
                   - db(frf.stepped_sine(opened, grid, study.amplitude).response))
        assert int(np.argmax(on_grid)) == (end % 8) and worst["db"] >= on_grid.max() - 1e-9
