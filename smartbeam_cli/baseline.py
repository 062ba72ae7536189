r"""The open-loop baseline and the attenuation of a run against it.

Vibration control is judged against the uncontrolled structure: the same plant,
the same disturbance drive d(k) and initial state, and u = 0,

.. math:: x(k+1) = \Phi_\tau x(k) + E_\tau d(k), \quad y_{ol}(k) = C x(k).

It does not depend on the sensor noise, so it is computed once per loop and
disturbance (by :func:`scipy.signal.dlsim`, an implementation independent of both
engines; the result is cached like every scipy result, see :mod:`.cache`), and every
run of that loop is compared with it:

- ``attenuation_db = 10 log10(open_loop_output_ise / output_ise)``: the output ISE
  reduction in dB, positive when the control helps;
- ``peak_attenuation_db = 20 log10(open_loop_max_abs_output / max_abs_output)``;
- ``segment_<i>_attenuation_db``: the ISE ratio over the samples of excitation
  segment i (0-based), in dB.

A run of an open loop *is* its baseline: it reports 0 dB exactly. An unstable open loop
(an eigenvalue of Phi on or outside the unit circle) has no baseline to attenuate
against: its output grows with the run's length, so every attenuation metric and the
baseline's indices are NaN, and the verdict says why. This module may
touch only numbers; it imports the plant model's type and the cache.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace

import numpy as np

from smartbeam_cli.cache import cached


@dataclass(frozen=True)
class Baseline:
    """The uncontrolled response of one loop to its disturbance.

    Attributes
    ----------
    y : ndarray (N,)
        Open-loop controlled output ``y_ol(k)``, V.
    output_ise : float
        ``sum_k y_ol(k)^2``, V^2.
    output_iae : float
        ``sum_k |y_ol(k)|``, V.
    max_abs_output : float
        ``max_k |y_ol(k)|``, V.
    segment_ise : ndarray (S,)
        ``sum y_ol(k)^2`` over the samples of each excitation segment, V^2.
    stable : bool
        The open loop is stable; if not, the indices above are NaN.
    """

    y: np.ndarray
    output_ise: float
    output_iae: float
    max_abs_output: float
    segment_ise: np.ndarray
    stable: bool = True
    #: ``max_k max_i |x_ol,i(k)|``, the open loop's largest state entry (NaN if unstable).
    peak_state: float = float("nan")


def segment_bounds(ends) -> list[tuple[int, int]]:
    """``(start, stop)`` sample ranges of segments whose exclusive ends are ``ends``."""
    ends = [int(e) for e in ends]
    return list(zip([0, *ends[:-1]], ends, strict=True))


def open_loop_output(Phi, E_d, C, d, x0) -> np.ndarray:
    """``y_ol(k)``, k = 0..N-1, of ``x(k+1) = Phi x + E_d d``, ``y = C x``, ``x(0) = x0``.

    Computed by :func:`scipy.signal.dlsim` (cached bit for bit, keyed by the exact
    inputs).
    """
    return open_loop_response(Phi, E_d, C, d, x0)[0]


def open_loop_response(Phi, E_d, C, d, x0) -> tuple[np.ndarray, float]:
    """:func:`open_loop_output`'s ``y_ol`` and ``max_k max_i |x_i(k)|``, k = 0..N-1."""
    Phi = np.asarray(Phi, dtype=float)
    E_d = np.asarray(E_d, dtype=float).reshape(-1, 1)
    C = np.asarray(C, dtype=float).reshape(1, -1)
    d = np.ascontiguousarray(d, dtype=float)
    x0 = np.asarray(x0, dtype=float)

    def compute():
        from scipy.signal import dlsim

        if len(d) == 1:  # dlsim needs two samples; one sample's output is C x0
            return {"y": np.array([float(C[0] @ x0)]), "x_peak": np.array(np.max(np.abs(x0)))}
        # An unstable open loop may overflow: its output is then not finite (and no
        # baseline, see baseline()), its peak state inf.
        with np.errstate(invalid="ignore", over="ignore"):
            _, y, x = dlsim((Phi, E_d, C, np.zeros((1, 1)), 1.0), d.reshape(-1, 1), x0=x0)
            peak = float(np.max(np.abs(x)))
        peak = peak if np.isfinite(peak) else np.inf
        return {"y": np.asarray(y[:, 0], dtype=float), "x_peak": np.array(peak)}

    # The drive enters the key by its digest: a 10^7-sample drive as hex would be 160 MB.
    key = {"Phi": Phi, "E": E_d, "C": C, "x0": x0, "N": len(d),
           "d_sha256": hashlib.sha256(d.tobytes()).hexdigest()}
    got = cached("dlsim_open_loop", key, compute)
    return got["y"], float(got["x_peak"])


#: Baselines of the loops seen last, by the identity of their (frozen) plant and a digest
#: of their drive and initial state; the plant is kept alive here, so its id is never
#: reused while its entry lives. A recorded run or a batch asks for the same loop's
#: baseline again and again, and the scipy cache's key (JSON of the inputs) cost a third
#: of a 1000-sample compiled run.
_RECENT: dict = {}


def baseline(case) -> Baseline:
    """The open-loop baseline of a :class:`~smartbeam_cli.engine.LoopCase`."""
    p = case.loop.plant
    d = np.ascontiguousarray(case.disturbance, dtype=float)
    x0 = np.ascontiguousarray(case.x0, dtype=float)
    digest = hashlib.blake2b(d, digest_size=16)  # the arrays' bytes, read in place
    digest.update(x0)
    key = (id(p), digest.digest(), tuple(case.segments))
    hit = _RECENT.get(key)
    if hit is not None and hit[0] is p:
        return hit[1]
    y, peak = open_loop_response(p.Phi, p.E_d, p.C, d, x0)
    stable = open_loop_stable(p.Phi)
    base = from_output(y, case.segments, stable)
    if stable:
        base = replace(base, peak_state=peak)
    if len(_RECENT) >= 64:
        _RECENT.pop(next(iter(_RECENT)))
    _RECENT[key] = (p, base)
    return base


#: A run whose state or estimate has an entry beyond this many times the open loop's
#: largest (or, if that is below 1, beyond this many state units) has diverged: its
#: default ``plant.state_bound`` (:func:`divergence_bound`). 120 dB above the
#: uncontrolled structure, where no loop that works goes, and far below where a double
#: overflows: a diverging loop grows geometrically, so it crosses such a bound within a
#: few tens of samples of crossing any other.
DIVERGENCE_FACTOR = 1e6
#: What a run's error says after "exceeds the bound B" (both engines).
DIVERGED = "the run diverged (plant.state_bound; by default 1e6 x the open loop's largest state)"


def divergence_bound(case) -> float:
    """The bound on every ``|x_i|`` and ``|x_hat_i|`` beyond which a run has diverged.

    ``DIVERGENCE_FACTOR`` times the largest of 1, the initial state's and estimate's
    entries, and the open loop's state over the run (of the plant, and of the design
    model where it differs, whose coordinates the estimate is in). The floor of 1 (a
    state unit) keeps a tiny drive from making the loop's own noise-driven or
    nonlinear motion look like divergence. An open loop that is not stable has no
    such response: its scale is then what a marginally stable one could reach,
    ``max|E_d| * sum_k |d(k)|``.
    """
    loop = case.loop
    d = np.asarray(case.disturbance, dtype=float)
    x0 = np.asarray(case.x0, dtype=float)
    drive = float(np.sum(np.abs(d)))
    base = baseline(case)
    scales = [1.0, float(np.max(np.abs(x0), initial=0.0)),
              float(np.max(np.abs(np.asarray(case.x_hat0, dtype=float)), initial=0.0)),
              base.peak_state if base.stable else _marginal(loop.plant, drive)]
    if loop.model is not loop.plant:
        m = loop.model
        scales.append(open_loop_response(m.Phi, m.E_d, m.C, d, np.zeros(m.n))[1]
                      if open_loop_stable(m.Phi) else _marginal(m, drive))
    return DIVERGENCE_FACTOR * max(scales)  # inf where a response overflowed: no bound


def _marginal(p, drive: float) -> float:
    """What a marginally stable open loop of ``p`` could reach under ``sum |d|`` = drive."""
    return float(np.max(np.abs(p.E_d))) * drive


def sine_divergence_bound(loop, amplitude: float, frequency: float, n_samples: int) -> float:
    """:func:`divergence_bound` of a run from rest driven by ``amplitude sin(2 pi f t)``.

    The open loop's state there is the steady sine of amplitude ``amplitude
    |(e^{j 2 pi f tau} I - Phi)^{-1} E_d|`` per entry (the transient from rest stays
    within a small multiple of it, which the factor covers); computed without
    simulating, since a stepped-sine frequency response runs one such run a
    frequency. An unstable open loop: ``max|E_d| * amplitude * n_samples``.
    """
    scales = [1.0]
    for p in [loop.plant] if loop.model is loop.plant else [loop.plant, loop.model]:
        if open_loop_stable(p.Phi):
            z = np.exp(2j * np.pi * frequency * p.tau)
            gain = np.linalg.solve(z * np.eye(p.n) - p.Phi, p.E_d[:, 0])
            scales.append(abs(amplitude) * float(np.max(np.abs(gain))))
        else:
            scales.append(_marginal(p, abs(amplitude) * n_samples))
    return DIVERGENCE_FACTOR * max(scales)


def open_loop_stable(Phi) -> bool:
    """Whether every eigenvalue of ``Phi`` lies inside the unit circle."""
    return bool(np.max(np.abs(np.linalg.eigvals(np.asarray(Phi, dtype=float)))) < 1)


def from_output(y, segment_ends, stable: bool = True) -> Baseline:
    """The baseline numbers of the open-loop output ``y`` (N,); segments end at ``segment_ends``.

    Not ``stable``: the indices are NaN (no baseline), ``y`` is kept where finite.
    """
    y = np.asarray(y, dtype=float)
    if not stable:
        with np.errstate(invalid="ignore"):
            y = np.where(np.isfinite(y), y, np.nan)
        nan = float("nan")
        return Baseline(y, nan, nan, nan, np.full(len(segment_bounds(segment_ends)), nan),
                        False)
    seg = np.array([np.sum(y[a:b] ** 2) for a, b in segment_bounds(segment_ends)])
    return Baseline(y, float(np.sum(y**2)), float(np.sum(np.abs(y))), float(np.max(np.abs(y))),
                    seg)


def ratio_db(reference, value, power: float = 10.0):
    """``power * log10(reference / value)``, element-wise, as float arrays.

    0 / 0 is 0 dB (nothing to attenuate, nothing left); x / 0 with x > 0 is +inf;
    NaN stays NaN (a failed run).
    """
    reference = np.asarray(reference, dtype=float)
    value = np.asarray(value, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = power * np.log10(reference / value)
    both_zero = (reference == 0) & (value == 0)
    return np.where(both_zero, 0.0, out)


def attenuation(output_ise, output_iae, max_abs_output, segment_ise, base: Baseline,
                open_loop: bool) -> dict[str, np.ndarray]:
    """Attenuation metrics of runs (arrays over runs, or scalars) against ``base``.

    Parameters
    ----------
    output_ise, output_iae, max_abs_output : array_like
        The runs' closed-loop ``output_ise`` (V^2), ``output_iae`` and
        ``max_abs_output`` (V).
    segment_ise : array_like (..., S)
        The runs' output ISE over each excitation segment, V^2.
    base : Baseline
        The loop's open-loop baseline.
    open_loop : bool
        The loop has no controller: each run is its own baseline (0 dB exactly).

    Returns
    -------
    dict
        ``open_loop_output_ise``, ``open_loop_output_iae``, ``open_loop_max_abs_output``,
        ``attenuation_db``,
        ``peak_attenuation_db`` and ``segment_<i>_attenuation_db``.
    """
    output_ise = np.asarray(output_ise, dtype=float)
    output_iae = np.asarray(output_iae, dtype=float)
    max_abs_output = np.asarray(max_abs_output, dtype=float)
    segment_ise = np.asarray(segment_ise, dtype=float)
    if open_loop and base.stable:
        ol_ise, ol_iae, ol_max, ol_seg = output_ise, output_iae, max_abs_output, segment_ise
    else:
        ol_ise = np.full(output_ise.shape, base.output_ise)
        ol_iae = np.full(output_ise.shape, base.output_iae)
        ol_max = np.full(output_ise.shape, base.max_abs_output)
        ol_seg = np.broadcast_to(base.segment_ise, segment_ise.shape)
    failed = np.isnan(output_ise)
    out = {
        "open_loop_output_ise": np.where(failed, np.nan, ol_ise),
        "open_loop_output_iae": np.where(failed, np.nan, ol_iae),
        "open_loop_max_abs_output": np.where(failed, np.nan, ol_max),
        "attenuation_db": ratio_db(ol_ise, output_ise),
        "peak_attenuation_db": ratio_db(ol_max, max_abs_output, power=20.0),
    }
    seg_db = ratio_db(ol_seg, segment_ise)
    for i in range(segment_ise.shape[-1]):
        out[f"segment_{i}_attenuation_db"] = seg_db[..., i]
    return out


def verdict(attenuation_db: float, open_loop_max_abs_eig: float | None = None) -> str:
    """One line saying whether, and by how much, the control helps (output ISE).

    ``open_loop_max_abs_eig``: the largest |eigenvalue| of Phi, where known; at 1 or
    more the open loop is unstable and there is nothing to attenuate against.
    """
    if open_loop_max_abs_eig is not None and not open_loop_max_abs_eig < 1:
        return (f"the open loop is unstable (largest |eigenvalue| of Phi_tau "
                f"{open_loop_max_abs_eig:.6g}): its output grows without bound, so no "
                "attenuation against it is defined (the attenuation metrics are null)")
    if not np.isfinite(attenuation_db):
        if attenuation_db > 0:
            return "control removes the output entirely against the open loop"
        if attenuation_db < 0:
            return ("the open loop does not move (no drive, zero initial state): all of the "
                    "closed loop's output is the control's own")
        return "no attenuation: the run failed"
    if abs(attenuation_db) < 0.05:
        return (f"control changes the output ISE by {attenuation_db:+.2f} dB against the open "
                "loop: no measurable effect")
    if attenuation_db > 0:
        return f"control reduces the output ISE by {attenuation_db:.1f} dB against the open loop"
    return (f"control INCREASES the output ISE by {-attenuation_db:.1f} dB against the open "
            "loop")
