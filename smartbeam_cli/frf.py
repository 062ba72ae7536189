"""Frequency response from the disturbance drive d to the controlled output y.

Three estimates, each of a :class:`~smartbeam_cli.engine.LoopCase`:

- :func:`stepped_sine`: one run per frequency (the compiled engine, every signal
  recorded, runs spread over threads), each driven by ``A sin(2 pi f t)``; after the
  transient has settled (:func:`settling_samples`), the first harmonic of y is fitted
  by least squares (sin, cos and an offset) over whole periods of the drive;
- :func:`h1`: one long run driven by a chirp or band-limited random noise;
  ``H1 = P_dy / P_dd`` (:func:`scipy.signal.csd` and :func:`scipy.signal.welch`)
  with the coherence (:func:`scipy.signal.coherence`);
- :func:`analytic`: for a loop that is linear (the open loop; the conventional
  observer with a DSMC whose switching gain is zero, ``eps_tau = 0``, and no
  feed-forward), the discrete FRF of the whole loop's state-space composition
  (:func:`scipy.signal.dfreqresp`): the reference the simulations must match.

For a loop that is not linear (the HOSM observer, a switching DSMC) the stepped-sine
response is the first-harmonic gain at the drive amplitude. The module may touch
only numbers; writing the files is the CLI's (:mod:`smartbeam_cli.cli`).
"""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from smartbeam_cli.baseline import sine_divergence_bound
from smartbeam_cli.controllers import OpenLoop, ReachingLawDSMC, StateFeedback
from smartbeam_cli.engine import Loop, LoopCase
from smartbeam_cli.errors import DesignError
from smartbeam_cli.observers import LinearObserver

#: Relative size the slowest transient must decay to before a stepped sine is measured.
SETTLE_TOLERANCE = 1e-5
#: Longest transient waited for, samples.
MAX_SETTLE = 200_000
#: Longest stepped-sine run, samples (settling and window of the lowest frequency).
MAX_RUN_SAMPLES = 1_000_000
#: Coherence below which an H1 value is not used for the largest amplification.
COHERENT = 0.9
#: Shortest measurement window: this many periods of the drive, and at least MIN_WINDOW_S.
MIN_PERIODS = 10
MIN_WINDOW_S = 2.0


@dataclass(frozen=True)
class FRF:
    """A frequency response.

    Attributes
    ----------
    frequency : ndarray (F,)
        Hz.
    response : ndarray (F,) of complex
        y over d, V/V, at each frequency.
    coherence : ndarray (F,) or None
        Ordinary coherence of d and y where estimated (H1), else None.
    """

    frequency: np.ndarray
    response: np.ndarray
    coherence: np.ndarray | None = None

    @property
    def magnitude_db(self) -> np.ndarray:
        """``20 log10 |H|``, dB."""
        with np.errstate(divide="ignore"):
            return 20.0 * np.log10(np.abs(self.response))

    def merged(self, other: FRF) -> FRF:
        """Both responses' frequencies, sorted (``other``'s value where both have one)."""
        f = np.concatenate([self.frequency, other.frequency])
        h = np.concatenate([self.response, other.response])
        coh = None
        if self.coherence is not None and other.coherence is not None:
            coh = np.concatenate([self.coherence, other.coherence])
        f, keep = np.unique(f[::-1], return_index=True)  # last wins: other's
        order = len(h) - 1 - keep
        return FRF(f, h[order], None if coh is None else coh[order])

    @property
    def phase_deg(self) -> np.ndarray:
        """Phase of H, degrees, unwrapped along frequency."""
        return np.degrees(np.unwrap(np.angle(self.response)))


def open_loop_case(case: LoopCase) -> LoopCase:
    """The same plant, sensors, observer and drive, with no controller (u = 0)."""
    return dataclasses.replace(case, loop=dataclasses.replace(case.loop, controller=OpenLoop()))


def without_noise(case: LoopCase) -> LoopCase:
    """The case with its sensors' noise removed (designs and fusion weights kept)."""
    return dataclasses.replace(case, loop=dataclasses.replace(
        case.loop, sensors=case.loop.sensors.without_noise()))


def linear_loop(loop: Loop) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    r"""``(A, B, C)`` of the loop from d(k) to y(k) if the loop is linear, else None.

    Open loop: ``(Phi, E_d, C)``. A linear observer (conventional or Kalman, either
    form, any disturbance model or measurement; :mod:`smartbeam_cli.observers.linear`)
    with a linear controller (LQR, state feedback, or a DSMC of zero switching gain),
    on the state ``[x; w]``, noise-free (the measurement is :math:`\mu = H_m x`):

    .. math::

        \hat w = (I - M H) w + M H_m x, \qquad u = K_w \hat w + g_d d, \\
        x(k+1) = \Phi x + \Gamma u + E d, \qquad
        w(k+1) = (A_w - G H) \hat w + G H_m x + B_w u

    with :math:`K_w = F S (+ g D_{ff}` for ``feedforward: estimated``), ``S`` picking
    the estimate of x out of w, and :math:`g_d = g` for ``feedforward: measured``.
    """
    p, ctrl, obs = loop.plant, loop.controller, loop.observer
    if isinstance(ctrl, OpenLoop):
        return p.Phi, p.E_d, p.C
    linear_ctrl = isinstance(ctrl, StateFeedback) or (
        isinstance(ctrl, ReachingLawDSMC) and ctrl.gamma == 0)
    if not (linear_ctrl and isinstance(obs, LinearObserver)):
        return None
    n, no = p.n, obs.n_state
    G_u, E = p.Gamma[:, 0], p.E_d[:, 0]
    source = loop.observer_input
    # What the observer reads of the plant: the sensors' rows in the plant's coordinates
    # (the observer's own rows, source.row(s), are the design model's).
    rows = loop.sensors.rows
    Hm = rows if source.vector else (np.asarray(source.weights) @ rows)[None, :]
    Pw = np.eye(no) - obs.M @ obs.H
    Px = obs.M @ Hm
    Kw = np.zeros(no)
    Kw[:loop.model.n] = ctrl.F
    g_d = 0.0
    if ctrl.feedforward == "estimated":
        Kw = Kw + ctrl.d_gain * obs.Dff
    elif ctrl.feedforward == "measured":
        g_d = ctrl.d_gain
    Aw_cl = obs.Aw - obs.G @ obs.H + np.outer(obs.Bw, Kw)
    A = np.zeros((n + no, n + no))
    A[:n, :n] = p.Phi + np.outer(G_u, Kw @ Px)
    A[:n, n:] = np.outer(G_u, Kw @ Pw)
    A[n:, :n] = Aw_cl @ Px + obs.G @ Hm
    A[n:, n:] = Aw_cl @ Pw
    B = np.concatenate([E + G_u * g_d, obs.Bw * g_d])[:, None]
    C = np.hstack([p.C, np.zeros((1, no))])
    return A, B, C


def analytic(case: LoopCase, frequency) -> FRF | None:
    """The loop's discrete FRF from its state-space (None if the loop is not linear).

    ``H(z) = C (zI - A)^-1 B`` at ``z = exp(j 2 pi f tau)``, by one linear solve per
    frequency on the state-space itself: :func:`scipy.signal.dfreqresp` goes through
    a transfer function, badly conditioned for the 8-state closed loop (scipy warns);
    the tests check the two agree.
    """
    abc = linear_loop(case.loop)
    if abc is None:
        return None
    A, B, C = abc
    tau = case.loop.plant.tau
    frequency = np.asarray(frequency, dtype=float)
    z = np.exp(2j * np.pi * frequency * tau)
    eye = np.eye(len(A))
    h = np.array([(C @ np.linalg.solve(zk * eye - A, B))[0, 0] for zk in z])
    return FRF(frequency, h)


def slowest_pole(loop: Loop) -> float:
    """Largest eigenvalue magnitude of the loop's linear(ised) dynamics.

    The open loop's ``Phi``; with a controller, the design's closed-loop eigenvalues
    (state feedback) and the observer's error eigenvalues, or the whole linear
    loop's where :func:`linear_loop` has it.
    """
    abc = linear_loop(loop)  # the open loop's among them
    if abc is not None:
        return float(np.max(np.abs(np.linalg.eigvals(abc[0]))))
    mags = []
    for report in (loop.controller.design_report(), loop.observer.design_report()):
        for key in ("closed_loop_eigenvalues", "error_eigenvalues"):
            for v in report.get(key, []):
                mags.append(abs(complex(*v)) if isinstance(v, list) else abs(v))
    return float(max(mags))


def settling_samples(loop: Loop, tolerance: float = SETTLE_TOLERANCE) -> int:
    """Samples for the slowest mode to decay to ``tolerance`` of its start.

    ``ceil(ln(tolerance) / ln(rho))`` with rho from :func:`slowest_pole`.

    Raises
    ------
    DesignError
        The loop has a mode on or outside the unit circle, or one so slow that it
        would take more than :data:`MAX_SETTLE` samples.
    """
    rho = slowest_pole(loop)
    if not rho < 1:
        raise DesignError(f"the loop has a mode with |eigenvalue| = {rho:.6g} >= 1: it has no "
                          "steady state to measure", key="frf")
    n = math.ceil(math.log(tolerance) / math.log(rho)) if rho > 0 else 1
    if n > MAX_SETTLE:
        raise DesignError(f"the slowest mode (|eigenvalue| = {rho:.8g}) needs {n} samples to "
                          f"settle, more than {MAX_SETTLE}", key="frf")
    return max(n, 1)


def _window(f: float, tau: float) -> int:
    """Samples of the measurement window: whole periods of f, at least the minimum."""
    periods = max(MIN_PERIODS, math.ceil(MIN_WINDOW_S * f))
    return max(int(round(periods / (f * tau))), 3)


def _first_harmonic(y: np.ndarray, t: np.ndarray, f: float) -> complex:
    """``a + j b`` of ``y ~ a sin(2 pi f t) + b cos(2 pi f t) + c`` (least squares)."""
    w = 2 * np.pi * f * t
    X = np.column_stack([np.sin(w), np.cos(w), np.ones_like(t)])
    (a, b, _), *_ = np.linalg.lstsq(X, y, rcond=None)
    return complex(a, b)


def stepped_sine(case: LoopCase, frequency, amplitude: float, seed: int = 0,
                 threads: int | None = None) -> FRF:
    """Stepped-sine FRF: one run per frequency, first harmonic after settling.

    Parameters
    ----------
    case : LoopCase
        The loop (its own drive and initial state are replaced: zero initial state,
        ``amplitude sin(2 pi f k tau)``).
    frequency : array_like
        Hz, each below the Nyquist frequency.
    amplitude : float
        Drive amplitude, V (matters only for a loop that is not linear).
    seed : int
        Noise seed of every run (the noise matters only if the sensors have any).
    threads : int, optional
        Runs simulated at once (default: one per core).
    """
    import os

    from smartbeam_cli.batch import simulate_one

    loop = case.loop
    tau = loop.plant.tau
    frequency = np.asarray(frequency, dtype=float)
    if np.any(frequency <= 0) or np.any(frequency >= 0.5 / tau):
        raise DesignError(f"frequencies must lie in (0, {0.5 / tau:g}) Hz (Nyquist)", key="frf")
    settle = settling_samples(loop)
    n = loop.plant.n

    def one(f: float) -> complex:
        window = _window(f, tau)
        N = settle + window
        t = np.arange(N) * tau
        bound = (sine_divergence_bound(loop, amplitude, f, N) if case.state_bound is None
                 else case.state_bound)
        run = LoopCase(loop, amplitude * np.sin(2 * np.pi * f * t), np.zeros(n), np.zeros(n),
                       bound)
        y = simulate_one(run, seed, with_baseline=False).y
        return _first_harmonic(y[settle:], t[settle:], f) / amplitude

    with ThreadPoolExecutor(max_workers=threads or os.cpu_count() or 1) as pool:
        h = np.array(list(pool.map(one, frequency)))
    return FRF(frequency, h)


def h1(case: LoopCase, fmin: float, fmax: float, method: str, amplitude: float,
       duration: float = 600.0, nperseg: int = 4096, seed: int = 0) -> FRF:
    """H1 estimate from one run driven by a chirp or band-limited noise over [fmin, fmax].

    The chirp is linear from fmin to fmax over ``duration`` s with amplitude
    ``amplitude``; the noise is band-limited to [fmin, fmax] with RMS
    ``amplitude / sqrt(2)`` (a sine's). The first :func:`settling_samples` of the
    response are dropped. Returns the Welch grid's frequencies in [fmin, fmax].
    """
    from scipy.signal import coherence, csd, welch

    from smartbeam_cli.batch import simulate_one
    from smartbeam_cli.excitation import Chirp, RandomNoise

    loop = case.loop
    tau = loop.plant.tau
    settle = settling_samples(loop)
    if method == "chirp":
        drive = Chirp(duration, fmin, fmax, amplitude).signal(tau)
    elif method == "random":
        drive = RandomNoise(duration, amplitude / math.sqrt(2), (fmin, fmax),
                            (seed, 0x667266)).signal(tau)
    else:
        raise DesignError(f"method must be stepped-sine, chirp or random, got {method!r}",
                          key="--method")
    drive = np.concatenate([np.zeros(settle), drive])
    n = loop.plant.n
    run = LoopCase(loop, drive, np.zeros(n), np.zeros(n), case.state_bound)
    y = simulate_one(run, seed, with_baseline=False).y[settle:]
    d = drive[settle:]
    fs = 1.0 / tau
    nperseg = min(nperseg, len(d))
    f, pdd = welch(d, fs=fs, nperseg=nperseg)
    _, pdy = csd(d, y, fs=fs, nperseg=nperseg)
    _, coh = coherence(d, y, fs=fs, nperseg=nperseg)
    keep = (f >= fmin) & (f <= fmax) & (pdd > 0)
    return FRF(f[keep], pdy[keep] / pdd[keep], coh[keep])


def peaks(frf: FRF, prominence_db: float = 3.0) -> list[int]:
    """Indices of the resonance peaks of ``frf``'s magnitude (scipy.signal.find_peaks)."""
    from scipy.signal import find_peaks

    found, _ = find_peaks(frf.magnitude_db, prominence=prominence_db)
    return [int(i) for i in found]


def refine_peak(response, f_lo: float, f_hi: float, points: int = 21,
                xatol: float = 1e-4) -> float:
    """Frequency (Hz) of the largest ``|response(f)|`` in [f_lo, f_hi].

    ``response`` maps a list of frequencies to an FRF. ``points`` frequencies across
    the band locate the peak; a bounded Brent search
    (:func:`scipy.optimize.minimize_scalar`) between its two neighbours then finds it
    to ``xatol`` Hz. A resonance of 0.12 Hz half-power bandwidth needs both: a parabola
    through a 0.06 Hz grid missed the 30.4 Hz peak by 0.3 dB, and Brent alone over a
    2.4 Hz band, seeing only the flat skirts first, settled 0.3 Hz off the peak.
    """
    from scipy.optimize import minimize_scalar

    grid = np.linspace(f_lo, f_hi, points)
    k = int(np.argmax(np.abs(response(grid).response)))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, points - 1)]
    found = minimize_scalar(lambda f: -float(np.abs(response([f]).response[0])),
                            bounds=(lo, hi), method="bounded", options={"xatol": xatol})
    return float(found.x)


#: How the largest amplification was found (frf.json's ``found``).
ON_THE_GRID = "the largest over the measured frequencies"
REFINED = ("refined between the measured frequencies by a bounded search (scipy's "
           "minimize_scalar)")


def _refined_amplification(opened, closed, ol: FRF, cl: FRF, worst: int, amplitude: float,
                           seed: int) -> tuple[FRF, FRF, dict]:
    """The largest closed/open-loop gain near grid point ``worst``, refined.

    :func:`refine_peak` searches between its two neighbours (a stepped sine of both
    loops at each frequency tried); the frequency found joins both curves.

    The grid alone is too coarse near the second mode: 100 points gave 13.3 dB at
    28.37 Hz where the gain peaks at 14.6 dB at 27.93 Hz.
    """
    last = len(cl.frequency) - 1
    lo, hi = cl.frequency[max(worst - 1, 0)], cl.frequency[min(worst + 1, last)]

    def ratio(freqs) -> FRF:
        return FRF(np.asarray(freqs, dtype=float),
                   stepped_sine(closed, freqs, amplitude, seed).response
                   / stepped_sine(opened, freqs, amplitude, seed).response)

    f = refine_peak(ratio, lo, hi)
    ol = ol.merged(stepped_sine(opened, [f], amplitude, seed))
    cl = cl.merged(stepped_sine(closed, [f], amplitude, seed))
    gain = cl.magnitude_db - ol.magnitude_db
    k = int(np.argmax(gain))
    # With sensor noise the search may settle below a grid point's value: the largest
    # measured value is reported either way, and says how it was found.
    found = REFINED if cl.frequency[k] == f else ON_THE_GRID
    return ol, cl, {"frequency_hz": float(cl.frequency[k]), "db": float(gain[k]),
                    "found": found}


METHODS = ("stepped-sine", "chirp", "random")


@dataclass(frozen=True)
class Study:
    """Open- and closed-loop FRFs of one scenario, analytic ones where the loop is linear.

    Attributes
    ----------
    method : str
        ``stepped-sine``, ``chirp`` or ``random``.
    amplitude : float
        Drive amplitude, V.
    open_loop, closed_loop : FRF
        Estimated responses (the same frequencies).
    analytic_open_loop, analytic_closed_loop : FRF or None
        :func:`analytic` at those frequencies (None where the loop is not linear).
    modes : list of dict
        Per open-loop resonance: ``open_loop_peak_hz``, ``open_loop_peak_db``,
        ``closed_loop_db`` (the closed loop's magnitude there) and ``attenuation_db``
        (their difference).
    settling_samples : dict
        Samples waited before measuring, per loop.
    largest_amplification : dict
        Where the closed loop exceeds the open loop most over the measured frequencies:
        ``frequency_hz`` and ``db`` (closed minus open loop; negative if the control
        attenuates everywhere), ``found`` (how: a noise-free stepped sine refines the
        grid's largest between its neighbours), and ``coherent_fraction``, the share
        of frequencies used (H1: both coherences at least :data:`COHERENT`; stepped
        sine: all).
    noise : bool
        Measured with the sensors' noise (else noise-free).
    """

    method: str
    amplitude: float
    open_loop: FRF
    closed_loop: FRF
    analytic_open_loop: FRF | None
    analytic_closed_loop: FRF | None
    modes: list
    settling_samples: dict
    largest_amplification: dict
    noise: bool = False

    @property
    def conditions(self) -> str:
        """How it was measured, for titles: ``"with sensor noise, 0.4 V"``."""
        return f"{'with sensor noise' if self.noise else 'noise-free'}, {self.amplitude:g} V"


def measure(case: LoopCase, method: str = "stepped-sine", fmin: float = 1.0,
            fmax: float | None = None, points: int = 100, amplitude: float | None = None,
            noise: bool = False, seed: int = 0) -> Study:
    """The scenario's open- and closed-loop FRFs, their resonances and the attenuation there.

    Parameters
    ----------
    case : LoopCase
        The scenario's loop (its drive sets the default amplitude: its peak, 1 V if 0).
    method : {"stepped-sine", "chirp", "random"}
        See the module docstring. Stepped-sine frequencies are ``points`` values,
        evenly spaced in log from fmin to fmax; chirp and random give the Welch grid
        in [fmin, fmax] (``points`` is not used).
    fmin, fmax : float
        Hz; fmax defaults to 90 % of the Nyquist frequency.
    noise : bool
        Keep the sensor noise (seeded by ``seed``); noise-free by default.

    Raises
    ------
    DesignError
        A bad band or method, or a loop without a steady state.
    """
    tau = case.loop.plant.tau
    nyquist = 0.5 / tau
    fmax = 0.9 * nyquist if fmax is None else fmax
    if method not in METHODS:
        raise DesignError(f"must be one of {', '.join(METHODS)}, got {method!r}", key="--method")
    if not 0 < fmin < fmax < nyquist:
        raise DesignError(f"need 0 < fmin < fmax < {nyquist:g} Hz (Nyquist), got fmin = "
                          f"{fmin:g}, fmax = {fmax:g}", key="--fmin/--fmax")
    if amplitude is None:
        peak = float(np.max(np.abs(case.disturbance)))
        amplitude = peak if peak > 0 else 1.0
    closed = case if noise else without_noise(case)
    opened = open_loop_case(closed)
    settle = {"open_loop": settling_samples(opened.loop),
              "closed_loop": settling_samples(closed.loop)}

    def estimate(c, freqs=None):
        if method == "stepped-sine":
            return stepped_sine(c, freqs, amplitude, seed)
        return h1(c, fmin, fmax, method, amplitude, seed=seed)

    if method == "stepped-sine":
        longest = max(settle.values()) + _window(fmin, tau)
        if longest > MAX_RUN_SAMPLES:
            shown = f"{longest:,}" if longest < 1e15 else f"{float(longest):.3g}"
            raise DesignError(f"{fmin:g} Hz needs runs of {shown} samples (settling and "
                              f"{MIN_PERIODS} periods), more than {MAX_RUN_SAMPLES:,}: raise "
                              "--fmin", key="--fmin")
    freqs = np.geomspace(fmin, fmax, points) if method == "stepped-sine" else None
    ol, cl = estimate(opened, freqs), estimate(closed, freqs)
    modes = []
    last = len(ol.frequency) - 1
    # Brackets first: merging a refined peak into the curves shifts the indices after it.
    brackets = [(i, ol.frequency[max(i - 1, 0)], ol.frequency[min(i + 1, last)])
                for i in peaks(ol)]
    for i, lo, hi in brackets:
        if method == "stepped-sine":
            f_pk = refine_peak(lambda f: stepped_sine(opened, f, amplitude, seed), lo, hi)
            # The peak joins both curves: the files and the plot show the value reported.
            ol = ol.merged(stepped_sine(opened, [f_pk], amplitude, seed))
            cl = cl.merged(stepped_sine(closed, [f_pk], amplitude, seed))
            j = int(np.flatnonzero(ol.frequency == f_pk)[0])
            db_pk, cl_db = float(ol.magnitude_db[j]), float(cl.magnitude_db[j])
        else:
            f_pk, db_pk = float(ol.frequency[i]), float(ol.magnitude_db[i])
            cl_db = float(cl.magnitude_db[i])
        modes.append({"open_loop_peak_hz": f_pk, "open_loop_peak_db": db_pk,
                      "closed_loop_db": cl_db, "attenuation_db": db_pk - cl_db})
    gain = cl.magnitude_db - ol.magnitude_db
    usable = np.ones(len(gain), dtype=bool)
    if ol.coherence is not None:
        # Where d and y are not coherent the ratio is the noise's, not the loop's.
        usable = (ol.coherence >= COHERENT) & (cl.coherence >= COHERENT)
    if np.any(usable):
        worst = int(np.flatnonzero(usable)[np.argmax(gain[usable])])
        amplification = {"frequency_hz": float(cl.frequency[worst]), "db": float(gain[worst]),
                         "found": ON_THE_GRID}
        # With sensor noise each frequency's value is a draw: a search would pick the
        # largest of more draws, not a better estimate.
        if method == "stepped-sine" and not noise:
            ol, cl, amplification = _refined_amplification(opened, closed, ol, cl, worst,
                                                           amplitude, seed)
            usable = np.ones(len(cl.frequency), dtype=bool)
    else:
        amplification = {"frequency_hz": float("nan"), "db": float("nan"),
                         "found": "no coherent frequency"}
    amplification["coherent_fraction"] = float(np.mean(usable))
    return Study(method, float(amplitude), ol, cl, analytic(opened, ol.frequency),
                 analytic(closed, cl.frequency), modes, settle, amplification, bool(noise))


def table(study: Study):
    """``frf.csv``'s columns as a pandas DataFrame (one row per frequency)."""
    import pandas as pd

    cols = {"frequency_hz": study.open_loop.frequency}
    for name, frf in (("open_loop", study.open_loop), ("closed_loop", study.closed_loop)):
        cols[f"{name}_magnitude_db"] = frf.magnitude_db
        cols[f"{name}_phase_deg"] = frf.phase_deg
        if frf.coherence is not None:
            cols[f"{name}_coherence"] = frf.coherence
    for name, frf in (("open_loop", study.analytic_open_loop),
                      ("closed_loop", study.analytic_closed_loop)):
        if frf is not None:
            cols[f"analytic_{name}_magnitude_db"] = frf.magnitude_db
            cols[f"analytic_{name}_phase_deg"] = frf.phase_deg
    return pd.DataFrame(cols)
