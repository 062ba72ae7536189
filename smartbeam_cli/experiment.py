"""From a validated Scenario to blocks, a simulation, metrics and a design report.

This is the only module that knows both the scenario schema and the blocks.
"""

from __future__ import annotations

import contextlib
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
from smartbeam_cli.scenario import Scenario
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
MAX_STATES = 16
MAX_SENSOR_STATES = 256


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


def _build(sc: Scenario) -> Experiment:
    p = sc.plant
    with _designing("plant"):
        continuous = paper_beam() if p.A is None else ContinuousPlant(p.A, p.B, p.E, p.C)
        n = continuous.n
        discrete = continuous.discretize(p.tau)
        plant = discrete.to_observable_canonical() if p.canonical else discrete
        T_inv = np.linalg.inv(plant.transform)
        if not (np.all(np.isfinite(plant.Phi)) and np.all(np.isfinite(T_inv))):
            raise DesignError("the discrete model is not finite (tau too large for A?)",
                              key="plant.tau")

    # The compiled loop unrolls its products into tuples of n * n and m * n numbers, which
    # numba refuses beyond ~1000 (n = 32 failed to compile, n = 16 took 10 s).
    if n > MAX_STATES:
        raise DesignError(f"the model has {n} states; the compiled engine handles at most "
                          f"{MAX_STATES}", key="plant.A")
    if n * len(sc.sensors) > MAX_SENSOR_STATES:
        raise DesignError(f"{len(sc.sensors)} sensors x {n} states = "
                          f"{n * len(sc.sensors)}, more than the compiled engine's "
                          f"{MAX_SENSOR_STATES}", key="sensors")
    sensors = []
    for i, s in enumerate(sc.sensors):
        row = continuous.C[0] if s.row is None else np.asarray(s.row, dtype=float)
        if row.shape != (n,):
            raise DesignError(f"row must have {n} entries, got {row.size}",
                              key=f"sensors.{i}.row")
        # Rows are given in the model's coordinates; the loop runs in the plant's.
        adc = None if s.adc is None else (s.adc.bits, s.adc.range)
        faults = tuple(Fault(f.kind, f.start, f.duration, getattr(f, "value", 0.0),
                             getattr(f, "rate", 0.0), getattr(f, "factor", 1.0))
                       for f in s.faults)
        sensors.append(Sensor(s.name, row @ T_inv, s.variance, adc, faults))
    array = SensorArray(sensors)
    o = sc.observer
    vector = o.kind == "kalman" and o.measurement == "vector"
    if vector and not sc.fusion.enabled:
        raise DesignError("measurement: vector reads every sensor; fusion.enabled: false with "
                          f"sensor {sc.fusion.sensor!r} contradicts it (set fusion.enabled: "
                          "true, or measurement: fused)", key="observer.measurement")
    if vector:
        observer_input = VectorMeasurement(array)
    elif sc.fusion.enabled:
        observer_input = MinimumVarianceFusion(array)
    else:
        observer_input = SingleSensor(array, sc.fusion.sensor)

    schedule = Schedule([_segment(s, i, sc.seed) for i, s in enumerate(sc.excitation)])
    disturbance = schedule.signal(p.tau)

    with _designing("observer"):
        if o.kind == "hosm":
            observer = HOSMObserver(plant, observer_input.row, o.A22s, o.lam, o.W, o.rho)
        elif o.kind == "kalman":
            observer = _kalman(o, plant, observer_input, disturbance)
        else:
            poles = [complex(x.replace(" ", "")) if isinstance(x, str) else x for x in o.poles]
            observer = LuenbergerObserver(plant, observer_input.row, poles)

    c = sc.controller
    with _designing("controller"):
        if c.kind == "dsmc":
            controller = ReachingLawDSMC(plant, c.c, c.q_tau, c.eps_tau, c.feedforward)
        elif c.kind == "lqr":
            controller = LQR(plant, c.q_output, c.q_state, c.r, c.feedforward)
        elif c.kind == "state_feedback":
            controller = StateFeedback(plant, c.gain)
        else:
            controller = OpenLoop()
    if controller.feedforward == "estimated" and not observer.has_disturbance_estimate:
        hint = (", or give the filter a disturbance model (observer.disturbance)"
                if o.kind == "kalman" else "")
        raise DesignError(f"the {o.kind} observer gives no disturbance estimate; use "
                          f"feedforward: none or measured{hint}", key="controller.feedforward")
    x0 = _vector(p.initial_state, n, "plant.initial_state")
    x_hat0 = _vector(o.initial_estimate, n, "observer.initial_estimate")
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
            P = observer.P[:n, :n]
            S = S + np.einsum("ij,jk,ik->i", array.rows, P, array.rows)
        gating = Gating(sc.fusion.gating.threshold, S)
    loop = Loop(plant, array, observer_input, observer, controller, actuation, gating)
    return Experiment(sc, loop, disturbance, schedule, x0, x_hat0)


#: Second word of a random segment's default seed: the segment's stream differs from the
#: sensor noise's (seeded by the run's seed alone) and from every other segment's.
DRIVE_STREAM = 0x64726976  # "driv"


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
        Q = np.asarray(spec.Q, dtype=float)
        if Q.shape != (n, n):
            raise DesignError(f"Q must be {n} x {n}, got {len(spec.Q)} rows", key="observer.Q")
    else:
        E = plant.E_d[:, 0]
        Q = process_variance(spec, disturbance) * np.outer(E, E) + spec.state_variance * np.eye(n)
    if observer_input.vector:
        rows, R = observer_input.rows, observer_input.variances
    else:
        rows, R = observer_input.row[None, :], [observer_input.variance]
    return KalmanObserver(plant, rows, R, observer_input.vector, spec.form, Q, spec.disturbance,
                          spec.disturbance_variance or 0.0, spec.frequency)


def _segment(spec, i: int, scenario_seed: int):
    """The excitation segment of a segment spec (``i``: its index in the schedule)."""
    if spec.kind == "chirp":
        return Chirp(spec.duration, spec.f0, spec.f1, spec.amplitude, spec.method)
    if spec.kind == "random":
        # Derived from the scenario's ``seed:``, not the run's noise seed: the drive is
        # the same in every noise realisation, so the open-loop baseline is too.
        seed = (scenario_seed, DRIVE_STREAM, i) if spec.seed is None else spec.seed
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
    """The experiment as a batch-engine case (loop, disturbance, initial conditions, bound)."""
    bound = experiment.scenario.plant.state_bound
    return LoopCase(experiment.loop, experiment.disturbance, experiment.x0, experiment.x_hat0,
                    np.inf if bound is None else bound,
                    experiment.schedule.ends(experiment.loop.plant.tau))


ENGINES = ("auto", "compiled", "reference")
#: Longest run ``auto`` gives the plain loop: it needs ~45 us a sample but starts at
#: once, while loading the compiled loop costs ~0.3 s (numba import and cache load).
AUTO_REFERENCE_SAMPLES = 5000


def resolve_engine(experiment: Experiment, engine: str = "auto") -> str:
    """``"reference"`` or ``"compiled"``: what ``engine`` (possibly ``"auto"``) runs.

    Raises
    ------
    DesignError
        ``engine`` is not one of :data:`ENGINES`.
    """
    if engine not in ENGINES:
        raise DesignError(f"engine must be one of {ENGINES}, got {engine!r}", key="--engine")
    if engine == "auto":
        n = len(experiment.disturbance)
        return "reference" if n <= AUTO_REFERENCE_SAMPLES else "compiled"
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
    relative) or ``"auto"``: the reference loop up to
    :data:`AUTO_REFERENCE_SAMPLES` samples, where it finishes before the compiled
    code is even loaded, the compiled loop beyond. Errors name ``source``
    (default: the scenario's name).
    """
    source = source or experiment.scenario.name
    seed = experiment.scenario.seed if seed is None else seed
    c = case(experiment)
    try:
        engine = resolve_engine(experiment, engine)
        if engine == "compiled":
            from smartbeam_cli.batch import simulate_one

            result = simulate_one(c, seed)
        else:  # resolve_engine leaves only "compiled" and "reference"
            result = simulate(c.loop, c.disturbance, np.random.default_rng(seed), c.x0,
                              c.x_hat0, c.state_bound, c.segments)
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
    return {
        "scenario": experiment.scenario.name,
        "plant": {
            "tau": plant.tau,
            "Phi_tau": plant.Phi.tolist(),
            "Gamma_tau": plant.Gamma[:, 0].tolist(),
            "E_tau": plant.E_d[:, 0].tolist(),
            "C": plant.C[0].tolist(),
            "T": plant.transform.tolist(),
            "open_loop_eigenvalues": complex_list(np.linalg.eigvals(plant.Phi)),
        },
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
    if metrics is not None and not experiment.loop.actuation.limited:
        from smartbeam_cli.actuator import max_abs_warning

        peak = metrics.get("max_abs_control")
        text = max_abs_warning(float("nan") if peak is None else peak)
        if text:
            out.append(f"controller: {text}")
    return out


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
        "metrics": {k: finite_or_none(v) for k, v in metrics.items()},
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
            "scenario": resolved,
        },
    }
