"""The "Tuned" study of ``smartbeam reproduce``: the best each method can do, by tune.

Is there any choice of the paper's gains for which its control helps, and how close does
it come to the best linear controller? :func:`tuned_study` tunes three loops on the fused
input, each at the shipped and at the paper's stated sensor noise, with the same budget
(Optuna's TPE through :mod:`smartbeam_cli.tuning`): the HOSM observer + DSMC and the
conventional (pole-placement) observer + DSMC over the paper's design parameters, and the
LQG (Kalman filter + LQR) over its two weights. Each maximises the mean attenuation of the
output ISE over the search realisations, subject to :data:`CONSTRAINT` (the peak control
a piezo patch's amplifier can give, stated here, not the paper's); the best is then
re-evaluated on fresh realisations, beside the scenario's own values on the same ones.

This module may import :mod:`smartbeam_cli.tuning`, :mod:`smartbeam_cli.sweep` and
:mod:`smartbeam_cli.stats`; :mod:`smartbeam_cli.reproduce` calls it, and
:mod:`smartbeam_cli.report` writes its table.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

#: Peak control, V, that the tuned loops may not exceed in 95 % of the realisations:
#: 2.8x the paper's own HOSM + DSMC on fused data (1.80 V at seed 1), within the +-10 V of
#: a typical piezo amplifier's input. A bound is needed: without one, more gain always
#: looks better in simulation, whatever the amplifier.
PEAK_CONTROL = 5.0
OBJECTIVE = "attenuation_db:max"
CONSTRAINT = f"q95(max_abs_control) <= {PEAK_CONTROL:g}"

#: The loops tuned: scenario (a paper case or a baseline) and the ranges searched. The DSMC's
#: switching vector c stays the paper's (it fixes the sliding surface the design is of).
CASES = {
    "HOSM + DSMC": ("paper", "hosm_fused.yaml", (
        "observer.lam=1:300:log", "observer.W=0.2:50:log", "observer.A22s=-0.9:0.9",
        "controller.q_tau=1e-4:0.3:log", "controller.eps_tau=1e-6:0.03:log")),
    "conventional + DSMC": ("paper", "conventional_fused.yaml", (
        "observer.poles.0=-0.95:0.95", "observer.poles.1=-0.95:0.95",
        "observer.poles.2=-0.95:0.95", "observer.poles.3=-0.95:0.95",
        "controller.q_tau=1e-4:0.3:log", "controller.eps_tau=1e-6:0.03:log")),
    "LQG": ("baselines", "lqg_fused.yaml", (
        "controller.r=1e-8:1e-1:log", "observer.process_variance=1e-4:1e2:log")),
}
#: The sensor noise of each level, as overrides (shipped: the scenario files' own).
#: tuned_values of a study with no feasible trial.
NONE = "none"
NOISES = {"shipped": (), "stated": ("sensors.0.variance=0.01", "sensors.1.variance=0.05")}


def _validated(plan, params: dict) -> dict:
    """The candidate on the validation realisations.

    Its attenuation (mean, 95 % interval), the share of realisations in which it is
    positive, and the 95th percentile of the peak control.
    """
    from smartbeam_cli.stats import mean_ci
    from smartbeam_cli.tuning import validation_runs

    table = validation_runs(plan, params)
    if (table.status != "ok").any():
        return {"mean": np.nan, "ci_low": np.nan, "ci_high": np.nan, "helps": np.nan,
                "q95_peak": np.nan}
    att = table["attenuation_db"].to_numpy(float)
    ci = mean_ci(att)
    return {"mean": ci.mean, "ci_low": ci.low, "ci_high": ci.high,
            "helps": float(np.mean(att > 0)),
            "q95_peak": float(np.quantile(table["max_abs_control"].to_numpy(float), 0.95))}


def tuned_study(paper: Path, baselines: Path, trials: int, seeds: int,
                seed: int | None = None) -> pd.DataFrame:
    """Tune every loop of :data:`CASES` at every noise of :data:`NOISES`.

    Parameters
    ----------
    paper, baselines : Path
        The folders of the paper's cases and of the baselines (``scenarios/paper``,
        ``scenarios/baselines``).
    trials : int
        Trials of each study (the same budget for every loop).
    seeds : int
        Search realisations per trial; the validation takes 4x as many, fresh.
    seed : int, optional
        Base seed of the realisations (default: each scenario's own).

    Returns
    -------
    DataFrame
        One row per loop and noise: the tuned values, the search's best, and on the
        validation realisations the tuned and the scenario's own attenuation (dB, mean
        and 95 % interval), the share in which the control helps, the peak control.
    """
    import optuna

    from smartbeam_cli.tuning import plan_tune, run_study

    rows = []
    folders = {"paper": paper, "baselines": baselines}
    for name, (kind, file, params) in CASES.items():
        for noise, overrides in NOISES.items():
            plan = plan_tune(folders[kind] / file, params, [OBJECTIVE], "mean", [CONSTRAINT],
                             overrides, n_seeds=seeds, seed=seed)
            outcome = run_study(plan, optuna.storages.InMemoryStorage(), "tuned", trials,
                                "tpe", int(plan.seeds[0] % 2**32))
            done = outcome.trials[outcome.trials.state == "COMPLETE"]
            row = {"loop": name, "noise": noise, "trials": len(outcome.trials),
                   "feasible": int(outcome.trials.feasible.sum()),
                   # The search's reach, bound or not: its least peak, its best attenuation.
                   "least_q95_peak": done[f"constraint: {CONSTRAINT}"].min(),
                   "unbounded_search_mean": done["mean_attenuation_db"].max()}
            own = _validated(plan, {})
            row.update({f"own_{k}": v for k, v in own.items()})
            if outcome.best:
                best = outcome.best[0]
                row["tuned_values"] = json.dumps(best["params"], sort_keys=True)
                row["search_mean"] = best["search"]["attenuation_db"]
                row.update({f"tuned_{k}": v for k, v in _validated(plan, best["params"]).items()})
            else:  # no feasible trial
                row.update({"tuned_values": NONE, "search_mean": np.nan},
                           **{f"tuned_{k}": np.nan for k in own})
            rows.append(row)
    table = pd.DataFrame(rows)
    for noise in NOISES:  # how far below the tuned LQG, dB (validated means)
        lqg = table[(table.loop == "LQG") & (table.noise == noise)].tuned_mean.iloc[0]
        at = table.noise == noise
        table.loc[at, "below_lqg_db"] = lqg - table.loc[at, "tuned_mean"]
    return table
