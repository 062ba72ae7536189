"""Reproduce the paper: its Tables 3-5 over many noise realisations, its claims, a noise study.

:func:`run_study` computes every number (no plotting, no files): the six cases of
Tables 3-5 and the open loop over ``n_seeds`` realisations, one recorded run of
each at the scenarios' own seed for the figures, and the noise-level study.
:func:`tables`, :func:`evaluate_claims` and :func:`noise_summary` turn it into
results; ``figures.py`` draws them and :mod:`smartbeam_cli.report` writes REPORT.md and
the whole folder (it imports this module, never the other way round).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from smartbeam_cli.batch import simulate_one, simulate_product
from smartbeam_cli.errors import ScenarioError, SmartbeamError
from smartbeam_cli.experiment import build, case
from smartbeam_cli.paper import paper_values, printed_cell
from smartbeam_cli.scenario import Scenario, load_scenario
from smartbeam_cli.stats import fraction, mean_ci
from smartbeam_cli.sweep import realisation_seeds

OBSERVERS = ("hosm", "luenberger")
OBSERVER_NAMES = {"hosm": "HOSM", "luenberger": "conventional"}
INPUTS = ("sensor_I", "sensor_II", "fused")
TABLE3 = ("observer_ise", "observer_iae")
CLOSED_LOOP = ("output_ise", "output_iae", "max_abs_output", "max_abs_control")
TABLE_OF = {"hosm": "table4", "luenberger": "table5"}
#: Noise scales of the study, relative to the paper's stated covariances (0.01, 0.05 V^2):
#: six decades down from them, four points per decade.
NOISE_SCALES = tuple(float(s) for s in np.geomspace(1e-6, 1.0, 25))
#: Drive amplitudes of the amplitude study, V: 0.1 to 10, four points per decade.
AMPLITUDES = tuple(float(a) for a in np.geomspace(0.1, 10.0, 9))
#: "Beyond the paper": the observers and controllers combined on the paper's fused case,
#: each named by where its spec is found: a paper case (observer kind, input) or a baseline
#: scenario (observer kind, measurement, controller kind) of scenarios/baselines/.
BEYOND_OBSERVERS = {"HOSM": ("paper", ("hosm", "fused")),
                    "conventional": ("paper", ("luenberger", "fused")),
                    "Kalman": ("baseline", ("kalman", "fused", "dsmc")),
                    "Kalman vector": ("baseline", ("kalman", "vector", "dsmc"))}
BEYOND_CONTROLLERS = {"DSMC": ("paper", ("hosm", "fused")),
                      "LQR": ("baseline", ("kalman", "fused", "lqr"))}
#: The paper's combination, which every other one is compared with.
PAPERS_COMBINATION = ("HOSM", "DSMC")
#: Indices of the comparison (smaller is better), and the attenuations (larger is better).
BEYOND_INDICES = TABLE3 + CLOSED_LOOP
BEYOND_ATTENUATION = ("attenuation_db", "peak_attenuation_db")


@dataclass
class Study:
    """Every number of a reproduction.

    Attributes
    ----------
    scenarios : dict
        ``(observer, input) -> Scenario`` for the six cases, ``"open_loop"`` -> Scenario.
    seeds : list of int
        The realisations' noise seeds.
    metrics : dict
        ``(observer, input)`` or ``"open_loop"`` -> {metric: ndarray over seeds}.
    recorded : dict
        Same keys -> SimulationResult of the scenario's own seed (for the figures).
    noise_scales : tuple of float
        Scales of the noise study.
    noise_metrics : dict
        ``(observer, input)`` -> {metric: ndarray (scales, noise seeds)}.
    failed : dict
        Case key -> messages of its failed realisations.
    experiments : dict
        Case key -> the built Experiment (designs, for the report).
    amplitudes, amplitude_seeds, amplitude_metrics
        The amplitude study (empty if not run): ``(observer, input)`` ->
        {metric: ndarray (amplitudes, noise scales, seeds)}.
    frf : dict
        ``(observer, input)`` -> :class:`smartbeam_cli.frf.Study` (empty if not run).
    beyond : dict
        ``"shipped"`` and ``"stated"`` (noise) -> ``(observer, controller)`` (names of
        :data:`BEYOND_OBSERVERS`, :data:`BEYOND_CONTROLLERS`) -> {metric: ndarray over
        the seeds of the tables}, the same realisations as the paper's cases (empty if
        not run).
    """

    scenarios: dict
    seeds: list[int]
    metrics: dict
    recorded: dict
    noise_scales: tuple
    noise_seeds: list[int]
    noise_metrics: dict
    failed: dict = field(default_factory=dict)
    experiments: dict = field(default_factory=dict)
    amplitudes: tuple = ()
    amplitude_seeds: list = field(default_factory=list)
    amplitude_metrics: dict = field(default_factory=dict)
    frf: dict = field(default_factory=dict)
    beyond: dict = field(default_factory=dict)
    beyond_scenarios: dict = field(default_factory=dict)
    #: "Real hardware": condition name -> (observer, input) -> {metric: ndarray over the
    #: first ``len(hardware_seeds)`` seeds of the tables}; ``"none"`` is the paper's loop.
    hardware: dict = field(default_factory=dict)
    hardware_seeds: list = field(default_factory=list)
    hardware_scenarios: dict = field(default_factory=dict)
    #: "The physical beam": scenario name -> {metric: ndarray over ``physical_seeds``}
    #: (an uncertain plant drawn anew for each), and the runs' failure messages.
    physical: dict = field(default_factory=dict)
    physical_seeds: list = field(default_factory=list)
    physical_scenarios: dict = field(default_factory=dict)
    physical_failed: dict = field(default_factory=dict)
    #: "The calibrated beam": one row per single free parameter fitted to the paper's
    #: identified modes (:func:`_calibration_study`), the change applied (key, value), and
    #: the physical scenarios run on the calibrated beam (as ``physical``).
    calibration: list = field(default_factory=list)
    calibrated_change: tuple | None = None
    physical_calibrated: dict = field(default_factory=dict)
    physical_calibrated_scenarios: dict = field(default_factory=dict)
    physical_calibrated_failed: dict = field(default_factory=dict)
    #: "Tuned": :func:`smartbeam_cli.reproduce_tuned.tuned_study`'s table (None: not run),
    #: its trials per study and search realisations.
    tuned: pd.DataFrame | None = None
    tune_trials: int = 0
    tune_seeds: int = 0


def _baseline_key(sc: Scenario) -> tuple:
    return (sc.observer.kind, getattr(sc.observer, "measurement", "fused"), sc.controller.kind)


def _load_baselines(folder: Path) -> dict:
    """The baseline scenarios of ``folder`` keyed by (observer, measurement, controller)."""
    if not folder.is_dir():
        raise ScenarioError("no such folder (run from a smartbeam checkout, or pass "
                            "--baselines)", source=str(folder))
    found: dict = {}
    for path in sorted(folder.glob("*.yaml")):
        sc = load_scenario(path)
        key = _baseline_key(sc)
        if key in found:
            raise ScenarioError(f"a second baseline for {key}", source=str(path))
        found[key] = sc
    needed = {k for src, k in (*BEYOND_OBSERVERS.values(), *BEYOND_CONTROLLERS.values())
              if src == "baseline"}
    missing = sorted(needed - set(found))
    if missing:
        raise ScenarioError(f"missing the baselines (observer, measurement, controller) "
                            f"{missing}", source=str(folder))
    return found


def _load_physical(folder: Path) -> dict:
    """The physical-beam scenarios of ``folder`` (scenarios/physical), keyed by name."""
    if not folder.is_dir():
        raise ScenarioError("no such folder (run from a smartbeam checkout, or pass "
                            "--physical-scenarios)", source=str(folder))
    found = {}
    for path in sorted(folder.glob("*.yaml")):
        sc = load_scenario(path)
        found[sc.name] = (sc, path)
    if not found:
        raise ScenarioError("holds no scenario", source=str(folder))
    return found


def _load_hardware(folder: Path) -> dict:
    """The hardware conditions of ``folder`` (scenarios/hardware), keyed by scenario name."""
    if not folder.is_dir():
        raise ScenarioError("no such folder (run from a smartbeam checkout, or pass "
                            "--hardware-scenarios)", source=str(folder))
    found = {load_scenario(path).name: load_scenario(path)
             for path in sorted(folder.glob("*.yaml"))}
    if not found:
        raise ScenarioError("holds no scenario", source=str(folder))
    return found


def with_hardware(paper: Scenario, hardware: Scenario) -> Scenario:
    """``paper`` under ``hardware``'s conditions; everything else stays the paper's.

    The conditions: its actuator limits, delay, sensors' converters and faults (by
    position) and gating.
    """
    if len(hardware.sensors) != len(paper.sensors):
        raise ScenarioError(f"has {len(hardware.sensors)} sensors, the paper's cases "
                            f"{len(paper.sensors)}", source=hardware.name)
    sensors = [s.model_copy(update={"adc": h.adc, "faults": h.faults})
               for s, h in zip(paper.sensors, hardware.sensors, strict=True)]
    fusion = paper.fusion.model_copy(update={"gating": hardware.fusion.gating})
    limits = getattr(hardware.controller, "limits", None)
    controller = paper.controller.model_copy(update={"limits": limits})
    return paper.model_copy(update={"sensors": sensors, "fusion": fusion,
                                    "controller": controller, "loop": hardware.loop})


def beyond_scenarios(paper: dict, baselines: dict) -> dict:
    """Every observer x controller of "Beyond the paper" on the paper's fused case."""
    def spec(source, key, block):
        return getattr((paper if source == "paper" else baselines)[key], block)

    base = paper[("hosm", "fused")]
    out = {}
    for o, (o_src, o_key) in BEYOND_OBSERVERS.items():
        for c, (c_src, c_key) in BEYOND_CONTROLLERS.items():
            name = f"beyond_{o}_{c}".replace(" ", "_").lower()
            out[(o, c)] = base.model_copy(update={
                "name": name, "observer": spec(o_src, o_key, "observer"),
                "controller": spec(c_src, c_key, "controller")})
    return out


def _load_cases(folder: Path, open_loop: Path) -> dict:
    """The six paper scenarios of ``folder`` keyed by (observer, input), and the open loop."""
    if not folder.is_dir():
        raise ScenarioError("no such folder (run from a smartbeam checkout, or pass "
                            "--scenarios)", source=str(folder))
    found: dict = {}
    for path in sorted(folder.glob("*.yaml")):
        sc = load_scenario(path)
        label = sc.fusion.sensor if not sc.fusion.enabled else "fused"
        key = (sc.observer.kind, label)
        if sc.controller.kind != "dsmc" or key[1] not in INPUTS:
            raise ScenarioError(f"not one of the paper's six closed-loop cases ({key})",
                                source=str(path))
        if key in found:
            raise ScenarioError(f"a second scenario for {key}", source=str(path))
        found[key] = sc
    missing = [k for k in ((o, i) for o in OBSERVERS for i in INPUTS) if k not in found]
    if missing:
        raise ScenarioError(f"missing the paper's cases {missing}", source=str(folder))
    found["open_loop"] = load_scenario(open_loop)
    return found


def _with_amplitude(sc: Scenario, amplitude: float) -> Scenario:
    """Every excitation segment's amplitude set to ``amplitude``, V."""
    segments = [seg.model_copy(update={"amplitude": amplitude}) if hasattr(seg, "amplitude")
                else seg for seg in sc.excitation]
    return sc.model_copy(update={"excitation": segments})


def _with_noise_scale(sc: Scenario, scale: float) -> Scenario:
    stated = paper_values()["sensor_variances"]
    if len(sc.sensors) != len(stated):
        raise ScenarioError(f"the noise study needs the paper's {len(stated)} sensors",
                            source=sc.name)
    sensors = [s.model_copy(update={"variance": scale * v})
               for s, v in zip(sc.sensors, stated, strict=True)]
    return sc.model_copy(update={"sensors": sensors})


def run_study(folder: Path, open_loop: Path, n_seeds: int = 1000, noise_seeds: int = 200,
              noise_scales=NOISE_SCALES, seed: int | None = None, amplitude_seeds: int = 0,
              amplitudes=AMPLITUDES, with_frf: bool = False, frf_points: int = 80,
              baselines: Path | None = None, hardware: Path | None = None,
              hardware_seeds: int = 200, physical: Path | None = None,
              physical_seeds: int = 200, tune_trials: int = 0, tune_seeds: int = 16,
              progress=None) -> Study:
    """Simulate everything a reproduction reports.

    Parameters
    ----------
    folder : Path
        The six scenarios of Tables 3-5 (``scenarios/paper``).
    open_loop : Path
        The open-loop scenario (the paper's Fig. 2).
    n_seeds, noise_seeds : int
        Realisations for the tables and claims, and per point of the noise study.
    noise_scales : sequence of float
        Common noise scales (relative to the paper's 0.01 and 0.05 V^2).
    seed : int, optional
        Base seed of the realisations (default: the sensor-I HOSM scenario's seed).
    amplitude_seeds : int
        Realisations per point of the amplitude study (drive amplitude x noise scale,
        every case); 0 leaves it out.
    amplitudes : sequence of float
        Drive amplitudes of the amplitude study, V (both segments).
    with_frf : bool
        Also measure each case's stepped-sine FRF with its sensor noise (``frf_points``
        frequencies).
    baselines : Path, optional
        The baseline scenarios (``scenarios/baselines``): every observer x controller
        of :data:`BEYOND_OBSERVERS` and :data:`BEYOND_CONTROLLERS`, on the tables'
        realisations at the shipped and at the stated noise ("Beyond the paper").
    hardware : Path, optional
        The hardware conditions (``scenarios/hardware``): the six cases under each one,
        over the tables' first ``hardware_seeds`` realisations ("Real hardware").
    physical, physical_seeds : Path, int, optional
        The physical-beam scenarios (``scenarios/physical``), each over the tables' first
        ``physical_seeds`` realisations, an uncertain plant drawn anew for each ("The
        physical beam").
    tune_trials, tune_seeds : int
        "Tuned": each loop of :data:`smartbeam_cli.reproduce_tuned.CASES` tuned at both
        noise levels with ``tune_trials`` trials on ``tune_seeds`` realisations each (0
        trials leaves it out).
    progress : callable, optional
        Called as ``progress(label, done, total)`` when each stage starts (``done``
        stages of ``total`` finished), and once more with ``done == total`` at the end.
    """
    labels = _stages(n_seeds, noise_seeds, len(noise_scales), amplitude_seeds, len(amplitudes),
                     baselines is not None, hardware is not None, min(hardware_seeds, n_seeds),
                     with_frf, frf_points, physical is not None, min(physical_seeds, n_seeds),
                     tune_trials, tune_seeds)
    stages, n_stages, done = iter(labels), len(labels), 0

    def stage():
        nonlocal done
        if progress is not None:
            progress(next(stages), done, n_stages)
        done += 1

    stage()
    if physical is not None:
        from smartbeam_cli.batch import expect_looped

        expect_looped()
    scenarios = _load_cases(folder, open_loop)
    keys = [(o, i) for o in OBSERVERS for i in INPUTS] + ["open_loop"]
    base = scenarios[("hosm", "sensor_I")].seed if seed is None else seed
    seeds = realisation_seeds(base, n_seeds)
    experiments = {k: build(scenarios[k], source=scenarios[k].name) for k in keys}
    cases = [case(experiments[k]) for k in keys]
    result = simulate_product(cases, seeds)
    metrics, failed = {}, {}
    for j, k in enumerate(keys):
        rows = result.metrics[j * n_seeds:(j + 1) * n_seeds]
        metrics[k] = {name: rows[:, c] for c, name in enumerate(result.names)}
        bad = [m for m in result.messages[j * n_seeds:(j + 1) * n_seeds] if m]
        if bad:
            failed[k] = bad
    recorded = {}
    for k, c in zip(keys, cases, strict=True):
        try:
            recorded[k] = simulate_one(c, scenarios[k].seed)
        except SmartbeamError as exc:
            where = open_loop if k == "open_loop" else folder / f"{scenarios[k].name}.yaml"
            raise exc.located(source=str(where)) from None

    stage()
    nseeds = realisation_seeds(base + 1, noise_seeds)
    study_keys = keys[:-1]
    ncases = [case(build(_with_noise_scale(scenarios[k], s), source=scenarios[k].name))
              for s in noise_scales for k in study_keys]
    nres = simulate_product(ncases, nseeds)
    cube = nres.metrics.reshape(len(noise_scales), len(study_keys), noise_seeds,
                                len(nres.names))
    noise_metrics = {k: {name: cube[:, j, :, c] for c, name in enumerate(nres.names)}
                     for j, k in enumerate(study_keys)}
    study = Study(scenarios, seeds, metrics, recorded, tuple(noise_scales), nseeds,
                  noise_metrics, failed, experiments)
    if amplitude_seeds:
        stage()
        aseeds = realisation_seeds(base + 2, amplitude_seeds)
        acases = [case(build(_with_amplitude(_with_noise_scale(scenarios[k], s), a),
                             source=scenarios[k].name))
                  for a in amplitudes for s in noise_scales for k in study_keys]
        ares = simulate_product(acases, aseeds)
        cube = ares.metrics.reshape(len(amplitudes), len(noise_scales), len(study_keys),
                                    amplitude_seeds, len(ares.names))
        study.amplitudes = tuple(float(a) for a in amplitudes)
        study.amplitude_seeds = aseeds
        study.amplitude_metrics = {k: {name: cube[:, :, j, :, c]
                                       for c, name in enumerate(ares.names)}
                                   for j, k in enumerate(study_keys)}
    if baselines is not None:
        stage()
        grid = beyond_scenarios(scenarios, _load_baselines(baselines))
        study.beyond_scenarios = grid
        for noise, scale in (("shipped", None), ("stated", 1.0)):
            combos = list(grid)
            built = [case(build(grid[k] if scale is None else _with_noise_scale(grid[k], scale),
                                source=grid[k].name)) for k in combos]
            res = simulate_product(built, seeds)
            study.beyond[noise] = {
                k: {name: res.metrics[j * n_seeds:(j + 1) * n_seeds, c]
                    for c, name in enumerate(res.names)} for j, k in enumerate(combos)}
            for j, k in enumerate(combos):
                bad = [m for m in res.messages[j * n_seeds:(j + 1) * n_seeds] if m]
                if bad:
                    failed[f"{k[0]} + {k[1]} ({noise} noise)"] = bad
    if hardware is not None:
        stage()
        conditions = _load_hardware(hardware)
        hseeds = seeds[:hardware_seeds]
        study.hardware_seeds = hseeds
        study.hardware_scenarios = conditions
        study.hardware["none"] = {k: {name: v[:len(hseeds)] for name, v in metrics[k].items()}
                                  for k in study_keys}
        hcases = [case(build(with_hardware(scenarios[k], cond), source=cond.name))
                  for cond in conditions.values() for k in study_keys]
        hres = simulate_product(hcases, hseeds)
        n_h = len(hseeds)
        for c_i, name in enumerate(conditions):
            study.hardware[name] = {}
            for j, k in enumerate(study_keys):
                b = (c_i * len(study_keys) + j) * n_h
                study.hardware[name][k] = {mt: hres.metrics[b:b + n_h, col]
                                           for col, mt in enumerate(hres.names)}
    if physical is not None:
        stage()
        loaded = _load_physical(physical)
        _physical_study(study, loaded, seeds[:physical_seeds])
        _calibration_study(study, loaded, seeds[:physical_seeds])
    if tune_trials:
        stage()
        from smartbeam_cli.reproduce_tuned import tuned_study

        study.tuned = tuned_study(folder, baselines or folder.parent / "baselines",
                                  tune_trials, tune_seeds, base)
        study.tune_trials, study.tune_seeds = tune_trials, tune_seeds
    if with_frf:
        stage()
        from smartbeam_cli.frf import measure

        # With the shipped sensor noise: noise-free, the three inputs would measure the
        # same y and give the same response.
        study.frf = {k: measure(case(experiments[k]), points=frf_points, noise=True,
                                seed=scenarios[k].seed) for k in study_keys}
    if progress is not None:
        progress("done", n_stages, n_stages)
    return study


def _physical_study(study: Study, scenarios: dict, seeds: list, into: str = "physical"
                    ) -> None:
    """Fill the study's physical-beam part (or ``physical_calibrated``): each over ``seeds``."""
    from smartbeam_cli.experiment import simulate_experiments

    study.physical_seeds = list(seeds)
    for name, (sc, path) in scenarios.items():
        experiment = build(sc, source=str(path))
        res = simulate_experiments([experiment], seeds)
        getattr(study, f"{into}_scenarios")[name] = sc
        getattr(study, into)[name] = {mt: res.metrics[:, c] for c, mt in enumerate(res.names)}
        getattr(study, f"{into}_failed")[name] = [m for m in res.messages if m]


#: The single parameters the calibrated beam tries, each free from a quarter to 4 times
#: the paper's value.
CALIBRATION_KEYS = ("plant.beam.thickness", "plant.beam.youngs_modulus",
                    "plant.patches.*.youngs_modulus", "plant.beam.density")


def paper_modes() -> tuple[np.ndarray, np.ndarray]:
    """Frequencies (Hz) and damping ratios of the paper's identified model (its Eq. 1)."""
    from smartbeam_cli.plant import paper_beam

    lam = np.linalg.eigvals(paper_beam().A)
    lam = sorted((v for v in lam if v.imag > 0), key=abs)
    return (np.array([abs(v) / (2 * np.pi) for v in lam]),
            np.array([-v.real / abs(v) for v in lam]))


def _calibration_study(study: Study, scenarios: dict, seeds: list) -> None:
    """The paper's beam calibrated to its identified model's modes, one parameter at a time.

    The change that explains both modes best (the smallest RMS residual), to 4 digits, is
    applied to every ``model: beam`` physical scenario's beam (its design model inherits
    it), with the paper model's damping ratios, and each is run over ``seeds`` beside the
    uncalibrated. The scenarios drive the beam at its modes (4.51 and 24.6 Hz): a sine at a
    mode of the uncalibrated beam drives the calibrated one at the same mode, so that both compare a
    loop against the vibration it is meant for (at the old frequencies, off resonance,
    the calibrated beam barely moves and the loop's noise is all that is left).
    """
    from smartbeam_cli.calibrate import Free, calibrate, parse_free, with_values
    from smartbeam_cli.scenario import PlantSpec

    targets, damping = paper_modes()
    beam = PlantSpec(tau=0.01, model="beam")
    for key in CALIBRATION_KEYS:
        start = parse_free(key, beam).start
        doc = calibrate(beam, targets, [Free(key, start, start / 4, start * 4)])
        (par,) = doc["parameters"]
        res = [f["residual_percent"] for f in doc["frequencies"]]
        study.calibration.append({
            "parameter": key, "paper_value": start, "calibrated_value": par["estimate"],
            "change_percent": par["change_percent"], "at_bound": par["at_bound"],
            **{f"mode_{i + 1}_target_hz": t for i, t in enumerate(targets)},
            **{f"mode_{i + 1}_before_hz": f["before_hz"]
               for i, f in enumerate(doc["frequencies"])},
            **{f"mode_{i + 1}_after_hz": f["after_hz"]
               for i, f in enumerate(doc["frequencies"])},
            **{f"mode_{i + 1}_residual_percent": r for i, r in enumerate(res)},
            "rms_residual_percent": float(np.sqrt(np.mean(np.square(res))))})
    best = min(study.calibration, key=lambda row: row["rms_residual_percent"])
    # Applied to 4 digits, as a lab would state it (1.228 mm): the physical runs then do
    # not depend on the fit's last digits, which differ across machines by ~2e-7.
    study.calibrated_change = (best["parameter"], float(f"{best['calibrated_value']:.4g}"))
    moved = {best[f"mode_{i + 1}_before_hz"]: best[f"mode_{i + 1}_after_hz"]
             for i in range(len(targets))}
    calibrated = {}
    for name, (sc, path) in scenarios.items():
        if sc.plant.model != "beam":
            continue
        plant = with_values(sc.plant, dict([study.calibrated_change]))
        plant = plant.model_copy(update={"damping": damping.tolist()})
        drive = [_at_mode(seg, moved) for seg in sc.excitation]
        calibrated[name] = (sc.model_copy(update={"plant": plant, "excitation": drive}), path)
    _physical_study(study, calibrated, seeds, into="physical_calibrated")


def _at_mode(segment, moved: dict):
    """A sine at (within 1 % of) an uncalibrated mode moved to that mode's new frequency."""
    if segment.kind != "sine":
        return segment
    for old, new in moved.items():
        if abs(segment.frequency - old) <= 0.01 * old:
            return segment.model_copy(update={"frequency": float(f"{new:.4g}")})
    return segment


def _stages(n_seeds, noise_seeds, n_scales, amplitude_seeds, n_amplitudes, beyond, hardware,
            hardware_seeds, with_frf, frf_points, physical=False,
            physical_seeds=0, tune_trials=0, tune_seeds=0) -> list[str]:
    """The labels of :func:`run_study`'s stages, in order, each with its size."""
    out = [f"Tables 3-5: 7 cases x {n_seeds:,} realisations",
           f"noise study: 6 cases x {n_scales} noise levels x {noise_seeds:,} realisations"]
    if amplitude_seeds:
        out.append(f"amplitude study: 6 cases x {n_amplitudes} amplitudes x {n_scales} noise "
                   f"levels x {amplitude_seeds:,} realisations")
    if beyond:
        out.append(f"beyond the paper: the baselines x 2 noise levels x {n_seeds:,} "
                   "realisations")
    if hardware:
        out.append(f"real hardware: 6 cases x each condition x {hardware_seeds:,} realisations")
    if physical:
        out.append(f"physical beam: each scenario x {physical_seeds:,} realisations")
    if tune_trials:
        out.append(f"tuned: 3 loops x 2 noise levels x {tune_trials} trials x {tune_seeds} "
                   "realisations")
    if with_frf:
        out.append(f"frequency responses: 6 cases x {frf_points} frequencies (stepped sine)")
    return out


# ----------------------------------------------------------------------------- tables


def _cells():
    """(table, observer, input, metric) of every printed cell of Tables 3-5."""
    for o in OBSERVERS:
        for i in INPUTS:
            for mt in TABLE3:
                yield "table3", o, i, mt
    for o in OBSERVERS:
        for i in INPUTS:
            for mt in CLOSED_LOOP:
                yield TABLE_OF[o], o, i, mt


def tables(study: Study) -> dict[str, pd.DataFrame]:
    """``table3``, ``table4``, ``table5``: one row per printed cell.

    Columns: observer, observer_input, metric, paper (printed), smartbeam (the
    scenario's own seed), mean, ci_low, ci_high (95 % over the realisations),
    ratio = mean / paper.
    """
    from smartbeam_cli.metrics import compute_metrics

    out: dict[str, list] = {"table3": [], "table4": [], "table5": []}
    recorded = {k: compute_metrics(r) for k, r in study.recorded.items()}
    for table, o, i, mt in _cells():
        values = study.metrics[(o, i)][mt]
        ci = mean_ci(values)
        paper = printed_cell(table, o, i, mt)
        own = recorded[(o, i)][mt]
        out[table].append({"observer": OBSERVER_NAMES[o], "observer_input": i, "metric": mt,
                           "paper": paper, "smartbeam": own, "mean": ci.mean,
                           "ci_low": ci.low, "ci_high": ci.high, "realisations": ci.n,
                           "ratio": ci.mean / paper})
    # The open loop (not in the paper): the baseline every closed-loop row is judged by.
    own = recorded["open_loop"]
    for table in ("table4", "table5"):
        for mt in CLOSED_LOOP:
            ci = mean_ci(study.metrics["open_loop"][mt])
            out[table].append({"observer": "open loop (not in the paper)",
                               "observer_input": "-", "metric": mt, "paper": float("nan"),
                               "smartbeam": own[mt], "mean": ci.mean, "ci_low": ci.low,
                               "ci_high": ci.high, "realisations": ci.n, "ratio": float("nan")})
    out["attenuation"] = attenuation_rows(study)
    return {k: pd.DataFrame(v) for k, v in out.items()}


ATTENUATION = ("attenuation_db", "peak_attenuation_db", "segment_0_attenuation_db",
               "segment_1_attenuation_db")


def attenuation_rows(study: Study) -> list[dict]:
    """Per case: the attenuation metrics' means and 95 % intervals, and the fraction > 0 dB.

    At the shipped noise (the realisations of the tables) and at the paper's stated
    noise (the noise study's scale nearest 1).
    """
    scales = np.asarray(study.noise_scales)
    stated = int(np.argmin(np.abs(np.log(scales))))
    rows = []
    for o in OBSERVERS:
        for i in INPUTS:
            row = {"observer": OBSERVER_NAMES[o], "observer_input": i}
            for mt in ATTENUATION:
                if mt not in study.metrics[(o, i)]:
                    continue
                ci = mean_ci(study.metrics[(o, i)][mt])
                row |= {f"{mt}_mean": ci.mean, f"{mt}_ci_low": ci.low,
                        f"{mt}_ci_high": ci.high}
                values = study.noise_metrics[(o, i)][mt][stated]
                row[f"{mt}_at_stated_noise_mean"] = mean_ci(values).mean
            helps = study.metrics[(o, i)]["attenuation_db"] > 0
            row["fraction_positive"] = fraction(helps).value
            row["fraction_positive_at_stated_noise"] = fraction(
                study.noise_metrics[(o, i)]["attenuation_db"][stated] > 0).value
            row["stated_noise_scale"] = float(scales[stated])
            rows.append(row)
    return rows


def geometric_mean_ratio(means: dict, tables_=("table3", "table4", "table5")) -> float:
    """Closeness to the paper: ``exp(mean |ln(smartbeam / paper)|)`` over the cells.

    1 means every cell equal; 2 means a typical cell is off by a factor of 2
    (either way). ``means`` maps (table, observer, input, metric) to a value;
    ``tables_`` selects the tables whose cells count.
    """
    logs = [abs(np.log(means[c] / printed_cell(*c))) for c in _cells() if c[0] in tables_]
    return float(np.exp(np.mean(logs)))


def cell_ratio_range(row) -> tuple[float, float]:
    """Smallest and largest smartbeam / printed ratio over the cells of Tables 3-5.

    ``row`` is a row of :func:`noise_summary` (one noise scale: its ``<o>_<i>_<metric>``
    means).
    """
    ratios = [row[f"{o}_{i}_{mt}"] / printed_cell(t, o, i, mt) for t, o, i, mt in _cells()]
    return float(np.min(ratios)), float(np.max(ratios))


def beyond_table(study: Study) -> pd.DataFrame:
    """Per noise level and observer x controller: each index's mean and 95 % interval."""
    rows = []
    for noise, by_key in study.beyond.items():
        for (o, c), m in by_key.items():
            row = {"noise": noise, "observer": o, "controller": c}
            for mt in BEYOND_INDICES + BEYOND_ATTENUATION:
                ci = mean_ci(m[mt])
                row |= {f"{mt}_mean": ci.mean, f"{mt}_ci_low": ci.low, f"{mt}_ci_high": ci.high}
            row["realisations"] = len(m["output_ise"])
            rows.append(row)
    return pd.DataFrame(rows)


def beyond_wins(study: Study) -> pd.DataFrame:
    """Per noise level, other combination and index: how often the paper's one is better.

    Paired: realisation r of every combination has the same sensor noise. Better means
    a smaller index by more than 1e-9 relative; ``fraction_equal`` counts the ties within
    it (an observer's indices do not depend on the controller where its error dynamics
    do not, and the vector filter equals the fused one on sensors of one row). The
    fraction has Wilson's 95 % interval.
    """
    rows = []
    for noise, by_key in study.beyond.items():
        ours = by_key[PAPERS_COMBINATION]
        for (o, c), m in by_key.items():
            if (o, c) == PAPERS_COMBINATION:
                continue
            for mt in BEYOND_INDICES:
                a, b = np.asarray(ours[mt]), np.asarray(m[mt])
                tol = 1e-9 * np.maximum(np.abs(a), np.abs(b))
                f = fraction(a < b - tol)
                equal = float(np.mean(np.abs(a - b) <= tol))
                rows.append({"noise": noise, "observer": o, "controller": c, "metric": mt,
                             "fraction_papers_better": f.value, "ci_low": f.low,
                             "ci_high": f.high, "fraction_equal": equal,
                             "realisations": f.n,
                             "verdict": "equal" if equal == 1 else verdict(f.value)})
    return pd.DataFrame(rows)


def beyond_winners(study: Study) -> pd.DataFrame:
    """Per noise level and index: the combination with the best mean, and by how much.

    ``factor`` is the paper's combination's mean over the winner's (> 1: the winner
    is that many times better); for the attenuation, ``difference_db`` is the winner's
    minus the paper's.
    """
    table = beyond_table(study)
    rows = []
    for noise, part in table.groupby("noise", sort=False):
        ours = part[(part.observer == PAPERS_COMBINATION[0])
                    & (part.controller == PAPERS_COMBINATION[1])].iloc[0]
        for mt in BEYOND_INDICES + BEYOND_ATTENUATION:
            col = f"{mt}_mean"
            best = part.loc[part[col].idxmax() if mt in BEYOND_ATTENUATION
                            else part[col].idxmin()]
            row = {"noise": noise, "metric": mt, "observer": best.observer,
                   "controller": best.controller, "mean": best[col], "papers_mean": ours[col]}
            if mt in BEYOND_ATTENUATION:
                row["difference_db"] = best[col] - ours[col]
            else:
                row["factor"] = ours[col] / best[col]
            rows.append(row)
    return pd.DataFrame(rows)


HARDWARE_METRICS = ("output_ise", "attenuation_db", "max_abs_control", "observer_ise",
                    "saturation_fraction")


def _finite_mean(values) -> float:
    """Mean over the finite values (failed runs and not-applicable metrics are NaN)."""
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def _finite_sem(values) -> float:
    """Standard error of :func:`_finite_mean` (scipy.stats.sem; NaN below 2 values)."""
    from scipy import stats

    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    return float(stats.sem(finite)) if finite.size >= 2 else float("nan")


def hardware_table(study: Study) -> pd.DataFrame:
    """Per condition and case: each index's mean, its standard error, the paired change.

    ``attenuation_change_db`` is the mean over the realisations of the case's attenuation
    under the condition minus its attenuation without it (same noise: paired); the
    rejected fractions appear where the condition gates the fusion. Each ``<index>_mean``
    has its ``<index>_sem`` (standard error of the mean over the finite realisations):
    quantisers, limits and gating switch on the state, so these means are Monte-Carlo
    statistics that another machine's rounding moves within their standard error
    (docs/testing.md), and :mod:`smartbeam_cli.resultcheck` compares them so.
    """
    rows = []
    plain = study.hardware.get("none", {})
    for name, by_case in study.hardware.items():
        for (o, i), m in by_case.items():
            row = {"condition": name, "observer": OBSERVER_NAMES[o], "observer_input": i}
            change = m["attenuation_db"] - plain[(o, i)]["attenuation_db"]
            series = {**{mt: m[mt] for mt in HARDWARE_METRICS},
                      **{mt: m[mt] for mt in sorted(k for k in m
                                                    if k.startswith("rejected_fraction_"))}}
            for mt in HARDWARE_METRICS:
                row[f"{mt}_mean"] = _finite_mean(series[mt])
            row["attenuation_change_db"] = _finite_mean(change)
            for mt in series:
                if mt.startswith("rejected_fraction_"):
                    row[f"{mt}_mean"] = _finite_mean(series[mt])
            row["failed"] = int(np.sum(np.isnan(m["output_ise"])))
            row["realisations"] = len(m["output_ise"])
            for mt, values in series.items():
                row[f"{mt}_sem"] = _finite_sem(values)
            row["attenuation_change_db_sem"] = _finite_sem(change)
            rows.append(row)
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- claims


@dataclass(frozen=True)
class Comparison:
    """``metric`` of case ``better`` is smaller than ``worse_metric`` of case ``worse``.

    ``worse_metric`` defaults to ``metric``; the control-helps claims compare a case's
    ``output_ise`` with its own ``open_loop_output_ise``.
    """

    metric: str
    better: tuple
    worse: tuple
    worse_metric: str | None = None

    @property
    def other(self) -> str:
        """The metric of the ``worse`` side."""
        return self.worse_metric or self.metric

    def text(self) -> str:
        def name(k):
            return f"{OBSERVER_NAMES[k[0]]}/{k[1]}"
        if self.worse_metric:
            return f"{self.metric} of {name(self.better)} < its {self.worse_metric}"
        return f"{self.metric}: {name(self.better)} < {name(self.worse)}"


@dataclass(frozen=True)
class Claim:
    """A conclusion, as comparisons that must all hold.

    ``name`` is its short readable name for prose and tables; ``in_paper`` is False
    for the claims smartbeam adds (the closed loop vibrates less than the open loop),
    which the paper never tests: its tables have no open-loop row.
    """

    key: str
    statement: str
    source: str
    comparisons: tuple
    name: str = ""
    in_paper: bool = True


def _claims() -> list[Claim]:
    """The paper's conclusions (Section 5 and 6), as paired comparisons."""
    both = OBSERVERS
    singles = ("sensor_I", "sensor_II")

    def over(metrics, better, worse):
        return tuple(Comparison(mt, b, w) for mt in metrics for b, w in zip(better, worse,
                                                                             strict=True))
    return [
        Claim("sensor_order_estimation", "Both observers estimate better from sensor I than "
              "from the noisier sensor II (observer ISE)", "Section 5, Table 3",
              over(("observer_ise",), [(o, "sensor_I") for o in both],
                   [(o, "sensor_II") for o in both]), "sensor I estimates better"),
        Claim("fusion_estimation", "Both observers estimate better from the fused data than "
              "from either sensor alone (observer ISE)", "Section 5, Table 3",
              over(("observer_ise",), [(o, "fused") for o in both for _ in singles],
                   [(o, s) for o in both for s in singles]), "fusion estimates better"),
        Claim("sensor_order_suppression", "The closed loop suppresses vibration better with "
              "sensor I than with sensor II (output ISE and peak output), both observers",
              "Section 5, Tables 4-5",
              over(("output_ise", "max_abs_output"), [(o, "sensor_I") for o in both],
                   [(o, "sensor_II") for o in both]), "sensor I suppresses better"),
        Claim("fusion_suppression", "The closed loop suppresses vibration better with the "
              "fused data than with either sensor alone (output ISE and peak output), both "
              "observers", "Section 5, Tables 4-5, Conclusions",
              over(("output_ise", "max_abs_output"), [(o, "fused") for o in both for _ in
                                                      singles],
                   [(o, s) for o in both for s in singles]), "fusion suppresses better"),
        Claim("fusion_effort", "The fused data needs less peak control effort than either "
              "sensor alone, both observers", "Section 5, Tables 4-5",
              over(("max_abs_control",), [(o, "fused") for o in both for _ in singles],
                   [(o, s) for o in both for s in singles]), "fusion needs less effort"),
        Claim("hosm_suppression", "The HOSM observer gives better vibration suppression "
              "than the conventional observer (output ISE and peak output), every observer "
              "input", "Section 5, Tables 4 vs 5, Conclusions",
              over(("output_ise", "max_abs_output"), [("hosm", i) for i in INPUTS],
                   [("luenberger", i) for i in INPUTS]), "HOSM suppresses better"),
        *(Claim(f"control_helps_{o}_{i}", f"With the {OBSERVER_NAMES[o]} observer on "
                f"{i.replace('_', ' ')}, the closed loop vibrates less than the open loop "
                "(output ISE)", "not in the paper (its tables have no open-loop row)",
                (Comparison("output_ise", (o, i), (o, i), "open_loop_output_ise"),),
                f"{OBSERVER_NAMES[o]}/{i.replace('_', ' ')} beats the open loop",
                in_paper=False)
          for o in OBSERVERS for i in INPUTS),
    ]


CLAIMS = _claims()
#: The paper's own claims (those it states and its tables can test).
PAPER_CLAIMS = tuple(c for c in CLAIMS if c.in_paper)


def verdict(held_fraction: float) -> str:
    """``holds`` (>= 95 % of realisations), ``fails`` (<= 5 %), else ``mixed``."""
    if held_fraction >= 0.95:
        return "holds"
    if held_fraction <= 0.05:
        return "fails"
    return "mixed"


def _table_of(metric: str, key: tuple) -> str:
    return "table3" if metric in TABLE3 else TABLE_OF[key[0]]


def evaluate_claims(metrics: dict, claims=CLAIMS) -> list[dict]:
    """Fraction of realisations in which each claim (all its comparisons) holds.

    ``metrics`` maps case keys to {metric: ndarray over realisations}; realisation
    ``r`` of every case shares its noise seed, so comparisons are paired.
    """
    out = []
    for claim in claims:
        parts, every = [], None
        for cmp in claim.comparisons:
            a, b = metrics[cmp.better][cmp.metric], metrics[cmp.worse][cmp.other]
            held = np.asarray(a < b)
            every = held if every is None else every & held
            paper_holds = None if cmp.worse_metric else bool(
                printed_cell(_table_of(cmp.metric, cmp.better), *cmp.better, cmp.metric)
                < printed_cell(_table_of(cmp.metric, cmp.worse), *cmp.worse, cmp.metric))
            f = fraction(held)
            parts.append({"comparison": cmp.text(), "fraction": f.value, "low": f.low,
                          "high": f.high, "n": f.n, "paper": paper_holds})
        f = fraction(every)
        out.append({"key": claim.key, "name": claim.name, "in_paper": claim.in_paper,
                    "statement": claim.statement, "source": claim.source,
                    "fraction": f.value, "low": f.low, "high": f.high, "n": f.n,
                    "verdict": verdict(f.value), "comparisons": parts})
    return out


# ----------------------------------------------------------------------------- noise study


def noise_summary(study: Study) -> pd.DataFrame:
    """Per noise scale: closeness to the paper and each claim's fraction."""
    rows = []
    for s_i, scale in enumerate(study.noise_scales):
        at = {k: {name: v[s_i] for name, v in m.items()} for k, m in study.noise_metrics.items()}
        means = {c: float(np.nanmean(at[(c[1], c[2])][c[3]])) for c in _cells()}
        row = {"scale": scale, "variance_sensor_I": scale * paper_values()["sensor_variances"][0],
               "variance_sensor_II": scale * paper_values()["sensor_variances"][1],
               "geometric_mean_ratio": geometric_mean_ratio(means),
               "geometric_mean_ratio_table3": geometric_mean_ratio(means, ("table3",)),
               "geometric_mean_ratio_closed_loop": geometric_mean_ratio(means,
                                                                        ("table4", "table5"))}
        for c in evaluate_claims(at):
            row[f"claim_{c['key']}"] = c["fraction"]
        for o in OBSERVERS:
            for i in INPUTS:
                for mt in CLOSED_LOOP + TABLE3:
                    row[f"{o}_{i}_{mt}"] = means.get((_table_of(mt, (o, i)), o, i, mt))
        rows.append(row)
    return pd.DataFrame(rows)


def amplitude_summary(study: Study) -> pd.DataFrame:
    """Per (amplitude, noise scale): each case's mean attenuation and each claim's fraction."""
    rows = []
    for a_i, amp in enumerate(study.amplitudes):
        for s_i, scale in enumerate(study.noise_scales):
            at = {k: {name: v[a_i, s_i] for name, v in m.items()}
                  for k, m in study.amplitude_metrics.items()}
            row = {"amplitude": amp, "scale": scale}
            for (o, i), m in at.items():
                row[f"{o}_{i}_attenuation_db"] = float(np.nanmean(m["attenuation_db"]))
            for c in evaluate_claims(at):
                row[f"claim_{c['key']}"] = c["fraction"]
            rows.append(row)
    return pd.DataFrame(rows)


def best_scale(summary: pd.DataFrame) -> float:
    """The scale whose tables are closest to the paper's (smallest geometric-mean ratio)."""
    return float(summary.scale[summary.geometric_mean_ratio.idxmin()])


def holding_ranges(summary: pd.DataFrame, claim_key: str) -> list[tuple[float, float]]:
    """Runs of consecutive study scales at which the claim holds (>= 95 %), as (first, last)."""
    runs: list[tuple[float, float]] = []
    start = None
    scales = summary.scale.to_list()
    held = (summary[f"claim_{claim_key}"] >= 0.95).to_list()
    for i, ok in enumerate(held + [False]):
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            runs.append((float(scales[start]), float(scales[i - 1])))
            start = None
    return runs


def shipped_scale(study: Study) -> float:
    """Noise scale of the shipped scenarios, relative to the paper's stated covariances."""
    stated = paper_values()["sensor_variances"]
    scales = {round(s.variance / v, 12) for k, sc in study.scenarios.items() if k != "open_loop"
              for s, v in zip(sc.sensors, stated, strict=True)}
    if len(scales) != 1:
        raise ScenarioError(f"the six scenarios do not share one noise scale: {sorted(scales)}",
                            source="reproduce")
    return scales.pop()


__all__ = ["AMPLITUDES", "BEYOND_CONTROLLERS", "BEYOND_OBSERVERS", "CLAIMS", "PAPER_CLAIMS",
           "Study", "amplitude_summary", "attenuation_rows", "best_scale", "beyond_scenarios",
           "beyond_table", "beyond_winners", "beyond_wins", "evaluate_claims",
           "geometric_mean_ratio", "holding_ranges", "noise_summary", "run_study",
           "shipped_scale", "tables", "verdict"]


def calibration_table(study: Study) -> pd.DataFrame:
    """One row per single parameter fitted to the paper's identified modes."""
    return pd.DataFrame(study.calibration)


def physical_table(study: Study, which: str = "physical") -> pd.DataFrame:
    """Per physical-beam scenario: its plant and design model, and the loop's outcome.

    Medians over the realisations (robust where some diverge), the 10th percentile of
    the attenuation, the share of realisations worse than the open loop and the share
    that failed: diverged (a state or estimate beyond ``plant.state_bound``, by default
    :func:`smartbeam_cli.baseline.divergence_bound`), or a signal non-finite. A failed
    realisation is worse than the open loop; it enters no median.
    """
    rows = []
    failed = getattr(study, f"{which}_failed")
    for name, m in getattr(study, which).items():
        sc = getattr(study, f"{which}_scenarios")[name]
        p, dm = sc.plant, sc.design_model
        att = m["attenuation_db"]
        n = len(att)
        rows.append({
            "scenario": name, "observer": sc.observer.kind, "controller": sc.controller.kind,
            "plant": f"{p.model}" + (f", {p.modes} modes" if p.model == "beam" else ""),
            "design_model": ("the nominal plant" if p.model == "beam" and p.uncertainty
                             else "the plant") if dm is None else (
                "the paper's printed model" if dm.model == "matrices" else
                f"beam, {dm.modes if 'modes' in dm.model_fields_set else p.modes} modes"),
            "uncertain": p.model == "beam" and p.uncertainty is not None,
            "attenuation_db_median": float(np.nanmedian(att)) if np.isfinite(att).any()
            else np.nan,
            "attenuation_db_p10": float(np.nanpercentile(att, 10)) if np.isfinite(att).any()
            else np.nan,
            "fraction_worse_than_open_loop": float(np.mean((att < 0)
                                                           | np.isnan(m["output_ise"]))),
            "fraction_failed": len(failed.get(name, [])) / n if n else np.nan,
            "max_abs_control_median": float(np.nanmedian(m["max_abs_control"]))
            if np.isfinite(m["max_abs_control"]).any() else np.nan,
        })
    return pd.DataFrame(rows)
