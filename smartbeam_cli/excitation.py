"""Excitation: the disturbance actuator's drive signal d(k), V, as a schedule of segments.

The paper (Section 5) excites the first mode, then the second, for 5 s each:
5.5 Hz then 30.4 Hz. Each segment starts its own time at 0, so a sine or a chirp
segment starts at phase 0 (d = 0).

Kinds (each a small frozen dataclass with the same interface: ``samples(tau)``,
``signal(tau)``, ``rate_bound(tau)``, ``checks(tau, i)``):

- ``sine``: ``amplitude sin(2 pi f t)``;
- ``constant`` and ``step``: ``amplitude`` held for ``duration`` (a step is a
  constant segment after a zero one, or at the start);
- ``zero``: no drive;
- ``impulse``: ``amplitude`` for one sample;
- ``chirp``: :func:`scipy.signal.chirp` from ``f0`` to ``f1`` over ``duration``,
  linear or logarithmic, as a sine (``phi = -90``) times ``amplitude``;
- ``random``: Gaussian noise band-limited to ``[f_lo, f_hi]`` (every Fourier
  component outside the band removed), scaled to exactly ``rms``, from its own seed;
- ``file``: a measured drive from a CSV file, linearly interpolated onto the sample
  grid (:func:`numpy.interp`).

This module may touch only the CSV files that ``file`` segments name (read only).
"""

from __future__ import annotations

import functools
import io
import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from smartbeam_cli.errors import DesignError

SEGMENT_KINDS = ("sine", "constant", "step", "zero", "impulse", "chirp", "random", "file")
#: Longest schedule accepted, samples. A recorded run keeps every signal in memory and
#: writes it as CSV, about 1 kB a sample for the paper's loop (measured): 10^7 samples
#: need ~10 GB, which the memory check (SMARTBEAM_MAX_MEMORY_GB, default 4) refuses
#: first; batches keep only metrics and may use the whole length.
MAX_SAMPLES = 10_000_000
#: Fraction of the Nyquist frequency above which a frequency gets a warning.
NEAR_NYQUIST = 0.8
#: Largest drive file read, bytes.
MAX_FILE_BYTES = 200 * 2**20


def _whole_samples(duration: float, tau: float) -> int:
    return int(round(duration / tau))


def _duration_check(i: int, duration: float, tau: float) -> dict:
    exact = duration / tau
    n = _whole_samples(duration, tau)
    whole = abs(exact - n) <= 1e-9 * max(1.0, abs(exact))
    return {"name": f"excitation {i} duration is a whole number of samples",
            "passed": bool(whole), "value": float(exact), "soft": True,
            "key": f"excitation.{i}.duration",
            "message": f"{duration:g} s is {n} samples at tau = {tau:g} s" if whole else
                       f"{duration:g} s is {exact:.6g} samples at tau = {tau:g} s; "
                       f"rounded to {n} samples ({n * tau:.6g} s)"}


def _nyquist_check(i: int, key: str, frequency: float, tau: float, what: str) -> dict:
    ratio = frequency / (0.5 / tau)
    passed = bool(ratio <= NEAR_NYQUIST)
    # A passing check states the fact only; the consequence belongs to a failing one.
    return {"name": f"excitation {i} {key} below {NEAR_NYQUIST:.0%} of Nyquist",
            "passed": passed, "value": float(ratio), "soft": True,
            "key": f"excitation.{i}.{key}",
            "message": f"{frequency:g} Hz is {ratio:.0%} of the Nyquist frequency {0.5 / tau:g} Hz "
                       f"({2 / ratio if ratio else np.inf:.3g} samples a period)"
                       + ("" if passed else f"; {what}")}


def _below_nyquist(i: int, key: str, frequency: float, tau: float) -> None:
    if frequency >= 0.5 / tau:
        raise DesignError(f"frequency {frequency:g} Hz is at or above the Nyquist frequency "
                          f"{0.5 / tau:g} Hz", key=f"excitation.{i}.{key}")


@dataclass(frozen=True)
class Segment:
    """A sine, constant, step, zero or impulse segment.

    Parameters
    ----------
    kind : {"sine", "constant", "step", "zero", "impulse"}
        ``amplitude * sin(2 pi frequency t)``, ``amplitude`` (constant and step),
        0, or ``amplitude`` for one sample (impulse).
    duration : float
        Length, s; rounded to the nearest whole number of samples (ties to even,
        Python's ``round``). :meth:`checks` warns when rounding happens. Ignored for
        an impulse (one sample).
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
        return 1 if self.kind == "impulse" else _whole_samples(self.duration, tau)


    def signal(self, tau: float) -> np.ndarray:
        """The segment's samples ``d(k)``, V, with time restarting at 0."""
        t = np.arange(self.samples(tau)) * tau
        if self.kind == "sine":
            return self.amplitude * np.sin(2.0 * np.pi * self.frequency * t)
        if self.kind in ("constant", "step", "impulse"):
            return np.full(t.shape, float(self.amplitude))
        return np.zeros(t.shape)

    def validate(self, tau: float, i: int) -> None:
        """Hard checks at ``tau``; :class:`DesignError` naming ``excitation.<i>``."""
        if self.kind not in SEGMENT_KINDS:
            raise DesignError(f"kind must be one of {SEGMENT_KINDS}", key=f"excitation.{i}.kind")
        if self.samples(tau) < 1:
            raise DesignError(f"duration {self.duration} s is shorter than one sample ({tau} s)",
                              key=f"excitation.{i}.duration")
        if self.kind == "sine":
            _below_nyquist(i, "frequency", self.frequency, tau)

    def rate_bound(self, tau: float | None = None) -> float:
        """Bound on ``|d'(t)|`` within the segment, V/s (jumps are not counted)."""
        if self.kind == "sine":
            return abs(2.0 * np.pi * self.frequency * self.amplitude)
        return 0.0

    def checks(self, tau: float, i: int) -> list[dict]:
        """Soft checks (see :meth:`Schedule.checks`)."""
        out = [] if self.kind == "impulse" else [_duration_check(i, self.duration, tau)]
        if self.kind == "sine":
            out.append(_nyquist_check(i, "frequency", self.frequency, tau,
                                      "the sampled sine is poorly resolved"))
        return out


@dataclass(frozen=True)
class Chirp:
    """A swept sine from ``f0`` to ``f1`` Hz over ``duration`` s (:func:`scipy.signal.chirp`).

    ``method`` is ``"linear"`` or ``"logarithmic"`` (scipy's meaning: the
    instantaneous frequency goes linearly, or geometrically, from ``f0`` at t = 0 to
    ``f1`` at t = ``duration``). ``d = amplitude * chirp(t, f0, duration, f1, method,
    phi=-90)``: a sine, starting at 0 like the sine segments.
    """

    duration: float
    f0: float
    f1: float
    amplitude: float
    method: str = "linear"
    kind: str = field(default="chirp", init=False)

    def samples(self, tau: float) -> int:
        """Number of samples at ``tau``."""
        return _whole_samples(self.duration, tau)

    def signal(self, tau: float) -> np.ndarray:
        """The samples, V."""
        from scipy.signal import chirp

        t = np.arange(self.samples(tau)) * tau
        return self.amplitude * chirp(t, self.f0, self.duration, self.f1, method=self.method,
                                      phi=-90.0)

    def instantaneous_frequency(self, t) -> np.ndarray:
        """Hz at times ``t`` (s), as scipy.signal.chirp defines it."""
        t = np.asarray(t, dtype=float)
        if self.method == "linear":
            return self.f0 + (self.f1 - self.f0) * t / self.duration
        return self.f0 * (self.f1 / self.f0) ** (t / self.duration)

    def validate(self, tau: float, i: int) -> None:
        """Hard checks: at least one sample, both frequencies below Nyquist."""
        if self.samples(tau) < 1:
            raise DesignError(f"duration {self.duration} s is shorter than one sample ({tau} s)",
                              key=f"excitation.{i}.duration")
        for key in ("f0", "f1"):
            _below_nyquist(i, key, getattr(self, key), tau)

    def rate_bound(self, tau: float | None = None) -> float:
        """``2 pi max(f0, f1) |amplitude|``, V/s."""
        return abs(2.0 * np.pi * max(self.f0, self.f1) * self.amplitude)

    def checks(self, tau: float, i: int) -> list[dict]:
        """Duration and near-Nyquist soft checks."""
        return [_duration_check(i, self.duration, tau),
                *(_nyquist_check(i, key, getattr(self, key), tau, "the sampled chirp is "
                                 "poorly resolved there") for key in ("f0", "f1"))]


@dataclass(frozen=True)
class RandomNoise:
    """Gaussian noise band-limited to ``band`` = (f_lo, f_hi) Hz, scaled to ``rms`` V.

    White Gaussian samples from ``numpy.random.default_rng(seed)`` are transformed
    (``numpy.fft.rfft``), every component outside ``f_lo <= f <= f_hi`` is set to
    zero, the rest transformed back and scaled so that the segment's RMS is exactly
    ``rms``. Its own seed: independent of the sensor noise.
    """

    duration: float
    rms: float
    band: tuple[float, float]
    seed: int | tuple[int, ...]
    kind: str = field(default="random", init=False)

    def samples(self, tau: float) -> int:
        """Number of samples at ``tau``."""
        return _whole_samples(self.duration, tau)

    def signal(self, tau: float) -> np.ndarray:
        """The samples, V."""
        n = self.samples(tau)
        white = np.random.default_rng(self.seed).standard_normal(n)
        spectrum = np.fft.rfft(white)
        f = np.fft.rfftfreq(n, tau)
        lo, hi = self.band
        spectrum[(f < lo) | (f > hi)] = 0.0
        x = np.fft.irfft(spectrum, n)
        power = float(np.mean(x**2))
        if power == 0.0:
            return np.zeros(n)
        return x * (self.rms / math.sqrt(power))

    def validate(self, tau: float, i: int) -> None:
        """Hard checks: enough samples, a band below Nyquist with a frequency bin in it."""
        n = self.samples(tau)
        if n < 2:
            raise DesignError(f"duration {self.duration} s is shorter than two samples",
                              key=f"excitation.{i}.duration")
        lo, hi = self.band
        if not 0 <= lo < hi:
            raise DesignError(f"band [{lo:g}, {hi:g}] Hz must have 0 <= f_lo < f_hi",
                              key=f"excitation.{i}.band")
        if lo >= 0.5 / tau:
            raise DesignError(f"band starts at {lo:g} Hz, at or above the Nyquist frequency "
                              f"{0.5 / tau:g} Hz", key=f"excitation.{i}.band")
        if hi >= 0.5 / tau:
            raise DesignError(f"band ends at {hi:g} Hz, at or above the Nyquist frequency "
                              f"{0.5 / tau:g} Hz", key=f"excitation.{i}.band")
        f = np.fft.rfftfreq(n, tau)
        if not np.any((f >= lo) & (f <= hi) & (f > 0)):
            raise DesignError(f"band [{lo:g}, {hi:g}] Hz holds no frequency of a "
                              f"{n * tau:g} s segment (resolution {1 / (n * tau):g} Hz)",
                              key=f"excitation.{i}.band")

    def rate_bound(self, tau: float | None = None) -> float:
        """Largest ``|d(k+1) - d(k)| / tau`` of the samples, V/s (the sampled signal's slope)."""
        if tau is None:
            return 2.0 * np.pi * self.band[1] * 4.0 * self.rms  # ~4 sigma, before sampling
        d = self.signal(tau)
        return float(np.max(np.abs(np.diff(d))) / tau) if len(d) > 1 else 0.0

    def checks(self, tau: float, i: int) -> list[dict]:
        """Duration and near-Nyquist soft checks."""
        return [_duration_check(i, self.duration, tau),
                _nyquist_check(i, "band", self.band[1], tau, "the band's top is poorly "
                               "resolved")]


@dataclass(frozen=True)
class FileSignal:
    """A measured drive read from a CSV file, interpolated onto the sample grid.

    Parameters
    ----------
    path : Path
        CSV file with a header row.
    column, time_column : str
        Columns of the drive (V) and of its time (s, strictly increasing).
    duration : float, optional
        Length, s (default: the file's time span, from its first time). Sample k
        is the drive at ``t_first + k tau``, linearly interpolated.
    index : int
        The segment's place in the schedule (errors name ``excitation.<index>``).
    """

    path: Path
    column: str
    time_column: str
    duration: float | None = None
    index: int = 0
    kind: str = field(default="file", init=False)

    def _read(self) -> tuple[np.ndarray, np.ndarray]:
        path = Path(self.path).expanduser()
        try:
            st = path.stat()
        except OSError:
            st = None
        # One parse per file version: samples, validate, signal and rate_bound all read it.
        stamp = (st.st_mtime_ns, st.st_size) if st else None
        return _read_drive(str(path), stamp, self.column, self.time_column, self.index)


    def _span(self, t: np.ndarray, tau: float) -> int:
        span = (t[-1] - t[0]) / tau
        if not math.isfinite(span) or span > 2**62:
            return 2**62  # a time span too long to count: longer than any run (MAX_SAMPLES)
        return int(math.floor(span + 1e-9)) + 1

    def samples(self, tau: float) -> int:
        """Number of samples at ``tau`` (reads the file when no duration is given)."""
        if self.duration is not None:
            return _whole_samples(self.duration, tau)
        t, _ = self._read()
        n = self._span(t, tau)
        if n > MAX_SAMPLES:
            raise DesignError(f"the time column spans {t[-1] - t[0]:.3g} s: more than the "
                              f"limit of {MAX_SAMPLES:,} samples at tau = {tau:g} s (give the "
                              "segment a duration to use its start)")
        return n

    def signal(self, tau: float) -> np.ndarray:
        """The samples, V."""
        t, d = self._read()
        n = self.samples(tau)
        return np.interp(t[0] + np.arange(n) * tau, t, d)

    def validate(self, tau: float, i: int) -> None:
        """Hard checks: the file, its columns, increasing time, long enough."""
        t, _ = self._read()
        n = self.samples(tau)
        if n < 1:
            raise DesignError(f"duration {self.duration} s is shorter than one sample ({tau} s)",
                              key=f"excitation.{i}.duration")
        if n > self._span(t, tau):
            raise DesignError(f"{_shown(Path(self.path))} spans {t[-1] - t[0]:g} s, shorter "
                              f"than the segment's {n} samples ({(n - 1) * tau:g} s from the "
                              "first time)",
                              key=f"excitation.{i}.duration")

    def rate_bound(self, tau: float | None = None) -> float:
        """Largest slope of the file's samples, V/s."""
        t, d = self._read()
        return float(np.max(np.abs(np.diff(d) / np.diff(t))))

    def checks(self, tau: float, i: int) -> list[dict]:
        """Duration soft check (when given), and aliasing of a finer-sampled file.

        A file sampled faster than the loop is only interpolated, not filtered: its
        content above the loop's Nyquist frequency folds down. The check measures the share
        of the file's power (numpy.fft.rfft of its samples, taken as uniform) above it.
        """
        out = [] if self.duration is None else [_duration_check(i, self.duration, tau)]
        t, d = self._read()
        step = float(np.median(np.diff(t)))
        if step < tau and len(d) >= 8:
            power = np.abs(np.fft.rfft(d - np.mean(d))) ** 2
            f = np.fft.rfftfreq(len(d), step)
            share = float(power[f > 0.5 / tau].sum() / power.sum()) if power.sum() else 0.0
            out.append({
                "name": f"excitation {i} file has no content above the Nyquist frequency",
                "passed": share <= 0.01, "value": share, "soft": True,
                "key": f"excitation.{i}.path",
                "message": f"{100 * share:.0f} % of the file's power lies above the Nyquist "
                           f"frequency {0.5 / tau:g} Hz of the loop (file sampled every "
                           f"{step:g} s): it folds down to lower frequencies; low-pass "
                           "filter the file first"})
        return out


@functools.lru_cache(maxsize=16)
def _read_drive(path_text: str, stamp, column: str, time_column: str,
                i: int) -> tuple[np.ndarray, np.ndarray]:
    """``(t, d)`` of a drive file, checked; cached per file version (``stamp``)."""
    return _parse_drive(Path(path_text), column, time_column, i)


def read_columns(path: Path, columns: list[tuple[str, str]], key: str,
                 named: bool = True, optional: tuple[str, ...] = ()) -> list[np.ndarray | None]:
    """Named numeric columns of a CSV file, each checked finite; errors name key and line.

    Parameters
    ----------
    path : Path
        The CSV file (read only if it is a regular file of at most MAX_FILE_BYTES).
    columns : list of (column, key)
        Each column's name and the key an error about it names.
    key : str
        The key an error about the file itself names.
    named : bool
        Errors start with the file's path (where the error's source is another file).
    optional : tuple of str
        Columns that may be missing: None in their place (present, they are checked).
    """
    import pandas as pd

    path = _shown(path)
    shown = f"{path}: " if named else ""
    where = f"{path} " if named else ""
    try:
        data = read_drive_bytes(path)
        if data is None:
            raise DesignError("no such file" if not os.path.lexists(path) else
                              "is not a regular file (or a symbolic-link loop)", key=key)
        if len(data) > MAX_FILE_BYTES:
            raise DesignError(f"is larger than {MAX_FILE_BYTES // 2**20} MiB", key=key)
        # Parsed from the bytes read: a .csv.gz is not inflated, /proc files not read on.
        table = pd.read_csv(io.BytesIO(data), dtype=str, keep_default_na=False,
                            compression=None)
    except DesignError as exc:
        raise DesignError(f"{shown}{exc.reason}", key=key) from None
    except (OSError, UnicodeDecodeError, pd.errors.ParserError,
            pd.errors.EmptyDataError) as exc:
        raise DesignError(f"{shown}not a readable CSV file "
                          f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})",
                          key=key) from None
    # pandas renames a repeated header ("y", "y.1"): which one was meant is not known.
    header = [h.strip() for h in data.split(b"\n", 1)[0].decode("utf-8", "replace")
              .rstrip("\r").split(",")]
    twice = next((h for h in header if header.count(h) > 1), None)
    if twice is not None:
        raise DesignError(f"{where}line 1: the column {twice!r} appears twice", key=key)
    out = []
    for name, what in columns:
        if name not in table.columns and name in optional:
            out.append(None)
            continue
        if name not in table.columns:
            raise DesignError(f"{where}has no column {name!r} (columns: "
                              f"{', '.join(map(repr, table.columns[:8]))})".lstrip(),
                              key=what)
        values = pd.to_numeric(table[name], errors="coerce").to_numpy(dtype=float)
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise DesignError(f"{where}line {bad[0] + 2}: {name} = "
                              f"{table[name].iloc[bad[0]]!r} is not a finite number", key=what)
        out.append(values)
    return out


def _parse_drive(path: Path, column: str, time_column: str, i: int):
    """Read and check a drive CSV: ``(t, d)``; DesignError naming the key and CSV line."""
    key = f"excitation.{i}.path"
    out = read_columns(path, [(time_column, f"excitation.{i}.time_column"),
                              (column, f"excitation.{i}.column")], key)
    path = _shown(path)
    t, d = out
    if len(t) < 2:
        raise DesignError(f"{path} needs at least two rows", key=key)
    steps = np.diff(t)
    if np.any(steps <= 0):
        row = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise DesignError(f"{path} line {row + 2}: time {t[row]:g} s does not increase "
                          f"(previous {t[row - 1]:g} s)", key=f"excitation.{i}.time_column")
    return t, d


def read_drive_bytes(path: Path) -> bytes | None:
    """A drive file's bytes, at most MAX_FILE_BYTES + 1 of them; None unless a regular file.

    Never opens a FIFO or a device, and never reads on past the limit (a /proc file has
    size 0 and no end).
    """
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            return None
        with open(path, "rb") as fh:
            return fh.read(MAX_FILE_BYTES + 1)
    except OSError:
        return None


def _shown(path: Path) -> Path:
    """``path`` relative to the working folder when it lies inside it (shorter messages)."""
    try:
        return path.relative_to(Path.cwd())
    except ValueError:
        return path


class Schedule:
    """A sequence of segments, played one after the other.

    Parameters
    ----------
    segments : sequence of Segment, Chirp, RandomNoise or FileSignal
        At least one segment, each at least one sample long.
    """

    def __init__(self, segments: list):
        if not segments:
            raise DesignError("the excitation schedule is empty", key="excitation")
        self.segments = list(segments)

    def signal(self, tau: float) -> np.ndarray:
        """All samples ``d(0..N-1)``, V."""
        lengths = []
        for i, seg in enumerate(self.segments):
            try:
                lengths.append(max(seg.samples(tau), 0))
            except DesignError as exc:
                raise exc.located(key=f"excitation.{i}") from None
        total = sum(lengths)
        if total > MAX_SAMPLES:
            shown = f"{total:,}" if total < 10**15 else f"{total:.3g}"
            raise DesignError(f"the schedule has {shown} samples at tau = {tau:g} s, more "
                              f"than the limit of {MAX_SAMPLES:,}", key="excitation")
        for i, seg in enumerate(self.segments):
            seg.validate(tau, i)
        return np.concatenate([seg.signal(tau) for seg in self.segments])

    def ends(self, tau: float) -> tuple[int, ...]:
        """Exclusive end sample of each segment."""
        return tuple(int(e) for e in np.cumsum([seg.samples(tau) for seg in self.segments]))

    def checks(self, tau: float) -> list[dict]:
        """Soft checks of the schedule at ``tau``.

        Each is a dict with ``name``, ``passed``, ``value``, ``soft`` (True),
        ``key`` and ``message`` (the warning when not passed):

        - a duration that is not a whole number of samples (it is rounded);
        - a sine, chirp end or random band above :data:`NEAR_NYQUIST` of the Nyquist
          rate (fewer than 2 / NEAR_NYQUIST samples a period: the sampled signal is
          poorly resolved and the ZOH model's phase lag is large).
        """
        return [c for i, seg in enumerate(self.segments) for c in seg.checks(tau, i)]

    def rate_bound(self, tau: float | None = None) -> float:
        """Bound on ``|d'(t)|`` over the schedule, V/s (ignores the jumps between segments)."""
        return max(seg.rate_bound(tau) for seg in self.segments)
