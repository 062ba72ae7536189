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


@dataclass(frozen=True)
class Segment:
    """One piece of the schedule.

    Parameters
    ----------
    kind : {"sine", "constant", "zero"}
        ``amplitude * sin(2 pi frequency t)``, ``amplitude``, or 0.
    duration : float
        Length, s; rounded to the nearest whole number of samples.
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

    def rate_bound(self) -> float:
        """Bound on ``|d'(t)|`` over the schedule, V/s (ignores the jumps between segments)."""
        return max(seg.rate_bound() for seg in self.segments)
