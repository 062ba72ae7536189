"""Scenario files: YAML parsed and validated once into typed objects.

The schema is a set of pydantic models with ``extra="forbid"``: a misspelt key
is an error, never a silent default. Nothing here simulates; see
:mod:`smartbeam_cli.experiment` for turning a :class:`Scenario` into blocks.
"""

from __future__ import annotations

import copy
import difflib
import math
import os
import re
import stat
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictStr,
    ValidationError,
    field_validator,
    model_validator,
)

from smartbeam_cli.errors import ScenarioError


def _plain_number(value):
    # YAML's true/false would otherwise pass as 1.0 / 0.0.
    if isinstance(value, bool):
        raise ValueError("a boolean is not a number")
    # Reported before the range check, whose message would hide the reason.
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"must be a finite number, got {value}")
    return value


#: Every number of a scenario lies in [-BIG, BIG] unless its own range is narrower: far
#: beyond any physical beam, and small enough that no design overflows a double.
BIG = 1e12
_NUMBER = BeforeValidator(_plain_number)
FiniteFloat = Annotated[float, _NUMBER, Field(allow_inf_nan=False, ge=-BIG, le=BIG)]
Positive = Annotated[float, _NUMBER, Field(gt=0, allow_inf_nan=False, le=BIG)]
NonNegative = Annotated[float, _NUMBER, Field(ge=0, allow_inf_nan=False, le=BIG)]
Vector = Annotated[list[FiniteFloat], Field(max_length=64)]
#: Seeds: integers in [0, 2**64) (numpy SeedSequence words), never booleans.
def _seed_range(value: int) -> int:
    if not 0 <= value < 2**64:
        raise ValueError(f"must be an integer from 0 to 2**64 - 1 = {2**64 - 1}, got {value}")
    return value


Seed = Annotated[int, _NUMBER, Field(strict=True), AfterValidator(_seed_range)]
Text = Annotated[StrictStr, Field(max_length=10_000)]
#: A result folder's name: one safe path component. It cannot be ``.`` or ``..``, hold a
#: separator or a control character, or start with ``.`` (smartbeam's hidden staging
#: folders) or ``-`` (read as an option by shell tools).
ResultName = Annotated[StrictStr, Field(min_length=1, max_length=100,
                                  pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$",
                                  description="results folder name: letters, digits, _ . -, "
                                              "not starting with . or -, at most 100 "
                                              "characters")]
Matrix = Annotated[list[Vector], Field(max_length=64)]


def _one_column_or_row(value):
    # A column written as a matrix ([[b1], [b2], ...], as MATLAB or numpy would give it) or
    # a one-row matrix ([[c1, c2, ...]]) is the same vector; any other matrix is refused
    # with the shapes that are meant, instead of "Input should be a valid number".
    if isinstance(value, list) and value and all(isinstance(v, list) for v in value):
        if all(len(v) == 1 for v in value):
            return [v[0] for v in value]
        if len(value) == 1:
            return value[0]
        raise ValueError(f"must be one column or row of n numbers ([b1, b2, ...], "
                         f"[[b1], [b2], ...] or [[b1, b2, ...]]), got a {len(value)} x "
                         f"{len(value[0])} matrix")
    return value


#: An input column or output row: a flat list, or the same as a one-column or one-row matrix.
Column = Annotated[Vector, BeforeValidator(_one_column_or_row)]
#: Most sensors and states a scenario may have: the compiled engine unrolls its loops
#: over them (it compiled up to ~250 sensors; 64 keeps the compile time short).
MAX_DIMENSION = 64


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, defer_build=True)


class BeamSpec(_Spec):
    """The host beam of a finite-element plant (default: the paper's Table 1)."""

    length: Positive = Field(0.45, description="m")
    width: Positive = Field(0.0135, description="m")
    thickness: Positive = Field(0.001, description="m")
    youngs_modulus: Positive = Field(71e9, description="Pa")
    density: Positive = Field(2700.0, description="kg/m^3")


class PatchSpec(_Spec):
    """A bonded piezo patch (defaults: the paper's Table 2, PZT)."""

    name: Annotated[StrictStr, Field(min_length=1, max_length=100,
                                     pattern=r"^[A-Za-z0-9_.-]+$")]
    role: Literal["control", "disturbance", "sensor"]
    position: NonNegative = Field(description="near edge from the clamp, m")
    side: Literal["top", "bottom"] = "top"
    length: Positive = Field(0.0765, description="m")
    width: Positive = Field(0.0135, description="m")
    thickness: Positive = Field(0.0005, description="m")
    youngs_modulus: Positive = Field(47.62e9, description="Pa")
    density: Positive = Field(7500.0, description="kg/m^3")
    d31: FiniteFloat = Field(-247e-12, description="piezoelectric strain constant, m/V")
    g31: FiniteFloat = Field(-9e-3, description="piezoelectric stress constant, V m/N")


#: The paper's four patches (Section 2): sensors at 10 and 105 mm on the bottom, the
#: control actuator at 10 mm and the disturbance actuator at 375 mm on the top.
PAPER_PATCHES = (
    PatchSpec(name="sensor_I", role="sensor", position=0.010, side="bottom"),
    PatchSpec(name="sensor_II", role="sensor", position=0.105, side="bottom"),
    PatchSpec(name="control", role="control", position=0.010, side="top"),
    PatchSpec(name="disturbance", role="disturbance", position=0.375, side="top"),
)


class UncertaintySpec(_Spec):
    """Relative standard deviations of the simulated beam's modal parameters."""

    frequency: NonNegative = Field(0.0, description="of each natural frequency")
    damping: NonNegative = Field(0.0, description="of each damping ratio")
    actuator_gain: NonNegative = Field(0.0, description="of each actuator's modal gains")
    sensor_gain: NonNegative = Field(0.0, description="of each sensor's modal gains")


class PlantSpec(_Spec):
    """Plant model: the paper's beam, your own matrices, or a finite-element beam.

    Omit ``A, B, E, C`` for the paper's printed beam; ``model: beam`` builds them from a
    beam with piezo patches (:mod:`smartbeam_cli.beam`).
    """

    tau: Annotated[float, _NUMBER, Field(gt=0, le=10.0, allow_inf_nan=False)] = Field(
        description="sampling interval, s, at most 10 (paper: 0.01)")
    model: Literal["matrices", "beam"] = Field(
        "matrices", description="matrices: A, B, E, C (or the paper's); beam: finite elements")
    A: Matrix | None = Field(None, description="continuous system matrix, n x n, 1/s")
    B: Column | None = Field(None, description="control-input column, n entries (a flat "
                                               "list or an n x 1 matrix)")
    E: Column | None = Field(None, description="disturbance-input column, n entries (a flat "
                                               "list or an n x 1 matrix)")
    C: Column | None = Field(None, description="controlled-output row, n entries (a flat "
                                               "list or a 1 x n matrix)")
    beam: BeamSpec = Field(BeamSpec(), description="model: beam: the host beam")
    patches: Annotated[list[PatchSpec], Field(max_length=64)] = Field(
        default_factory=lambda: list(PAPER_PATCHES),
        description="model: beam: the patches (default: the paper's four; [] for a bare "
                    "beam)")
    modes: Annotated[int, _NUMBER, Field(strict=True, ge=1, le=20)] = Field(
        2, description="model: beam: modes kept (2 states each)")
    damping: Annotated[list[Annotated[float, _NUMBER, Field(ge=0, lt=1,
                                                            allow_inf_nan=False)]],
                       Field(min_length=1, max_length=64)] | None = Field(
        None, description="model: beam: modal damping ratios, the last repeated (default: "
                          "the paper model's 0.0204, 0.0020)")
    elements: Annotated[int, _NUMBER, Field(strict=True, ge=1, le=500)] = Field(
        60, description="model: beam: mesh density, nodes at most length / elements apart")
    output: Annotated[StrictStr, Field(min_length=1)] | None = Field(
        None, description="model: beam: the sensor patch whose voltage is y (default: the "
                          "first)")
    uncertainty: UncertaintySpec | None = Field(
        None, description="model: beam: modal parameters drawn per realisation (simulated "
                          "plant only)")
    canonical: bool = Field(True, description="transform to observable canonical form")
    initial_state: Vector | None = Field(None, description="x(0) in the simulated coordinates")
    state_bound: Positive | None = Field(None, description="stop the run when any |x_i| or "
                                                           "|xhat_i| exceeds this")

    @model_validator(mode="after")
    def _all_or_none(self):
        given = [m is not None for m in (self.A, self.B, self.E, self.C)]
        if self.model == "beam":
            if any(given):
                raise ValueError("model: beam builds A, B, E, C from the beam and its patches; "
                                 "leave them out (or use model: matrices)")
            return self
        # A key of model: beam set to something other than its default (a resolved
        # scenario, model_dump()'s output, holds every default and must load again).
        fields = type(self).model_fields
        beam_keys = [k for k in ("beam", "patches", "modes", "damping", "elements", "output",
                                 "uncertainty")
                     if k in self.model_fields_set and getattr(self, k) != fields[k].get_default(
                         call_default_factory=True)]
        if beam_keys:
            raise ValueError(f"{', '.join(beam_keys)} belong to model: beam (this plant is "
                             "model: matrices)")
        if any(given) and not all(given):
            raise ValueError("give all of A, B, E, C or none of them (the paper's beam)")
        if self.A is not None:
            n = len(self.A)
            if n == 0 or any(len(row) != n for row in self.A):
                raise ValueError(f"A must be square: {n} rows of {n} entries, got rows of "
                                 f"{sorted({len(r) for r in self.A})} entries")
            for name in ("B", "E", "C"):
                if len(getattr(self, name)) != n:
                    raise ValueError(f"{name} must have {n} entries to match A, got "
                                     f"{len(getattr(self, name))}")
        return self


class DesignModelSpec(PlantSpec):
    """The model the observer and the controller are designed on.

    It takes the keys of ``plant:``; ``tau`` is the plant's.
    """

    tau: Annotated[float, _NUMBER, Field(gt=0, le=10.0, allow_inf_nan=False)] | None = Field(
        None, description="the plant's sampling interval (may be left out)")
    model: Literal["matrices", "beam"] | None = Field(
        None, description="matrices or beam (default: the plant's; its other keys are then "
                          "the plant's unless given here)")

    @model_validator(mode="after")
    def _all_or_none(self):
        own = [k for k in ("initial_state", "state_bound", "uncertainty")
               if getattr(self, k) is not None]
        if own:
            raise ValueError(f"{', '.join(own)} belong to the simulated plant (plant:), not "
                             "to the design model")
        # Checked on the merged spec (the plant's keys overridden by these), see
        # experiment.design_spec; only a model given here is checked on its own.
        return self if self.model is None else PlantSpec._all_or_none(self)


def _not_subnormal(value: float) -> float:
    # The fusion weights are 1 / R, which overflows for a subnormal R (5e-324).
    if value < 1e-300:
        raise ValueError(f"must be at least 1e-300 V^2, got {value:g}")
    return value


class ADCSpec(_Spec):
    """A sensor's analogue-to-digital converter (mid-tread quantisation, clipping)."""

    bits: Annotated[int, _NUMBER, Field(strict=True, ge=1, le=32)] = Field(
        description="resolution, bits (step 2 range / 2^bits)")
    range: Positive = Field(description="full scale: readings are clipped to [-range, range] V")


class _FaultSpec(_Spec):
    start: NonNegative = Field(description="s from the start of the run")
    duration: Positive = Field(description="s")


class BiasFaultSpec(_FaultSpec):
    """A constant offset added to the reading."""

    kind: Literal["bias"]
    value: FiniteFloat = Field(description="V")


class DriftFaultSpec(_FaultSpec):
    """An offset growing at ``rate`` from the fault's start."""

    kind: Literal["drift"]
    rate: FiniteFloat = Field(description="V/s")


class StuckFaultSpec(_FaultSpec):
    """The reading holds the last one before the fault."""

    kind: Literal["stuck"]


class DropoutFaultSpec(_FaultSpec):
    """No reading: the observer uses the other sensors, or predicts only."""

    kind: Literal["dropout"]


class NoiseBurstFaultSpec(_FaultSpec):
    """The noise variance multiplied by ``factor``."""

    kind: Literal["noise_burst"]
    factor: NonNegative = Field(description="multiplies the noise variance")


AnyFaultSpec = Annotated[BiasFaultSpec | DriftFaultSpec | StuckFaultSpec | DropoutFaultSpec
                         | NoiseBurstFaultSpec, Field(discriminator="kind")]


class SensorSpec(_Spec):
    """One sensor."""

    name: Annotated[StrictStr, Field(min_length=1, max_length=100,
                                     pattern=r"^[A-Za-z0-9_.-]+$")]
    variance: Annotated[Positive, AfterValidator(_not_subnormal)] = Field(
        description="measurement-noise variance R, V^2, at least 1e-300")
    row: Vector | None = Field(None, description="output row in the model's coordinates "
                                                 "(default: the plant's C)")
    adc: ADCSpec | None = Field(None, description="analogue-to-digital converter (default: "
                                                  "none, readings are exact)")
    faults: Annotated[list[AnyFaultSpec], Field(max_length=1000)] = Field(
        [], description="faults of this sensor: bias, drift, stuck, dropout, noise_burst")


class GatingSpec(_Spec):
    """Fault-tolerant fusion: a chi-square test of each sensor's innovation."""

    threshold: Positive = Field(description="a sensor whose (z_i - c_i xhat-)^2 / S_i exceeds "
                                            "this is left out of the sample's fusion (chi-square, "
                                            "1 degree of freedom: 9 = 3 sigma)")


class FusionSpec(_Spec):
    """What the observer reads: the fused measurement or one sensor."""

    enabled: bool = Field(description="minimum-variance fusion of all sensors")
    sensor: StrictStr | None = Field(None, description="sensor read when fusion is off")
    gating: GatingSpec | None = Field(None, description="leave out sensors whose innovation "
                                                        "fails a chi-square test")


class LimitsSpec(_Spec):
    """The actuator's limits: what the amplifier can deliver."""

    u_max: Positive | None = Field(None, description="saturation, V")
    slew_rate: Positive | None = Field(None, description="largest |du/dt|, V/s")


class LoopSpec(_Spec):
    """Timing of the digital loop, and a test signal on the control actuator."""

    delay: Annotated[int, _NUMBER, Field(strict=True, ge=0, le=1000)] = Field(
        0, description="whole samples between measurement and actuation")
    control_drive: Annotated[list[AnySegmentSpec], Field(min_length=1, max_length=10_000)
                             ] | None = Field(
        None, description="a test signal added to the control actuator's drive u, V, as "
                          "excitation segments of the excitation's total duration (for "
                          "identification records; the reference engine only)")


class HOSMSpec(_Spec):
    """Higher-order sliding-mode observer (Eqs. 5-12)."""

    kind: Literal["hosm"]
    A22s: FiniteFloat = Field(description="stable design parameter, |A22s| < 1")
    lam: Positive = Field(description="super-twisting gain lambda")
    W: Positive = Field(description="super-twisting gain W")
    rho: Annotated[float, _NUMBER, Field(gt=0, le=0.5)] = Field(
        description="exponent, 0 < rho <= 0.5")
    disturbance_rate_bound: Positive | None = Field(
        None, description="bound on |dd/dt|, V/s, for the Eq. 11 check (default: the "
                          "excitation's largest, 2 pi f A)")
    initial_estimate: Vector | None = None


class LuenbergerSpec(_Spec):
    """Conventional observer by pole placement."""

    kind: Literal["luenberger"]
    poles: Annotated[list[FiniteFloat | Annotated[StrictStr, Field(max_length=100)]],
                     Field(max_length=MAX_DIMENSION)] = Field(
        description="desired eigenvalues, e.g. 0.3 or '0.5+0.2j'")
    initial_estimate: Vector | None = None

    @field_validator("poles")
    @classmethod
    def _complex_strings(cls, v):
        for p in v:
            if isinstance(p, str):
                try:
                    z = complex(p.replace(" ", ""))
                except ValueError:
                    raise ValueError(f"{p!r} is not a number") from None
                if not (math.isfinite(z.real) and math.isfinite(z.imag)):
                    raise ValueError(f"{p!r} is not finite")
        return v


class KalmanSpec(_Spec):
    """Steady-state discrete Kalman filter (DARE), optionally with a disturbance model."""

    kind: Literal["kalman"]
    form: Literal["current", "prediction"] = Field(
        "current", description="current: y(k) corrects the estimate before u(k) (as the HOSM "
                               "observer); prediction: u(k) uses the estimate from y(k-1)")
    measurement: Literal["fused", "vector"] = Field(
        "fused", description="fused: the one measurement fusion selects; vector: every sensor, "
                             "R = diag(variances)")
    process_variance: NonNegative | Literal["auto"] = Field(
        "auto", description="variance of a white drive through E_tau, V^2 (auto: the "
                            "excitation's mean power, mean d^2)")
    state_variance: NonNegative = Field(0.0, description="added to Q's diagonal")
    Q: Matrix | None = Field(None, description="full process-noise covariance, n x n, in the "
                                               "loop's coordinates (replaces the two above)")
    disturbance: Literal["none", "random_walk", "sinusoid"] = Field(
        "none", description="disturbance model the state is augmented with (estimates d)")
    disturbance_variance: NonNegative | None = Field(
        None, description="variance of the disturbance model's noise, V^2 per sample "
                          "(required with a model)")
    frequency: Positive | None = Field(None, description="the sinusoid model's frequency, Hz")
    initial_estimate: Vector | None = None

    @model_validator(mode="after")
    def _model_needs(self):
        given = self.model_fields_set
        if self.Q is not None and given & {"process_variance", "state_variance"}:
            raise ValueError("Q replaces process_variance and state_variance: give one or the "
                             "other")
        if self.disturbance == "none" and self.disturbance_variance is not None:
            raise ValueError("disturbance_variance is the disturbance model's; set "
                             "disturbance: random_walk or sinusoid")
        if self.disturbance != "none" and self.disturbance_variance is None:
            raise ValueError(f"disturbance: {self.disturbance} needs disturbance_variance (V^2)")
        if self.disturbance == "sinusoid" and self.frequency is None:
            raise ValueError("disturbance: sinusoid needs frequency (Hz)")
        if self.disturbance != "sinusoid" and self.frequency is not None:
            raise ValueError("frequency is the sinusoid model's; set disturbance: sinusoid")
        return self


class DSMCSpec(_Spec):
    """Discrete sliding-mode controller with Gao's reaching law (Eqs. 15-20)."""

    kind: Literal["dsmc"]
    c: Vector = Field(description="switching vector, n entries (canonical coordinates)")
    q_tau: Positive = Field(description="q * tau, with 1 - q*tau > 0")
    eps_tau: NonNegative = Field(description="epsilon * tau (0: no switching, a linear "
                                             "state feedback)")
    feedforward: Literal["none", "estimated", "measured"] = "none"
    limits: LimitsSpec | None = Field(None, description="actuator saturation and rate limit")


class LQRSpec(_Spec):
    """Discrete LQR by the DARE: Q = q_output C^T C + q_state I, R = r."""

    kind: Literal["lqr"]
    q_output: NonNegative = Field(1.0, description="weight of (C x)^2, 1/V^2")
    q_state: NonNegative = Field(0.0, description="weight of |x|^2 (loop coordinates)")
    r: Positive = Field(description="weight of u^2, 1/V^2")
    feedforward: Literal["none", "estimated", "measured"] = "none"
    limits: LimitsSpec | None = Field(None, description="actuator saturation and rate limit")


class StateFeedbackSpec(_Spec):
    """A user's own gain: u = -K x_hat."""

    kind: Literal["state_feedback"]
    gain: Vector = Field(description="K, n entries, in the loop's coordinates (canonical "
                                     "when plant.canonical)")
    limits: LimitsSpec | None = Field(None, description="actuator saturation and rate limit")


class OpenLoopSpec(_Spec):
    """No controller (u = 0)."""

    kind: Literal["none"]


class SegmentSpec(_Spec):
    """A sine, constant, step or zero segment (the kinds with duration, amplitude, frequency)."""

    kind: Literal["sine", "constant", "step", "zero"]
    duration: Positive = Field(description="s, rounded to whole samples")
    amplitude: FiniteFloat = Field(0.0, description="V (ignored for zero)")
    frequency: NonNegative = Field(0.0, description="Hz (sine only)")


class ImpulseSpec(_Spec):
    """``amplitude`` for one sample."""

    kind: Literal["impulse"]
    amplitude: FiniteFloat = Field(description="V")


class ChirpSpec(_Spec):
    """A swept sine (scipy.signal.chirp's parameters)."""

    kind: Literal["chirp"]
    f0: NonNegative = Field(description="frequency at the segment's start, Hz")
    f1: NonNegative = Field(description="frequency at its end, Hz")
    amplitude: FiniteFloat = Field(description="V")
    duration: Positive = Field(description="s, rounded to whole samples")
    method: Literal["linear", "logarithmic"] = "linear"

    @model_validator(mode="after")
    def _log_needs_positive(self):
        if self.method == "logarithmic" and (self.f0 <= 0 or self.f1 <= 0):
            raise ValueError("a logarithmic chirp needs f0 > 0 and f1 > 0")
        return self


class RandomSpec(_Spec):
    """Band-limited Gaussian noise with its own seed."""

    kind: Literal["random"]
    rms: NonNegative = Field(description="RMS of the segment, V")
    band: Annotated[list[NonNegative], Field(min_length=2, max_length=2)] = Field(
        description="[f_lo, f_hi], Hz")
    duration: Positive = Field(description="s, rounded to whole samples")
    seed: Seed | None = Field(
        None, description="seed of this segment's noise (default: derived from the scenario's "
                          "seed and the segment's index, independent of the sensor noise)")


class FileSpec(_Spec):
    """A measured drive from a CSV file."""

    kind: Literal["file"]
    path: Annotated[StrictStr, Field(min_length=1, max_length=4096)] = Field(
        description="CSV file, relative to the scenario file")
    column: Annotated[StrictStr, Field(min_length=1, max_length=1000)] = Field(
        description="column of the drive, V")
    time_column: Annotated[StrictStr, Field(min_length=1, max_length=1000)] = Field(
        description="column of its time, s")
    duration: Positive | None = Field(None, description="s (default: the file's time span)")


AnySegmentSpec = Annotated[SegmentSpec | ImpulseSpec | ChirpSpec | RandomSpec | FileSpec,
                           Field(discriminator="kind")]
#: Discriminator tags pydantic puts into error locations (dropped when naming a key).
_TAGS = {"hosm", "luenberger", "kalman", "dsmc", "lqr", "state_feedback", "none", "sine",
         "constant", "step", "zero", "impulse", "bias", "drift", "stuck", "dropout",
         "noise_burst",
         "chirp", "random", "file"}


class Scenario(_Spec):
    """A whole experiment."""

    name: ResultName
    description: Text = ""
    seed: Seed = Field(description="seed of the noise generator, 0 <= seed < 2**64")
    plant: PlantSpec
    sensors: Annotated[list[SensorSpec], Field(min_length=1, max_length=MAX_DIMENSION)]
    fusion: FusionSpec
    observer: Annotated[HOSMSpec | LuenbergerSpec | KalmanSpec, Field(discriminator="kind")]
    controller: Annotated[DSMCSpec | LQRSpec | StateFeedbackSpec | OpenLoopSpec,
                          Field(discriminator="kind")]
    excitation: Annotated[list[AnySegmentSpec], Field(min_length=1, max_length=10_000)]
    loop: LoopSpec = Field(LoopSpec(), description="timing of the digital loop")
    design_model: DesignModelSpec | None = Field(
        None, description="the model the observer and controller are designed on (default: "
                          "the plant itself)")

    @field_validator("design_model")
    @classmethod
    def _same_tau(cls, v, info):
        plant = info.data.get("plant")
        if v is not None and plant is not None and v.tau is not None and v.tau != plant.tau:
            raise ValueError(f"tau {v.tau:g} differs from the plant's {plant.tau:g}: the loop "
                             "has one sampling interval (leave design_model.tau out)")
        return v

    @field_validator("controller", mode="before")
    @classmethod
    def _none_shorthand(cls, v):
        # `controller: none` reads as the open loop; YAML gives the string "none".
        return {"kind": "none"} if v == "none" else v

    @field_validator("fusion")
    @classmethod
    def _sensor_known(cls, v, info):
        names = [s.name for s in info.data.get("sensors") or []]
        if not v.enabled:
            if v.sensor is None:
                raise ValueError("fusion is off: name the sensor the observer reads "
                                 "(fusion.sensor)")
            if names and v.sensor not in names:
                raise ValueError(f"no sensor named {v.sensor!r}; sensors are {names}")
        return v


# --------------------------------------------------------------------------- loading


def load_scenario(path: str | Path, overrides: list[str] | None = None,
                  label: str = "--set") -> Scenario:
    """Read, override and validate a scenario file.

    Parameters
    ----------
    path : str or Path
        YAML file.
    overrides : list of str, optional
        ``KEY.PATH=VALUE`` items; ``VALUE`` is read as YAML
        (``sensors.0.variance=0.02``, ``observer.poles=[0.1,0.2,0.3,0.4]``).
    label : str, optional
        What an error in an overridden key says it came from (the API: its argument).

    Raises
    ------
    ScenarioError
        One line naming the file, the key and the reason.
    """
    raw, text = read_scenario_file(path)
    return scenario_from_dict(raw, source=str(path), overrides=overrides, text=text,
                              label=label)


#: Largest scenario file read, bytes (a scenario is a few kB; drive signals go in CSV files).
MAX_SCENARIO_BYTES = 1 * 2**20
#: Deepest nesting of lists and mappings accepted in a scenario or a provenance block.
MAX_DEPTH = 32
#: Most values (numbers, strings, lists, mappings) in one parsed document.
MAX_NODES = 1_000_000


def read_limited(path: str | Path, limit: int) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes.

    Only regular files are read: a FIFO would block, a device (``/dev/zero``) never
    ends.

    Raises
    ------
    ScenarioError
        Naming the file: missing, a folder, not a regular file, unreadable, too large.
    """
    source = str(path)
    try:
        st = os.stat(path)
        if stat.S_ISDIR(st.st_mode):
            raise ScenarioError("is a directory, not a scenario file", source=source)
        if not stat.S_ISREG(st.st_mode):
            raise ScenarioError("is not a regular file (a FIFO, device or socket is never "
                                "read)", source=source)
        if st.st_size > limit:
            raise ScenarioError(f"is {st.st_size:,} bytes, more than the limit of {limit:,}",
                                source=source)
        with open(path, "rb") as fh:
            data = fh.read(limit + 1)
    except FileNotFoundError:
        raise ScenarioError("no such file", source=source) from None
    except OSError as exc:
        raise ScenarioError(exc.strerror or str(exc), source=source) from None
    if len(data) > limit:
        raise ScenarioError(f"grew beyond the limit of {limit:,} bytes while read",
                            source=source)
    return data


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (the last would win)."""


_MERGE_TAG = "tag:yaml.org,2002:merge"


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode):
    seen: dict = {}
    for key_node, _ in node.value:
        if key_node.tag == _MERGE_TAG:
            continue  # a merge key (<<: *base), YAML 1.1: flatten_mapping below merges it
        key = loader.construct_object(key_node, deep=True)
        try:
            first = seen.get(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, "a list or a mapping cannot be a key (keys are names)",
                key_node.start_mark) from None
        if first is not None:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first given at line {first + 1})",
                key_node.start_mark)
        try:
            seen[key] = key_node.start_mark.line
        except TypeError:
            pass
    loader.flatten_mapping(node)
    return dict(loader.construct_pairs(node, deep=True))


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _refuse_set(loader: _StrictLoader, node: yaml.Node):
    # A set has no order, and PyYAML would hand it on as one: an initial state or a list of
    # poles would be silently reordered.
    raise yaml.constructor.ConstructorError(
        None, None, "a YAML set (!!set) has no order and is no scenario value; write a list",
        node.start_mark)


_StrictLoader.add_constructor("tag:yaml.org,2002:set", _refuse_set)


def parse_yaml(text: str, source: str):
    """``text`` parsed as YAML with duplicate keys, control bytes and deep nesting refused.

    Raises
    ------
    ScenarioError
        Naming ``source``, the line and column, and the reason.
    """
    try:
        value = yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except RecursionError:
        raise ScenarioError(f"nested deeper than the limit of {MAX_DEPTH} levels",
                            source=source) from None
    except yaml.reader.ReaderError as exc:
        line = text.count("\n", 0, exc.position) + 1
        column = exc.position - (text.rfind("\n", 0, exc.position) + 1) + 1
        char = exc.character if isinstance(exc.character, int) else ord(exc.character)
        raise ScenarioError(f"line {line}, column {column}: control character U+{char:04X} "
                            "is not allowed in YAML", source=source) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or "malformed YAML"
        raise ScenarioError(f"{where}malformed YAML: {problem}", source=source) from None
    check_depth(value, source)
    return value


def check_depth(value, source: str, limit: int = MAX_DEPTH) -> None:
    """Refuse lists and mappings nested deeper than ``limit`` (checked without recursion).

    Also refuses more than :data:`MAX_NODES` values in all: YAML aliases can make a
    small file expand to an exponentially large tree.
    """
    stack = [(value, 1)]
    seen = 0
    while stack:
        node, depth = stack.pop()
        seen += 1
        if seen > MAX_NODES:
            raise ScenarioError(f"holds more than {MAX_NODES:,} values (YAML aliases expanded)",
                                source=source)
        if isinstance(node, dict | list):
            if depth > limit:
                raise ScenarioError(f"nested deeper than the limit of {limit} levels",
                                    source=source)
            stack.extend((v, depth + 1) for v in (node.values() if isinstance(node, dict)
                                                    else node))


def read_scenario_file(path: str | Path) -> tuple[dict, str]:
    """Read a scenario file's YAML mapping (not yet validated) and its text.

    Raises
    ------
    ScenarioError
        Missing, unreadable or not a regular file, larger than
        :data:`MAX_SCENARIO_BYTES`, not UTF-8, malformed YAML (with line and column),
        a duplicate key, a control character, nested deeper than :data:`MAX_DEPTH`,
        not a mapping.
    """
    source = str(path)
    data = read_limited(path, MAX_SCENARIO_BYTES)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"not UTF-8 text (byte {exc.start})", source=source) from None
    raw = parse_yaml(text, source)
    if not isinstance(raw, dict):
        raise ScenarioError("top level must be a mapping of keys", source=source)
    return raw, text


def scenario_from_dict(raw: dict, source: str = "<scenario>",
                       overrides: list[str] | None = None, text: str | None = None,
                       origins: dict[str, str] | None = None,
                       label: str = "--set") -> Scenario:
    """Validate an already-parsed scenario mapping, after applying ``overrides``.

    ``text``, the YAML the mapping was read from, lets errors give line and column;
    an error in an overridden key says where the override came from: ``origins``
    maps a key to its option (default ``label``).
    """
    raw = copy.deepcopy(raw)
    overridden = {}
    for item in overrides or []:
        apply_override(raw, item, source)
        key = item.partition("=")[0].strip().removesuffix("+").strip()
        overridden[key] = (origins or {}).get(key, label)
    try:
        scenario = Scenario.model_validate(raw)
    except ValidationError as exc:
        root = _compose(text)
        entries = _summarise(exc, root, overridden)
        raise ScenarioError("; ".join(entries), source=source, details=entries) from None
    return _with_absolute_paths(scenario, source)


def _with_absolute_paths(scenario: Scenario, source: str) -> Scenario:
    """Drive files' paths made absolute, relative to the scenario file's folder.

    A scenario read from a file (``source``) names its CSV files relative to that
    file; the resolved scenario (and so a run's provenance) carries absolute paths.
    """
    if not any(isinstance(seg, FileSpec) for seg in scenario.excitation):
        return scenario
    src = Path(source)
    base = src.parent if src.is_file() else Path.cwd()
    # abspath, not resolve: a symlink stays the name the user gave (and a loop is reported
    # when the file is read, not raised here).
    segments = [seg.model_copy(update={"path": os.path.abspath(
                    base / os.path.expanduser(seg.path))})
                if isinstance(seg, FileSpec) else seg for seg in scenario.excitation]
    return scenario.model_copy(update={"excitation": segments})


def apply_override(raw: dict, item: str, source: str = "<scenario>") -> None:
    """Set one ``KEY.PATH=VALUE`` in the raw mapping ``raw``, in place.

    ``KEY.PATH+=VALUE`` appends ``VALUE`` to the list at ``KEY.PATH`` (a missing key
    becomes a list of it): ``excitation+={kind: zero, duration: 1}``.
    """
    key, sep, text = item.partition("=")
    key = key.strip()
    append = key.endswith("+")
    key = key.removesuffix("+").strip()
    if not sep or not key:
        raise ScenarioError(f"override {item!r} must look like KEY.PATH=VALUE or "
                            "KEY.PATH+=VALUE", source="--set")
    try:
        value = parse_yaml(text, "--set")
    except ScenarioError as exc:
        raise ScenarioError(f"value {text[:60]!r}{'...' if len(text) > 60 else ''} is not "
                            f"valid YAML: {exc.reason}", source="--set", key=key) from None
    parts = key.split(".")
    node: Any = raw
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        where = ".".join(parts[: depth + 1])
        if isinstance(node, list):
            if not re.fullmatch(r"-?[0-9]+", part):  # ASCII digits: str.isdigit takes "²"
                raise ScenarioError("expected a list index here", source="--set", key=where)
            i = int(part)
            if not -len(node) <= i < len(node):
                raise ScenarioError(f"index {i} out of range (list has {len(node)} items)",
                                    source="--set", key=where)
            if last and append:
                _append(node, i, value, where)
            elif last:
                node[i] = value
            else:
                node = node[i]
        elif isinstance(node, dict):
            if last and append:
                if node.get(part) is None:
                    node[part] = []
                _append(node, part, value, where)
            elif last:
                node[part] = value
            else:
                if (part not in node or node[part] is None) and re.fullmatch(
                        r"-?[0-9]+", parts[depth + 1]):
                    # An index into a list the file does not give (its default applies):
                    # there is no list to index, and a mapping {"0": ...} would be refused
                    # as "Input should be a valid list".
                    raise ScenarioError(f"is not given in the scenario (its default applies), "
                                        f"so {'.'.join(parts[: depth + 2])} has no list to "
                                        f"index: set the whole list, --set '{where}=[...]'",
                                        source="--set", key=where)
                if part not in node or node[part] is None:
                    node[part] = {}
                node = node[part]
        else:
            raise ScenarioError(f"{'.'.join(parts[:depth])} is a value, not a mapping or list",
                                source="--set", key=where)


def _append(node, at, value, where: str) -> None:
    """``node[at].append(value)``, or one line saying why ``node[at]`` is no list."""
    if not isinstance(node[at], list):
        raise ScenarioError("+= appends to a list; this is a "
                            f"{'mapping' if isinstance(node[at], dict) else 'value'}",
                            source="--set", key=where)
    node[at].append(value)


def _summarise(exc: ValidationError, root=None, overridden=None) -> list[str]:
    """Every validation error of ``exc``, each ``key (line L, column C): reason``."""
    items: dict[str, list[str]] = {}
    for err in exc.errors():
        loc = _clean_loc(err["loc"])
        key = ".".join(str(p) for p in loc) or "<top level>"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
            tag = next((p for p in err["loc"] if p in _TAGS and p not in loc), None)
            if loc and str(loc[-1]) in _FIELD_NAMES:
                # A real key, but of another block or kind (an impulse has no duration).
                msg += (f" for kind {tag!r}" if tag else " here") + (
                    f" ({loc[-1]!r} belongs to other kinds)" if tag else "")
            elif loc:
                close = difflib.get_close_matches(str(loc[-1]), _FIELD_NAMES, n=1, cutoff=0.6)
                if close:
                    msg += f" (did you mean {close[0]!r}?)"
        elif err["type"] == "missing":
            msg = "required key is missing"
        elif msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        elif err["type"] == "string_pattern_mismatch" and loc and loc[-1] == "name":
            msg = ("must be one safe file name: letters, digits, _ . -, not starting with . "
                   "or -")
        origin = next((v for o, v in (overridden or {}).items()
                       if key == o or key.startswith(o + ".")), None)
        if origin:
            where = f" (from {origin})"
        else:
            mark = _mark(root, loc)
            where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
        # The members of a union (a number or 'auto') fail one by one: one entry, "or".
        items.setdefault(f"{key}{where}", [])
        if msg not in items[f"{key}{where}"]:
            items[f"{key}{where}"].append(msg)
    return [f"{where}: {' or '.join(msgs)}" for where, msgs in items.items()]


#: Blocks whose ``kind`` selects one of several specs: pydantic puts the kind into the
#: error location after them (``observer.kalman.Q``).
_UNIONS = {"observer", "controller", "excitation", "faults"}


def _clean_loc(loc) -> list:
    """An error location as the user's keys: without pydantic's union and validator parts.

    A discriminator tag is dropped only where pydantic inserts one (after ``observer``,
    ``controller`` or a list item of a union), so that a top-level key named like a kind
    (``kalman:``) is still reported as itself; so are the member names of a union of
    types (``float``, ``literal['auto']``).
    """
    out = []
    for i, p in enumerate(loc):
        text = str(p)
        if text.startswith("function-") or "[" in text or text in ("float", "int", "str",
                                                                     "bool", "list", "dict"):
            continue
        if p in _TAGS and i > 0 and (loc[i - 1] in _UNIONS or isinstance(loc[i - 1], int)):
            continue
        out.append(p)
    return out


def _compose(text: str | None):
    """The YAML node tree of ``text`` (with positions), or None."""
    if text is None:
        return None
    try:
        return yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return None


def _mark(node, loc):
    """Start mark of the deepest node of ``loc`` present in the YAML tree."""
    mark = None
    for part in loc:
        if isinstance(node, yaml.MappingNode):
            match = [(k, v) for k, v in node.value if k.value == str(part)]
            if not match:
                break
            key_node, node = match[0]
            mark = key_node.start_mark
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int) \
                and -len(node.value) <= part < len(node.value):
            node = node.value[part]
            mark = node.start_mark
        else:
            break
    return mark


def _field_names() -> list[str]:
    # Every spec's fields, the grandchildren's too (a drift fault's rate is a field of
    # DriftFaultSpec, a subclass of _FaultSpec): else "rate" was "did you mean 'range'?".
    names, stack = set(), list(_Spec.__subclasses__())
    while stack:
        model = stack.pop()
        names.update(model.model_fields)
        stack.extend(model.__subclasses__())
    return sorted(names)


_FIELD_NAMES = _field_names()


def scenario_schema() -> dict:
    """JSON Schema of scenario files, for editors' YAML language servers."""
    schema = Scenario.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "smartbeam scenario"
    return schema


def dump_scenario(scenario: Scenario) -> str:
    """YAML text that loads back to an equal :class:`Scenario`."""
    return yaml.safe_dump(scenario.model_dump(mode="json", exclude_none=True), sort_keys=False)
