"""From a validated Scenario to blocks, a simulation, metrics and a design report.

This is the only module that knows both the scenario schema and the blocks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import platform
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy

from smartbeam_cli import __version__
from smartbeam_cli._json import complex_list, finite_or_none
from smartbeam_cli.actuator import Actuation
from smartbeam_cli.controllers import LQR, OpenLoop, ReachingLawDSMC, StateFeedback
from smartbeam_cli.engine import Loop, LoopCase, SimulationResult, simulate
from smartbeam_cli.errors import DesignError, SimulationError, SmartbeamError
from smartbeam_cli.excitation import Chirp, FileSignal, RandomNoise, Schedule, Segment
from smartbeam_cli.faults import Fault
from smartbeam_cli.fusion import Gating, MinimumVarianceFusion, SingleSensor, VectorMeasurement
from smartbeam_cli.metrics import compute_metrics, definition
from smartbeam_cli.observers import HOSMObserver, KalmanObserver, LuenbergerObserver
from smartbeam_cli.plant import ContinuousPlant, paper_beam
from smartbeam_cli.scenario import DesignModelSpec, Scenario
from smartbeam_cli.sensors import Sensor, SensorArray


@dataclass(frozen=True)
class Experiment:
    """A scenario turned into blocks and signals, ready to run."""

    scenario: Scenario
    loop: Loop
    disturbance: np.ndarray
    schedule: Schedule
    x0: np.ndarray
    x_hat0: np.ndarray
    #: The modal multipliers of this realisation of an uncertain plant (realisation()).
    draw: dict | None = None
    #: ``loop.control_drive``'s test signal, V, added to the applied u (None: none).
    control_drive: np.ndarray | None = None


def build(scenario: Scenario, source: str | None = None) -> Experiment:
    """Build every block of ``scenario``; design failures name ``source`` and the key.

    Raises
    ------
    DesignError
        A block refuses its parameters (failed existence condition, unstable
        design, inconsistent shapes).
    """
    try:
        return _build(scenario)
    except SmartbeamError as exc:
        raise exc.located(source=source) from None


#: Largest model the compiled loop takes: states, and sensors x states.
MAX_STATES = 40
MAX_SENSOR_STATES = 320


@contextlib.contextmanager
def _designing(key: str):
    """Numerical failures while designing the block at ``key`` as a DesignError naming it.

    Floating-point overflow, division by zero and invalid operations raise here (they
    would otherwise pass as inf or NaN into the loop, or as a numpy warning).
    """
    try:
        with np.errstate(over="raise", divide="raise", invalid="raise"):
            yield
    except SmartbeamError:
        raise
    except (FloatingPointError, OverflowError, ZeroDivisionError, np.linalg.LinAlgError,
            ValueError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DesignError(f"the design fails numerically ({reason}); check the values of "
                          f"{key}", key=key) from None


#: Second word of the uncertain plant's seed: each realisation's draw is a stream of its
#: own, apart from the sensor noise (seeded by the run's seed alone) and the drives.
UNCERTAINTY_STREAM = 0x756E6365  # "unce"


def uncertainty_draw(p, seed: int) -> dict:
    """The modal multipliers of realisation ``seed`` of an uncertain beam spec ``p``.

    Each multiplier is lognormal with mean 1 and the relative standard deviation the
    spec gives (so it stays positive). They are drawn in a fixed order, every one of
    them even where its deviation is 0, so that changing one deviation moves no other
    draw: frequency (one per mode), damping (one per mode), each actuator's gains, then
    each sensor's (one per mode, in patch order).
    """
    u = p.uncertainty
    rng = np.random.default_rng([seed, UNCERTAINTY_STREAM])

    def factors(sigma: float) -> np.ndarray:
        z = rng.standard_normal(p.modes)
        s2 = np.log1p(sigma**2)
        return np.exp(np.sqrt(s2) * z - s2 / 2)

    draw = {"frequency": factors(u.frequency), "damping": factors(u.damping)}
    draw["actuator_gain"] = {q.name: factors(u.actuator_gain) for q in p.patches
                             if q.role != "sensor"}
    draw["sensor_gain"] = {q.name: factors(u.sensor_gain) for q in p.patches
                           if q.role == "sensor"}
    return draw


def realisation(experiment: Experiment, seed: int) -> Experiment:
    """The experiment with realisation ``seed`` of its uncertain plant (else itself).

    Only the simulated plant and the sensors' rows change; the observer and the
    controller stay designed on the nominal model.
    """
    p = experiment.scenario.plant
    if p.model != "beam" or p.uncertainty is None:
        return experiment
    draw = uncertainty_draw(p, seed)
    with _designing("plant.uncertainty"):
        continuous, rows = continuous_model(p, scale=draw)
        # y is the beam's true output: what its output patch reads with its nominal gain
        # (the sensors, sensor_I among them, read with their drawn gains).
        true_output = continuous_model(p, scale={**draw, "sensor_gain": {}})[0].C
        continuous = ContinuousPlant(continuous.A, continuous.B, continuous.E, true_output)
        plant = continuous.discretize(p.tau, cache=False)  # modal coordinates, T = I
    loop = experiment.loop
    sensors = SensorArray([dataclasses.replace(s, row=rows[s.name])
                           for s in loop.sensors.sensors])
    return dataclasses.replace(experiment, loop=dataclasses.replace(
        loop, plant=plant, sensors=sensors), draw=draw)


def uncertain(experiment: Experiment) -> bool:
    """Whether each seed of ``experiment`` simulates a plant of its own."""
    p = experiment.scenario.plant
    return p.model == "beam" and p.uncertainty is not None


def simulate_experiments(experiments, seeds, jobs: int | None = None):
    """Every experiment with every seed, as :func:`.batch.simulate_product` does cases.

    Run ``j * len(seeds) + r`` is experiment ``j`` with ``seeds[r]``; an uncertain plant
    is drawn anew for each seed (:func:`realisation`), the others share one loop.
    """
    from smartbeam_cli.batch import simulate_batch

    seeds = [int(s) for s in seeds]
    cases, index = [], []
    for e in experiments:
        if uncertain(e):
            index += range(len(cases), len(cases) + len(seeds))
            cases += [case(realisation(e, s)) for s in seeds]
        else:
            index += [len(cases)] * len(seeds)
            cases.append(case(e))
    result = simulate_batch(cases, seeds * len(experiments),
                            np.asarray(index, dtype=np.int64), jobs=jobs)
    # A run whose signals stayed finite but whose sums of squares overflowed a double
    # failed, as `smartbeam run` says (experiment.run); the batch leaves them infinite.
    for name in ("output_ise", "observer_ise", "innovation_ise"):
        column = result.metrics[:, result.names.index(name)]
        for b in np.flatnonzero(np.isinf(column)):
            if result.messages[b] is None:
                result.messages[b] = (f"{name} overflowed: the loop diverges (scale the drive "
                                      "or the initial state down)")
    return result


def draw_columns(experiment: Experiment, seed: int) -> dict[str, float]:
    """The modal multipliers of realisation ``seed``, one named value each ({} if certain).

    ``plant_frequency_scale_<mode>``, ``plant_damping_scale_<mode>``,
    ``plant_actuator_gain_scale_<patch>_<mode>``, ``plant_sensor_gain_scale_<patch>_<mode>``
    (modes from 1): what a sweep row records of the plant it simulated.
    """
    if not uncertain(experiment):
        return {}
    draw = uncertainty_draw(experiment.scenario.plant, seed)
    out = {}
    for kind in ("frequency", "damping"):
        out.update({f"plant_{kind}_scale_{i + 1}": float(v) for i, v in enumerate(draw[kind])})
    for kind in ("actuator_gain", "sensor_gain"):
        for name, values in draw[kind].items():
            out.update({f"plant_{kind}_scale_{name}_{i + 1}": float(v)
                        for i, v in enumerate(values)})
    return out


def fe_model(p):
    """The finite-element model of a ``model: beam`` plant spec (cached per spec)."""
    # Imported here: a run of a matrix plant (most runs) does not pay for the beam.
    from smartbeam_cli.beam import Beam, Patch, assemble

    key = p.model_dump_json(include={"beam", "patches", "elements"})
    if key not in _FE_MODELS:
        beam = Beam(**p.beam.model_dump())
        _FE_MODELS[key] = assemble(beam, [Patch(**q.model_dump()) for q in p.patches],
                                   p.elements)
    return _FE_MODELS[key]


_FE_MODELS: dict = {}


def continuous_model(p, prefix: str = "plant", scale=None):
    """``(ContinuousPlant, rows)`` of a plant spec.

    ``rows`` maps each sensor patch's name to its output row (``None`` for ``model:
    matrices``); ``scale`` holds modal multipliers (:func:`.beam.modal_model`).
    """
    if p.model != "beam":
        return (paper_beam() if p.A is None else ContinuousPlant(p.A, p.B, p.E, p.C)), None
    from smartbeam_cli.beam import modal_model

    try:
        modal = modal_model(fe_model(p), p.modes, p.damping, scale)
        names = list(modal.rows)
        if not names:
            raise DesignError("a loop needs at least one patch with role sensor",
                              key="plant.patches")
        output = p.output or names[0]
        if output not in modal.rows:
            raise DesignError(f"no sensor patch named {output!r}; sensor patches are {names}",
                              key="plant.output")
    except DesignError as exc:
        raise DesignError(exc.reason, key=(exc.key or "plant").replace("plant", prefix, 1)) \
            from None
    return ContinuousPlant(modal.A, modal.B, modal.E, modal.rows[output]), modal.rows


def _discrete(p, tau: float, canonical: bool, prefix: str, scale=None):
    """``(ContinuousPlant, rows, DiscretePlant, T_inv)`` of a plant spec at ``tau``."""
    with _designing(prefix):
        continuous, rows = continuous_model(p, prefix, scale)
        discrete = continuous.discretize(tau)
        model = discrete.to_observable_canonical() if canonical else discrete
        T_inv = np.linalg.inv(model.transform)
        if not (np.all(np.isfinite(model.Phi)) and np.all(np.isfinite(T_inv))):
            raise DesignError("the discrete model is not finite (tau too large for A?)",
                              key=f"{prefix}.tau")
    # The compiled loop unrolls its products into tuples of n * n and m * n numbers, which
    # numba refuses beyond ~1000 (n = 32 failed to compile, n = 16 took 10 s).
    if continuous.n > MAX_STATES:
        raise DesignError(f"the model has {continuous.n} states; the compiled engine handles "
                          f"at most {MAX_STATES}",
                          key=f"{prefix}.modes" if p.model == "beam" else f"{prefix}.A")
    return continuous, rows, model, T_inv


def _sensor_rows(sc: Scenario, continuous, rows, T_inv, prefix: str) -> np.ndarray:
    """Every sensor's output row in a model's simulated coordinates, (m, n)."""
    n = continuous.n
    out = []
    for i, s in enumerate(sc.sensors):
        if rows is not None:  # a beam: the patch of the sensor's name
            if s.name not in rows:
                raise DesignError(f"no sensor patch named {s.name!r} on the {prefix}'s beam; "
                                  f"sensor patches are {list(rows)}", key=f"sensors.{i}.name")
            row = rows[s.name]
        else:
            row = continuous.C[0] if s.row is None else np.asarray(s.row, dtype=float)
            if row.shape != (n,):
                raise DesignError(f"row must have {n} entries to match the {prefix}, got "
                                  f"{row.size}", key=f"sensors.{i}.row")
        # Rows are given in the model's coordinates; the loop runs in the transformed ones.
        out.append(row @ T_inv)
    return np.array(out)


def design_spec(plant, design):
    """The design model's full spec: the plant's keys, overridden by those ``design`` sets.

    ``design_model: {modes: 2}`` is the plant's beam with two modes. A design model of
    another ``model`` (the paper's matrices for a beam plant) inherits nothing but ``tau``.
    The plant's ``uncertainty``, ``initial_state`` and ``state_bound`` are the simulated
    plant's alone.
    """
    given = design.model_dump(include=design.model_fields_set)
    if given.get("model") is None:
        given.pop("model", None)
    if given.get("model", plant.model) != plant.model:
        base = {"tau": plant.tau}
    else:
        base = plant.model_dump(exclude_unset=True,
                                exclude={"uncertainty", "initial_state", "state_bound"})
    from pydantic import ValidationError

    try:
        return type(plant).model_validate({**base, **given, "tau": plant.tau})
    except ValidationError as exc:  # the plant's keys and these do not fit together
        first = exc.errors()[0]
        where = ".".join(["design_model", *map(str, first["loc"])])
        raise DesignError(first["msg"].removeprefix("Value error, "), key=where) from None


def _build(sc: Scenario) -> Experiment:
    p = sc.plant
    dm = None if sc.design_model is None else design_spec(p, sc.design_model)
    if dm is None and p.uncertainty is not None:
        # The observer and the controller know the nominal beam; each realisation of
        # the plant is drawn from it (realisation()).
        dm = design_spec(p, DesignModelSpec())
    if dm is None:
        continuous, rows, plant, T_inv = _discrete(p, p.tau, p.canonical, "plant")
        design, design_rows = None, None
    else:
        # The plant is simulated in its own coordinates; canonical applies to the design.
        continuous, rows, plant, T_inv = _discrete(p, p.tau, False, "plant")
        d_cont, d_rows, design, d_T_inv = _discrete(dm, p.tau, dm.canonical, "design_model")
        design_rows = _sensor_rows(sc, d_cont, d_rows, d_T_inv, "design_model")
    if rows is not None:
        for i, s in enumerate(sc.sensors):
            if s.row is not None and (dm is None or dm.model == "beam"):
                raise DesignError("a beam's sensor rows come from its patches; leave row out",
                                  key=f"sensors.{i}.row")
    n = continuous.n
    model = plant if design is None else design
    n_model = model.n
    if max(n, n_model) * len(sc.sensors) > MAX_SENSOR_STATES:
        raise DesignError(f"{len(sc.sensors)} sensors x {max(n, n_model)} states = "
                          f"{max(n, n_model) * len(sc.sensors)}, more than the compiled "
                          f"engine's {MAX_SENSOR_STATES}", key="sensors")
    measuring = _sensor_rows(sc, continuous, rows, T_inv, "plant")
    sensors = []
    for i, s in enumerate(sc.sensors):
        adc = None if s.adc is None else (s.adc.bits, s.adc.range)
        faults = tuple(Fault(f.kind, f.start, f.duration, getattr(f, "value", 0.0),
                             getattr(f, "rate", 0.0), getattr(f, "factor", 1.0))
                       for f in s.faults)
        sensors.append(Sensor(s.name, measuring[i], s.variance, adc, faults))
    array = SensorArray(sensors)
    # What the observer sees: the same sensors with their rows in the design model.
    seen = array if design is None else SensorArray(
        [Sensor(s.name, r, s.variance) for s, r in zip(sensors, design_rows, strict=True)])
    o = sc.observer
    vector = o.kind == "kalman" and o.measurement == "vector"
    if vector and not sc.fusion.enabled:
        raise DesignError("measurement: vector reads every sensor; fusion.enabled: false with "
                          f"sensor {sc.fusion.sensor!r} contradicts it (set fusion.enabled: "
                          "true, or measurement: fused)", key="observer.measurement")
    if vector:
        observer_input = VectorMeasurement(seen)
    elif sc.fusion.enabled:
        observer_input = MinimumVarianceFusion(seen)
    else:
        observer_input = SingleSensor(seen, sc.fusion.sensor)

    schedule = Schedule([_segment(s, i, sc.seed) for i, s in enumerate(sc.excitation)])
    disturbance = schedule.signal(p.tau)
    control_drive = None if sc.loop.control_drive is None else _control_drive(
        sc, p.tau, len(disturbance))

    with _designing("observer"):
        if o.kind == "hosm":
            observer = HOSMObserver(model, observer_input.row, o.A22s, o.lam, o.W, o.rho)
        elif o.kind == "kalman":
            observer = _kalman(o, model, observer_input, disturbance)
        else:
            poles = [complex(x.replace(" ", "")) if isinstance(x, str) else x for x in o.poles]
            observer = LuenbergerObserver(model, observer_input.row, poles)

    c = sc.controller
    with _designing("controller"):
        if c.kind == "dsmc":
            controller = ReachingLawDSMC(model, c.c, c.q_tau, c.eps_tau, c.feedforward)
        elif c.kind == "lqr":
            controller = LQR(model, c.q_output, c.q_state, c.r, c.feedforward)
        elif c.kind == "state_feedback":
            controller = StateFeedback(model, c.gain)
        else:
            controller = OpenLoop()
    if controller.feedforward == "estimated" and not observer.has_disturbance_estimate:
        hint = (", or give the filter a disturbance model (observer.disturbance)"
                if o.kind == "kalman" else "")
        raise DesignError(f"the {o.kind} observer gives no disturbance estimate; use "
                          f"feedforward: none or measured{hint}", key="controller.feedforward")
    x0 = _vector(p.initial_state, n, "plant.initial_state")
    x_hat0 = _vector(o.initial_estimate, n_model, "observer.initial_estimate")
    limits = getattr(c, "limits", None)
    actuation = Actuation(p.tau, math.inf if limits is None or limits.u_max is None
                          else limits.u_max,
                          math.inf if limits is None or limits.slew_rate is None
                          else limits.slew_rate, sc.loop.delay)
    gating = None
    if sc.fusion.gating is not None:
        # S_i = R_i + c_i P c_i^T with the Kalman filter's predicted covariance, R_i alone
        # for the observers that have none (fusion.Gating).
        S = array.variances.copy()
        if isinstance(observer, KalmanObserver):
            P = observer.P[:n_model, :n_model]
            S = S + np.einsum("ij,jk,ik->i", seen.rows, P, seen.rows)
        gating = Gating(sc.fusion.gating.threshold, S)
    loop = Loop(plant, array, observer_input, observer, controller, actuation, gating,
                design, design_rows)
    return Experiment(sc, loop, disturbance, schedule, x0, x_hat0, control_drive=control_drive)


def _control_drive(sc: Scenario, tau: float, samples: int) -> np.ndarray:
    """``loop.control_drive``'s signal, V: as long as the excitation, its own random stream."""
    drive = Schedule([_segment(s, i, sc.seed, CONTROL_DRIVE_STREAM)
                      for i, s in enumerate(sc.loop.control_drive)])
    try:
        signal = drive.signal(tau)
    except DesignError as exc:  # the segments name their keys as the excitation's
        raise DesignError(exc.reason, key=(exc.key or "").replace(
            "excitation", "loop.control_drive", 1)) from None
    if len(signal) != samples:
        raise DesignError(f"lasts {len(signal)} samples, the excitation {samples}: give them "
                          "the same total duration", key="loop.control_drive")
    return signal


#: Second word of a random segment's default seed: the segment's stream differs from the
#: sensor noise's (seeded by the run's seed alone) and from every other segment's.
DRIVE_STREAM = 0x64726976  # "driv"
#: The same for the segments of ``loop.control_drive``: independent of the excitation's.
CONTROL_DRIVE_STREAM = 0x63747276  # "ctrv"


def process_variance(spec, disturbance: np.ndarray) -> float:
    """A Kalman spec's process variance, V^2: as given, or ``auto``: the drive's mean power.

    The rule for ``auto`` treats the disturbance drive as white noise of the same
    power through E_tau: no tuning towards a result, and the same for every scenario.
    """
    if spec.process_variance != "auto":
        return float(spec.process_variance)
    return float(np.mean(np.square(disturbance))) if len(disturbance) else 0.0


def _kalman(spec, plant, observer_input, disturbance) -> KalmanObserver:
    n = plant.n
    if spec.Q is not None:
        lengths = sorted({len(r) for r in spec.Q})
        if len(spec.Q) != n or lengths != [n]:
            # Named as given: a ragged Q would otherwise fail in numpy ("setting an array
            # element with a sequence") and be reported as a numerical failure.
            shape = (f"{len(spec.Q)} x {lengths[0]}" if len(lengths) == 1 else
                     f"{len(spec.Q)} rows of {', '.join(map(str, lengths))} entries")
            raise DesignError(f"Q must be {n} x {n}, got {shape}", key="observer.Q")
        Q = np.asarray(spec.Q, dtype=float)
    else:
        E = plant.E_d[:, 0]
        Q = process_variance(spec, disturbance) * np.outer(E, E) + spec.state_variance * np.eye(n)
    if observer_input.vector:
        rows, R = observer_input.rows, observer_input.variances
    else:
        rows, R = observer_input.row[None, :], [observer_input.variance]
    return KalmanObserver(plant, rows, R, observer_input.vector, spec.form, Q, spec.disturbance,
                          spec.disturbance_variance or 0.0, spec.frequency)


def _segment(spec, i: int, scenario_seed: int, stream: int = DRIVE_STREAM):
    """The excitation segment of a segment spec (``i``: its index in the schedule)."""
    if spec.kind == "chirp":
        return Chirp(spec.duration, spec.f0, spec.f1, spec.amplitude, spec.method)
    if spec.kind == "random":
        # Derived from the scenario's ``seed:``, not the run's noise seed: the drive is
        # the same in every noise realisation, so the open-loop baseline is too.
        seed = (scenario_seed, stream, i) if spec.seed is None else spec.seed
        return RandomNoise(spec.duration, spec.rms, tuple(spec.band), seed)
    if spec.kind == "file":
        return FileSignal(Path(spec.path), spec.column, spec.time_column, spec.duration, i)
    if spec.kind == "impulse":
        return Segment("impulse", 0.0, spec.amplitude)
    return Segment(spec.kind, spec.duration, spec.amplitude, spec.frequency)


def _vector(values, n: int, key: str) -> np.ndarray:
    if values is None:
        return np.zeros(n)
    v = np.asarray(values, dtype=float)
    if v.shape != (n,):
        raise DesignError(f"must have {n} entries, got {v.size}", key=key)
    return v


def case(experiment: Experiment) -> LoopCase:
    """The experiment as a batch-engine case (loop, disturbance, initial conditions, bound).

    The bound is ``plant.state_bound``, or where the scenario gives none the bound of a
    diverged run (:func:`smartbeam_cli.baseline.divergence_bound`).
    """
    return LoopCase(experiment.loop, experiment.disturbance, experiment.x0, experiment.x_hat0,
                    experiment.scenario.plant.state_bound,
                    experiment.schedule.ends(experiment.loop.plant.tau),
                    control_drive=experiment.control_drive)


ENGINES = ("auto", "compiled", "reference", "c")
#: Longest run ``auto`` gives the plain loop: it needs ~45 us a sample but starts at
#: once, while loading the compiled loop costs ~0.3 s (numba import and cache load).
AUTO_REFERENCE_SAMPLES = 5000


def resolve_engine(experiment: Experiment, engine: str = "auto") -> str:
    """``"reference"``, ``"compiled"`` or ``"c"``: what ``engine`` (possibly ``"auto"``) runs.

    Raises
    ------
    DesignError
        ``engine`` is not one of :data:`ENGINES`.
    """
    if engine not in ENGINES:
        raise DesignError(f"engine must be one of {ENGINES}, got {engine!r}", key="--engine")
    if experiment.control_drive is not None and engine not in ("auto", "reference", "c"):
        raise DesignError("loop.control_drive runs in the reference loop only (--engine "
                          "reference, or auto)", key="--engine")
    if engine == "auto":
        n = len(experiment.disturbance)
        return ("reference" if n <= AUTO_REFERENCE_SAMPLES or experiment.control_drive
                is not None else "compiled")
    return engine


def scenario_sha256(scenario: Scenario) -> str:
    """SHA-256 of the resolved scenario's canonical JSON (sorted keys, no spaces)."""
    resolved = scenario.model_dump(mode="json")
    canonical = json.dumps(resolved, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


#: Measured peak memory of ``smartbeam run``: ~310 MB of Python, numpy, numba and pandas,
#: then ~48 bytes per time-series column and sample (the arrays, the DataFrame and its
#: CSV text: 499 MB at 2e5 samples, 690 MB at 4e5, 20 columns).
RUN_BASE_BYTES = 400 * 2**20
RUN_BYTES_PER_CELL = 50


def run_memory(experiment: Experiment) -> float:
    """Estimated peak bytes of running ``experiment`` and writing its time series."""
    n, m = experiment.loop.plant.n, len(experiment.loop.sensors)
    columns = 10 + 2 * n + m
    return RUN_BASE_BYTES + RUN_BYTES_PER_CELL * columns * len(experiment.disturbance)


def run_sha256(scenario_digest: str, seed: int, engine: str, drive_files: dict) -> str:
    """SHA-256 of what makes a run: the scenario's digest, the seed, the engine, the drives.

    ``run --from`` checks it, so that an edited seed or engine in a provenance block is
    noticed like an edited scenario.
    """
    text = json.dumps([scenario_digest, int(seed), engine, drive_files], sort_keys=True,
                      separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def drive_file_digests(scenario: Scenario) -> dict[str, str]:
    """SHA-256 of each CSV drive file the scenario reads (path -> hex digest).

    Recorded in the provenance: the scenario names the file, but only its content
    makes the run what it was.
    """
    from smartbeam_cli.excitation import read_drive_bytes

    out = {}
    for seg in scenario.excitation:
        if seg.kind == "file":
            data = read_drive_bytes(Path(seg.path))  # None: missing, a FIFO, a device...
            out[seg.path] = None if data is None else hashlib.sha256(data).hexdigest()
    return out


def run(experiment: Experiment, seed: int | None = None, source: str | None = None,
        engine: str = "auto") -> tuple[SimulationResult, dict]:
    """Simulate with ``seed`` (default: the scenario's) and return the result and its metrics.

    ``engine`` is ``"compiled"`` (the batch engine's loop), ``"reference"`` (the
    plain Python loop it is tested against; both give the same numbers to ~1e-12
    relative), ``"c"`` (the reference loop with the controller exported in C and compiled
    by the system compiler, :mod:`smartbeam_cli.export`: software in the loop) or
    ``"auto"``: the reference loop up to
    :data:`AUTO_REFERENCE_SAMPLES` samples, where it finishes before the compiled
    code is even loaded, the compiled loop beyond. Errors name ``source``
    (default: the scenario's name).
    """
    source = source or experiment.scenario.name
    seed = experiment.scenario.seed if seed is None else seed
    try:
        experiment = realisation(experiment, seed)
    except SmartbeamError as exc:
        raise exc.located(source=source) from None
    c = case(experiment)
    try:
        engine = resolve_engine(experiment, engine)
        if engine == "compiled":
            from smartbeam_cli.batch import simulate_one

            result = simulate_one(c, seed)
        else:  # "reference", or "c": the reference loop with the exported C controller
            controller = None
            if engine == "c":
                from smartbeam_cli.export import compiled

                controller = compiled(c.loop, c.x_hat0)
            result = simulate(c.loop, c.disturbance, np.random.default_rng(seed), c.x0,
                              c.x_hat0, c.bound, c.segments, controller=controller,
                              control_drive=c.control_drive)
    except SmartbeamError as exc:
        raise exc.located(source=source) from None
    metrics = compute_metrics(result)
    for name in ("output_ise", "observer_ise", "innovation_ise"):
        if not np.isfinite(metrics[name]):
            # Every signal stayed finite, but a sum of squares overflowed a double.
            raise SimulationError(f"{name} overflowed (the signals reach "
                                  f"{np.max(np.abs(result.y)):.3g} V): scale the drive or the "
                                  "initial state down", source=source)
    return result, metrics


def model_report(spec) -> dict:
    """Modal analysis of a plant spec (``smartbeam model``), without designing anything.

    For ``model: beam``: the finite-element model's natural frequencies, the damping,
    each mode's actuator and sensor gains (mass-normalised modes: modal force per volt,
    N/(V sqrt(kg)), and volts per unit of modal coordinate, V/(m sqrt(kg))); a beam
    without the actuators a loop needs (a bare beam) gives the frequencies only. For
    ``model: matrices``: the frequencies and damping of the eigenvalues of ``A``. For the
    paper's beam (its printed model, or the default geometry), ``paper`` sets the kept
    modes' frequencies beside Table 1's 5.5 and 30.4 Hz.

    Raises
    ------
    DesignError
        More modes than the mesh's degrees of freedom, a bad patch.
    """
    from smartbeam_cli.beam import PAPER_FREQUENCIES_HZ, damping_ratios, modal_model
    from smartbeam_cli.scenario import PAPER_PATCHES, BeamSpec

    out: dict = {"model": spec.model}
    if spec.model == "beam":
        fe = fe_model(spec)
        if spec.modes > fe.K.shape[0]:
            raise DesignError(f"must lie in 1..{fe.K.shape[0]} (the mesh's degrees of "
                              f"freedom), got {spec.modes}", key="plant.modes")
        count = spec.modes
        freqs = fe.frequencies_hz(count)
        out.update(elements=len(fe.nodes) - 1, modes=count, frequencies_hz=freqs.tolist(),
                   damping=damping_ratios(spec.damping, count).tolist())
        roles = [p.role for p in fe.patches]
        if roles.count("control") == 1 and roles.count("disturbance") == 1:
            modal = modal_model(fe, count, spec.damping)
            out["actuator_gains"] = {k: v.tolist() for k, v in modal.actuator_gains.items()}
            out["sensor_gains"] = {k: v.tolist() for k, v in modal.sensor_gains.items()}
        out["patches"] = [{"name": p.name, "role": p.role, "position": p.position,
                           "side": p.side, "length": p.length} for p in fe.patches]
        papers = spec.beam == BeamSpec() and list(spec.patches) == list(PAPER_PATCHES)
    else:
        A = continuous_model(spec)[0].A
        lam = np.linalg.eigvals(A)
        lam = lam[np.argsort(np.abs(lam))]
        pairs = [v for v in lam if v.imag > 0]
        freqs = np.array([abs(v) / (2 * np.pi) for v in pairs])
        out.update(modes=len(pairs), frequencies_hz=freqs.tolist(),
                   damping=[float(-v.real / abs(v)) for v in pairs])
        papers = spec.A is None
    if papers:
        out["paper"] = [{"mode": i + 1, "paper_hz": paper, "smartbeam_hz": float(freqs[i]),
                         "difference_hz": float(freqs[i] - paper),
                         "difference_percent": float(100 * (freqs[i] / paper - 1))}
                        for i, paper in enumerate(PAPER_FREQUENCIES_HZ) if i < len(freqs)]
    return out


def describe(experiment: Experiment) -> dict:
    """The derived design: matrices, gains, eigenvalues, and every check's outcome."""
    loop = experiment.loop
    plant = loop.plant
    if isinstance(loop.observer, HOSMObserver):
        given = experiment.scenario.observer.disturbance_rate_bound
        bound = experiment.schedule.rate_bound(plant.tau) if given is None else given
        obs = loop.observer.design_report(disturbance_rate_bound=bound,
                                          bound_source="observer.disturbance_rate_bound"
                                          if given is not None else "excitation")
    else:
        obs = loop.observer.design_report()
    spec = experiment.scenario.observer
    if spec.kind == "kalman" and spec.Q is None:
        obs["process_variance"] = process_variance(spec, experiment.disturbance)
        obs["process_variance_source"] = ("auto: the excitation's mean power, mean d^2"
                                          if spec.process_variance == "auto" else "given")
    ctrl = loop.controller.design_report()
    checks = [dict(block="observer", **c) for c in obs.get("checks", [])]
    checks += [dict(block="controller", **c) for c in ctrl.get("checks", [])]
    checks += [dict(block="excitation", **c) for c in experiment.schedule.checks(plant.tau)]
    def matrices(model):
        return {
            "tau": model.tau,
            "Phi_tau": model.Phi.tolist(),
            "Gamma_tau": model.Gamma[:, 0].tolist(),
            "E_tau": model.E_d[:, 0].tolist(),
            "C": model.C[0].tolist(),
            "T": model.transform.tolist(),
            "open_loop_eigenvalues": complex_list(np.linalg.eigvals(model.Phi)),
        }

    design = {} if loop.design is None else {"design_model": matrices(loop.design)}
    return {
        "scenario": experiment.scenario.name,
        "plant": matrices(plant),
        **design,
        "observer_input": {
            "label": loop.observer_input.label,
            "variance": loop.observer_input.variance,
            "weights": np.asarray(loop.observer_input.weights).tolist(),
        },
        "observer": {k: v for k, v in obs.items() if k != "checks"},
        "controller": {k: v for k, v in ctrl.items() if k != "checks"},
        "checks": checks,
    }


def warnings(experiment: Experiment, metrics: dict | None = None) -> list[str]:
    """Every soft warning of an experiment, one line each (``block or key: reason``).

    The failed soft design checks and, after a run (``metrics``), a peak drive above a
    piezo amplifier's range with nothing limiting it. The CLI prints them to stderr
    (table mode) or puts them into its JSON.
    """
    out = []
    for check in describe(experiment)["checks"]:
        if check.get("soft") and not check["passed"]:
            if "message" in check:
                out.append(f"{check['key']}: {check['message']}")
            else:
                out.append(f"{check['block']}: {check['name']} not met (value "
                           f"{check['value']:.4g}); sufficient condition only")
    out += _timing_warnings(experiment)
    if metrics is not None and not experiment.loop.actuation.limited:
        from smartbeam_cli.actuator import max_abs_warning

        peak = metrics.get("max_abs_control")
        text = max_abs_warning(float("nan") if peak is None else peak)
        if text:
            out.append(f"controller: {text}")
    return out


def _timing_warnings(experiment: Experiment) -> list[str]:
    """Faults and a delay that the run is too short to see: they change nothing."""
    sc = experiment.scenario
    N = len(experiment.disturbance)
    end = N * sc.plant.tau
    out = []
    for i, sensor in enumerate(sc.sensors):
        for j, fault in enumerate(sensor.faults or []):
            if fault.start >= end:
                out.append(f"sensors.{i}.faults.{j}: starts at {fault.start:g} s, at or after "
                           f"the run's end ({end:g} s): it changes nothing")
    delay = sc.loop.delay if sc.loop is not None else 0
    if delay >= N > 0:
        out.append(f"loop.delay: {delay} samples is as long as the run ({N} samples) or "
                   "longer: the control never reaches the plant")
    return out


def _realisation_record(sc: Scenario, seed: int) -> dict:
    """``{"plant_realisation": the draw's multipliers}`` for an uncertain plant, else ``{}``."""
    if sc.plant.model != "beam" or sc.plant.uncertainty is None:
        return {}
    draw = uncertainty_draw(sc.plant, seed)
    return {"plant_realisation": {
        k: ({n: v.tolist() for n, v in d.items()} if isinstance(d, dict) else d.tolist())
        for k, d in draw.items()}}


def metrics_document(experiment: Experiment, metrics: dict, seed: int,
                     engine: str = "reference") -> dict:
    """The content of ``metrics.json``: values, definitions and where they came from.

    ``engine`` (``reference`` or ``compiled``) is recorded: the two agree to ~1e-12
    relative, not bit for bit, so ``run --from`` reruns on the same one.
    """
    sc = experiment.scenario
    resolved = sc.model_dump(mode="json")
    digest, drives = scenario_sha256(sc), drive_file_digests(sc)  # each file read once
    return {
        "scenario": sc.name,
        "observer": sc.observer.kind,
        "observer_input": experiment.loop.observer_input.label,
        "controller": sc.controller.kind,
        "seed": seed,
        "smartbeam_version": __version__,
        # A count is an integer in every output (as in --json).
        "metrics": {k: int(v) if k == "n_samples" and np.isfinite(v) else finite_or_none(v)
                    for k, v in metrics.items()},
        "definitions": {k: dict(zip(("unit", "definition"), definition(k), strict=True))
                        for k in metrics},
        "provenance": {
            "smartbeam_version": __version__,
            "numpy_version": np.__version__,
            "scipy_version": scipy.__version__,
            "python_version": platform.python_version(),
            "seed": seed,
            "engine": engine,
            "scenario_sha256": digest,
            "drive_files": drives,
            "run_sha256": run_sha256(digest, seed, engine, drives),
            **_realisation_record(sc, seed),
            "scenario": resolved,
        },
    }
