"""Excitation: the disturbance actuator's drive signal d(k), V, as a schedule of segments.

The paper (Section 5) excites the first mode, then the second, for 5 s each:
5.5 Hz then 30.4 Hz. Each segment starts its own time at 0, so a sine
segment starts at phase 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from smartbeam_cli.errors import DesignError

SEGMENT_KINDS = ("sine", "constant", "zero")
#: Longest run accepted, samples: the engine keeps every signal in memory, about 200 bytes
#: a sample for the paper's loop, so 10^7 samples is ~2 GB.
MAX_SAMPLES = 10_000_000
#: Fraction of the Nyquist rate above which a sine segment gets a warning.
NEAR_NYQUIST = 0.8


@dataclass(frozen=True)
class Segment:
    """One piece of the schedule.

    Parameters
    ----------
    kind : {"sine", "constant", "zero"}
        ``amplitude * sin(2 pi frequency t)``, ``amplitude``, or 0.
    duration : float
        Length, s; rounded to the nearest whole number of samples (ties to even,
        Python's ``round``). :meth:`Schedule.checks` warns when rounding happens.
    amplitude : float
        V (ignored for ``zero``).
    frequency : float
        Hz (``sine`` only).
    """

    kind: str
    duration: float
    amplitude: float = 0.0
    frequency: float = 0.0

    def samples(self, tau: float) -> int:
        """Number of samples of this segment at sampling interval ``tau``."""
        return int(round(self.duration / tau))

    def signal(self, tau: float) -> np.ndarray:
        """The segment's samples ``d(k)``, V, with time restarting at 0."""
        t = np.arange(self.samples(tau)) * tau
        if self.kind == "sine":
            return self.amplitude * np.sin(2.0 * np.pi * self.frequency * t)
        if self.kind == "constant":
            return np.full(t.shape, float(self.amplitude))
        return np.zeros(t.shape)

    def rate_bound(self) -> float:
        """Bound on ``|d'(t)|`` within the segment, V/s."""
        if self.kind == "sine":
            return abs(2.0 * np.pi * self.frequency * self.amplitude)
        return 0.0


class Schedule:
    """A sequence of segments, played one after the other.

    Parameters
    ----------
    segments : sequence of Segment
        At least one segment, each at least one sample long.
    """

    def __init__(self, segments: list[Segment]):
        if not segments:
            raise DesignError("the excitation schedule is empty", key="excitation")
        self.segments = list(segments)

    def signal(self, tau: float) -> np.ndarray:
        """All samples ``d(0..N-1)``, V."""
        total = sum(max(seg.samples(tau), 0) for seg in self.segments)
        if total > MAX_SAMPLES:
            raise DesignError(f"the schedule has {total} samples at tau = {tau:g} s, more than "
                              f"the limit of {MAX_SAMPLES}", key="excitation")
        for i, seg in enumerate(self.segments):
            if seg.kind not in SEGMENT_KINDS:
                raise DesignError(f"kind must be one of {SEGMENT_KINDS}",
                                  key=f"excitation.{i}.kind")
            if seg.samples(tau) < 1:
                raise DesignError(
                    f"duration {seg.duration} s is shorter than one sample ({tau} s)",
                    key=f"excitation.{i}.duration")
            if seg.kind == "sine" and seg.frequency >= 0.5 / tau:
                raise DesignError(
                    f"frequency {seg.frequency} Hz is at or above the Nyquist rate "
                    f"{0.5 / tau:g} Hz", key=f"excitation.{i}.frequency")
        return np.concatenate([seg.signal(tau) for seg in self.segments])

    def checks(self, tau: float) -> list[dict]:
        """Soft checks of the schedule at ``tau``.

        Each is a dict with ``name``, ``passed``, ``value``, ``soft`` (True),
        ``key`` and ``message`` (the warning when not passed):

        - a duration that is not a whole number of samples (it is rounded);
        - a sine above :data:`NEAR_NYQUIST` of the Nyquist rate (fewer than
          2 / NEAR_NYQUIST samples a period: the sampled sine is poorly resolved and
          the ZOH model's phase lag is large).
        """
        out = []
        for i, seg in enumerate(self.segments):
            exact = seg.duration / tau
            n = seg.samples(tau)
            whole = abs(exact - n) <= 1e-9 * max(1.0, abs(exact))
            out.append({
                "name": f"excitation {i} duration is a whole number of samples",
                "passed": bool(whole), "value": float(exact), "soft": True,
                "key": f"excitation.{i}.duration",
                "message": f"{seg.duration:g} s is {exact:.6g} samples at tau = {tau:g} s; "
                           f"rounded to {n} samples ({n * tau:.6g} s)"})
            if seg.kind == "sine":
                ratio = seg.frequency / (0.5 / tau)
                out.append({
                    "name": f"excitation {i} frequency below {NEAR_NYQUIST:.0%} of Nyquist",
                    "passed": bool(ratio <= NEAR_NYQUIST), "value": float(ratio),
                    "soft": True, "key": f"excitation.{i}.frequency",
                    "message": f"{seg.frequency:g} Hz is {ratio:.0%} of the Nyquist rate "
                               f"{0.5 / tau:g} Hz ({2 / ratio if ratio else np.inf:.3g} samples "
                               "a period); the sampled sine is poorly resolved"})
        return out

    def rate_bound(self) -> float:
        """Bound on ``|d'(t)|`` over the schedule, V/s (ignores the jumps between segments)."""
        return max(seg.rate_bound() for seg in self.segments)
