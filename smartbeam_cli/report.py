"""REPORT.md of a reproduction, and the whole folder: every verdict and number computed.

It may touch only the folder :func:`write_reproduction` is given.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from smartbeam_cli import __version__
from smartbeam_cli._json import from_complex_list
from smartbeam_cli.paper import paper_values
from smartbeam_cli.reproduce import (
    BEYOND_ATTENUATION,
    BEYOND_INDICES,
    CLAIMS,
    INPUTS,
    OBSERVER_NAMES,
    OBSERVERS,
    PAPER_CLAIMS,
    PAPERS_COMBINATION,
    Study,
    amplitude_summary,
    attenuation_rows,
    best_scale,
    beyond_table,
    beyond_winners,
    beyond_wins,
    calibration_table,
    cell_ratio_range,
    evaluate_claims,
    hardware_table,
    holding_ranges,
    noise_summary,
    physical_table,
    shipped_scale,
    tables,
)
from smartbeam_cli.reproduce_tuned import CASES, CONSTRAINT, NONE, PEAK_CONTROL
from smartbeam_cli.stats import mean_ci

#: What smartbeam assumes where the paper is silent (docs/paper-notes.md has the reasoning).
ASSUMPTIONS = (
    "Disturbance amplitude 0.4 V for both segments (the paper gives none): the largest round "
    "value for which lambda = 14, W = 4 satisfy Eq. 11 at 30.4 Hz (bound 0.465 V).",
    "Each excitation segment starts at phase 0; the 5.5 Hz segment runs 0-5 s, the 30.4 Hz "
    "segment 5-10 s.",
    "Indices are sums over the 1000 samples (Table 3's IAE/ISE pairs imply N of about 1000), "
    "not integrals; Table 3 compares C xhat with the true output C x.",
    "Sensor noise variances in the shipped scenarios: 10^-3.5 x the stated 0.01 and 0.05 V^2 "
    "(ratio 1:5 kept), the scale the noise study finds closest to the printed tables; the "
    "stated values themselves give a noise-dominated closed loop (see Noise level).",
    "Measurement noise is white Gaussian, independent between sensors, drawn with "
    "numpy.random.default_rng(seed); realisation r of every case shares its seed (paired "
    "comparisons).",
    "HOSM observer: Eqs. 5-8 applied to the discrete model (Phi_tau, E_tau, C) with "
    "A22s = 0.05 (reproduces the printed G_l), current form, implicit super-twisting step.",
    "Conventional observer: prediction-form Luenberger observer, poles 0.3, 0.8, -0.3, -0.8.",
    "Controller: Gao's reaching law with the printed c, q tau, eps tau; no disturbance "
    "feed-forward (the printed coefficient 0.0634 is not reproduced, see below).",
    "Fusion: minimum-variance weights (Eq. 14); the printed Eq. 13 starts from the wrong "
    "sensor.",
)


def _fmt(v: float) -> str:
    if v is None or not np.isfinite(v):
        return "-"
    return f"{v:.4g}"


def _pct(f: float) -> str:
    return f"{100 * f:.1f} %"


def _table_md(df: pd.DataFrame) -> list[str]:
    lines = ["| observer | input | index | paper | smartbeam (seed) | mean [95 % CI] | "
             "mean / paper |", "|---|---|---|---:|---:|---:|---:|"]
    for r in df.itertuples():
        lines.append(f"| {r.observer} | {r.observer_input} | {r.metric} | {_fmt(r.paper)} | "
                     f"{_fmt(r.smartbeam)} | {_fmt(r.mean)} [{_fmt(r.ci_low)}, "
                     f"{_fmt(r.ci_high)}] | {_fmt(r.ratio)} |")
    return lines


def _design_checks(study: Study) -> list[str]:
    """Printed design values against smartbeam's derivation, at the printed precision."""
    from smartbeam_cli.experiment import describe

    paper = paper_values()
    hosm = describe(study.experiments[("hosm", "fused")])
    conv = describe(study.experiments[("luenberger", "fused")])
    derived = {
        "Phi_tau_first_column": [row[0] for row in hosm["plant"]["Phi_tau"]],
        "Gamma_tau": hosm["plant"]["Gamma_tau"],
        "E_tau": hosm["plant"]["E_tau"],
        "Ke": conv["observer"]["Ke"],
        "G_l": hosm["observer"]["Gl"],
        # The paper prints C E_tau times Eq. 8's G_n (docs/paper-notes.md).
        "G_n": list(np.asarray(hosm["observer"]["Gn"]) * hosm["observer"]["C_E_tau"]),
    }
    lines = ["| printed quantity | element | printed | derived | within printed precision |",
             "|---|---:|---:|---:|---|"]
    for name, values in derived.items():
        entry = paper[name]
        tol = np.broadcast_to(entry["abs_tol"], (len(values),))
        for i, (p, d) in enumerate(zip(entry["value"], values, strict=True)):
            ok = abs(p - d) <= tol[i] * 1.0000001
            lines.append(f"| {name} | {i + 1} | {p:.6g} | {d:.6g} | "
                         f"{'yes' if ok else '**no**'} |")
    d_gain = hosm["controller"]["feedforward_gain"]
    printed = paper["controller"]["printed_law"]["d_coefficient"]
    ok = abs(abs(d_gain) - printed) < 5e-5
    lines.append(f"| control law d coefficient | - | {printed:g} | {abs(d_gain):.6g} "
                 f"(= abs(c E_tau / c Gamma_tau)) | {'yes' if ok else '**no**'} |")
    return lines


def _case(o: str, i: str) -> str:
    return f"{OBSERVER_NAMES[o]}/{i.replace('_', ' ')}"


def _db(v: float) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:+.1f} dB"


def _summary(study: Study, claims: list[dict], summary: pd.DataFrame, amp) -> list[str]:
    """A few lines: what reproduces, what does not, whether the control helps, the baselines."""
    paper = [c for c in claims if c["in_paper"]]
    held = [c["name"] for c in paper if c["verdict"] == "holds"]
    not_held = [f"{c['name']} ({c['verdict']}, {_pct(c['fraction'])})" for c in paper
                if c["verdict"] != "holds"]
    rows = {(r["observer"], r["observer_input"]): r for r in attenuation_rows(study)}
    helps = [f"{o}/{i.replace('_', ' ')} {_db(r['attenuation_db_mean'])}"
             for (o, i), r in rows.items() if r["attenuation_db_mean"] > 0]
    stated = [f"{o}/{i.replace('_', ' ')} {_db(r['attenuation_db_at_stated_noise_mean'])}"
              for (o, i), r in rows.items() if r["attenuation_db_at_stated_noise_mean"] > 0]
    best = summary.loc[summary.geometric_mean_ratio.idxmin()]
    low, high = cell_ratio_range(best)
    lines = [
        f"- **Reproduces** (at the shipped noise, {len(study.seeds)} realisations): "
        f"{len(held)} of the paper's {len(paper)} claims hold: {', '.join(held) or 'none'}. "
        f"The tables' numbers do not reproduce: even at the noise level that fits them best "
        f"({best.scale:.3g} x the paper's stated variances), a typical cell is "
        f"{best.geometric_mean_ratio:.2g} times off the printed one (geometric mean of "
        f"the ratios, either way), and the cells range from "
        f"{low:.2g} to {high:.2g} times the printed values.",
        f"- **Does not reproduce**: {'; '.join(not_held) or 'nothing'}.",
        f"- **Does the control help?** At the shipped noise {len(helps)} of the 6 closed loops "
        f"vibrate less than the open loop (mean output-ISE attenuation): "
        f"{', '.join(helps) or 'none'}; the others amplify.",
        f"- At the paper's **stated** noise (0.01 / 0.05 V^2) {len(stated)} of 6 help"
        + (f": {', '.join(stated)}." if stated else ": every closed loop vibrates more than "
           "the open loop."),
    ]
    if study.beyond:
        best = beyond_winners(study).set_index(["noise", "metric"])
        wins = beyond_wins(study).set_index(["noise", "observer", "controller", "metric"])
        out_w, obs_w = best.loc[("shipped", "output_ise")], best.loc[("shipped", "observer_ise")]
        vs_kalman = wins.loc[("shipped", "Kalman", "DSMC", "output_ise"),
                             "fraction_papers_better"]
        lines.append(
            f"- **Beyond the paper** (shipped noise): the lowest output ISE is "
            f"{out_w.observer} + {out_w.controller}'s ({out_w.factor:.3g}x below HOSM + DSMC), "
            f"the best estimate the {obs_w.observer} filter's ({obs_w.factor:.3g}x lower "
            f"observer ISE than the HOSM observer's); with the DSMC, the HOSM observer beats "
            f"the Kalman filter on output ISE in {_pct(vs_kalman)} of the realisations.")
    if study.tuned is not None:
        lines.append(_tuned_summary(study))
    if study.hardware:
        hw = hardware_table(study)
        ours = hw[(hw.observer == "HOSM") & (hw.observer_input == "fused")
                  & (hw.condition != "none")].set_index("condition")
        worst = ours.attenuation_change_db.idxmin()
        parts = [f"the worst condition for HOSM/fused is {worst} "
                 f"({ours.attenuation_change_db[worst]:+.1f} dB of attenuation)"]
        if {"faults", "faults_gated"} <= set(ours.index):
            parts.append(f"gating turns the two faults' {_db(ours.attenuation_db_mean['faults'])}"
                         f" into {_db(ours.attenuation_db_mean['faults_gated'])}")
        lines.append(f"- **Real hardware** ({len(study.hardware_seeds)} realisations): "
                     + "; ".join(parts) + ".")
    if amp is not None:
        together = _together(amp)
        lines.append(f"- Over drive amplitude x noise ({len(amp)} points): the paper's claims "
                     f"and a positive HOSM/fused attenuation hold together at "
                     f"{_region(together)}.")
    return lines


def _together(amp: pd.DataFrame) -> pd.DataFrame:
    """Amplitude-study points where every paper claim holds and HOSM/fused attenuates."""
    ok = amp.hosm_fused_attenuation_db > 0
    for c in PAPER_CLAIMS:
        ok &= amp[f"claim_{c.key}"] >= 0.95
    return amp[ok]


def _region(points: pd.DataFrame) -> str:
    """The amplitudes and noise scales of a set of amplitude-study points, in words."""
    if points.empty:
        return "no point of the study"
    return (f"{len(points)} points, amplitudes {points.amplitude.min():.3g} to "
            f"{points.amplitude.max():.3g} V and noise scales {points.scale.min():.3g} to "
            f"{points.scale.max():.3g}")


def report(study: Study, tables: dict[str, pd.DataFrame], summary: pd.DataFrame,
           command: str, amp: pd.DataFrame | None = None) -> str:
    """The text of REPORT.md."""
    claims = evaluate_claims(study.metrics)
    shipped = shipped_scale(study)
    chosen = best_scale(summary)
    at = summary.set_index("scale")
    g_ship = at.geometric_mean_ratio.iloc[int(np.argmin(np.abs(np.log(at.index / shipped))))]
    best3 = float(summary.scale[summary.geometric_mean_ratio_table3.idxmin()])
    best45 = float(summary.scale[summary.geometric_mean_ratio_closed_loop.idxmin()])
    stated = paper_values()["sensor_variances"]
    paper_row = summary.iloc[int(np.argmin(np.abs(np.log(summary.scale))))]

    out = [
        "# Reproduction of the paper's Tables 3-5 and claims",
        "",
        f"Generated by `{command}` (smartbeam {__version__}); do not edit by hand. "
        f"{len(study.seeds)} noise realisations per case (seeds from "
        f"`numpy.random.SeedSequence`), {len(study.noise_seeds)} per point of the noise study. "
        "Derived-versus-printed details and the reasoning behind each assumption: "
        "[docs/paper-notes.md](../../docs/paper-notes.md).",
        "",
        *_summary(study, claims, summary, amp),
        "",
        "## Claims",
        "",
        f"At the shipped noise level (variances {shipped * stated[0]:.4g} and "
        f"{shipped * stated[1]:.4g} V^2, i.e. {shipped:.4g} x the paper's stated "
        f"{stated[0]} and {stated[1]} V^2). A claim *holds* if it is true in at least 95 % of "
        "the realisations, *fails* if in at most 5 %, else it is *mixed*; the interval is "
        "Wilson's 95 % interval for the fraction.",
        "",
        "| claim | paper's source | true in the paper's own tables | verdict | realisations "
        "where it holds [95 % CI] | noise scales where it holds |",
        "|---|---|---|---|---|---|",
    ]
    for c in claims:
        runs = holding_ranges(summary, c["key"])
        where = ", ".join(f"{a:.3g}" if a == b else f"{a:.3g} to {b:.3g}" for a, b in runs)
        where = (where + _gaps(summary, c["key"], runs)) or "none of the study's"
        if c["in_paper"]:
            own = "yes" if all(p["paper"] for p in c["comparisons"]) else "**no**"
        else:
            own = "not tested"
        out.append(f"| {c['statement']} | {c['source']} | {own} | "
                   f"**{c['verdict']}** | {_pct(c['fraction'])} of {c['n']} "
                   f"[{_pct(c['low'])}, {_pct(c['high'])}] | {where} |")
    out += ["", "Each comparison on its own (fraction of realisations in which it is true):", ""]
    for c in claims:
        out.append(f"- {c['statement']}:")
        for p in c["comparisons"]:
            out.append(f"  - {p['comparison']}: {_pct(p['fraction'])}"
                       + (" (false in the paper's own tables)" if p["paper"] is False else ""))
    out += [
        "",
        "At the paper's stated covariances (scale 1) the claims hold in: "
        + "; ".join(f"{c.name} {_pct(paper_row[f'claim_{c.key}'])}" for c in CLAIMS) + ".",
        "",
        *_attenuation_section(study),
        *(_beyond_section(study) if study.beyond else []),
        *(_tuned_section(study) if study.tuned is not None else []),
        *(_hardware_section(study) if study.hardware else []),
        *(_physical_section(study) if study.physical else []),
        *(_calibration_section(study) if study.calibration else []),
        *(_amplitude_section(study, amp) if amp is not None else []),
        *(_frf_section(study) if study.frf else []),
        "## Noise level",
        "",
        "The paper states sensor noise variances of 0.01 and 0.05 V^2 but prints closed-loop "
        "outputs of about 0.01-0.04 V. The study scales both variances together (keeping "
        f"their 1:5 ratio) over {len(summary)} values from {summary.scale.min():.3g} to "
        f"{summary.scale.max():.3g} and measures the closeness to the printed tables as the "
        "geometric-mean ratio exp(mean |ln(smartbeam mean / printed)|) over the cells "
        "(1 = identical, 2 = a typical cell off by a factor of 2).",
        "",
        f"- Closest over all 36 cells: scale **{chosen:.4g}** (geometric-mean ratio "
        f"{summary.geometric_mean_ratio.min():.3g}).",
        f"- Table 3 alone is closest at scale {best3:.4g} (ratio "
        f"{summary.geometric_mean_ratio_table3.min():.3g}); Tables 4-5 alone at scale "
        f"{best45:.4g} (ratio {summary.geometric_mean_ratio_closed_loop.min():.3g}). No single "
        f"noise level reproduces both: they are {best3 / best45:,.0f}x apart, so the paper's "
        "observer and closed-loop tables cannot come from the same noise as described.",
        f"- At the paper's stated covariances (scale 1) the ratio is "
        f"{paper_row.geometric_mean_ratio:.3g} (Table 3: "
        f"{paper_row.geometric_mean_ratio_table3:.3g}, Tables 4-5: "
        f"{paper_row.geometric_mean_ratio_closed_loop:.3g}).",
        f"- The shipped scenarios use scale {shipped:.4g} (ratio {g_ship:.3g})"
        + (", the study's choice." if np.isclose(shipped, chosen, rtol=1e-6) else
           f"; the study now chooses {chosen:.4g}: update scenarios/paper/*.yaml."),
        "",
        "![noise study](fig_noise_study.png)",
        "",
        "## Tables",
        "",
        "smartbeam (seed) is the run at each scenario's own seed; mean and interval are over "
        "the realisations.",
        "",
    ]
    titles = {"table3": "Table 3: observer output estimation",
              "table4": "Table 4: closed loop, HOSM observer",
              "table5": "Table 5: closed loop, conventional observer"}
    for name, df in tables.items():
        if name in titles:
            out += [f"### {titles[name]}", "", *_table_md(df), ""]
    key = ("hosm", "fused")
    err = mean_ci(study.metrics[key]["disturbance_estimate_rms_error"])
    amplitude = max(abs(seg.amplitude) for seg in study.scenarios[key].excitation)
    by_scale = np.nanmean(study.noise_metrics[key]["disturbance_estimate_rms_error"], axis=1)
    hosm = study.experiments[key].loop.observer
    gain = hosm.tau / abs(hosm.CE)
    out += ["## Disturbance estimate (not in the paper)", "",
            f"The HOSM observer's estimate dhat (fused input) has an RMS error of "
            f"{_fmt(err.mean)} V [{_fmt(err.low)}, {_fmt(err.high)}] at the shipped noise, "
            f"against a drive amplitude of {amplitude:g} V; over the noise study it goes from "
            f"{_fmt(by_scale[0])} V at scale {study.noise_scales[0]:.3g} to "
            f"{_fmt(by_scale[-1])} V at scale {study.noise_scales[-1]:.3g}. dhat = tau z / "
            f"(C E_tau) amplifies the super-twisting integral z by tau / |C E_tau| = {gain:.3g}: "
            f"once the measurement noise exceeds the dead zone tau^2 W = "
            f"{hosm.tau ** 2 * hosm.W:.3g} V of the implicit step, z moves by up to tau W = "
            f"{hosm.tau * hosm.W:.3g} every sample, i.e. dhat by {gain * hosm.tau * hosm.W:.3g} V.",
            "", "![disturbance estimate](fig_disturbance_estimate.png)", ""]
    out += ["## Figures", "", "Every figure is also written as SVG.", "",
            "### Fig. 2: open loop", "", "![open loop](fig2_open_loop.png)", "",
            "### Fig. 3: closed-loop output, open loop in grey", "",
            _drift(study), "",
            "![closed-loop output](fig3_closed_loop_output.png)", "",
            "### Fig. 4: controller effort", "",
            "![controller effort](fig4_control_effort.png)", "",
            "### Output ISE over the realisations", "",
            "![output ISE over realisations](fig_output_ise_boxplot.png)", "",
            "## Printed values checked against the derivation", "", *_design_checks(study), "",
            "Misprints that are not numbers in a table (Eq. 13, the printed control law's "
            "missing (c Gamma)^-1 and sign) are described in docs/paper-notes.md.", "",
            "## Assumptions where the paper is silent", ""]
    out += [f"- {a}" for a in ASSUMPTIONS]
    if study.failed:
        out += ["", "## Failed runs", ""]
        for k, msgs in study.failed.items():
            name = k if isinstance(k, str) else f"{OBSERVER_NAMES[k[0]]}/{k[1]}"
            out.append(f"- {name}: {len(msgs)} runs, e.g. {msgs[0]}")
    return "\n".join(out) + "\n"


def _interval(row, prefix: str) -> str:
    return (f"{_db(row[f'{prefix}_mean'])} [{row[f'{prefix}_ci_low']:+.1f}, "
            f"{row[f'{prefix}_ci_high']:+.1f}]")


def _tuned_summary(study: Study) -> str:
    """The summary's line: does any tuning of the paper's method help, how far from LQG."""
    t = study.tuned.set_index(["loop", "noise"])
    parts = []
    for noise in ("shipped", "stated"):
        hosm, lqg = t.loc[("HOSM + DSMC", noise)], t.loc[("LQG", noise)]
        if hosm.tuned_values != NONE:
            parts.append(f"at the {noise} noise the best HOSM + DSMC found attenuates "
                         f"{_db(hosm.tuned_mean)} (helps in {_pct(hosm.tuned_helps)} of the "
                         f"realisations), {hosm.below_lqg_db:.1f} dB short of the tuned LQG's "
                         f"{_db(lqg.tuned_mean)}")
        else:
            reach = ("and none of them helps, bound or not" if hosm.unbounded_search_mean <= 0
                     else "though some help beyond it")
            parts.append(f"at the {noise} noise no HOSM + DSMC tried keeps the peak control "
                         f"within {PEAK_CONTROL:g} V, {reach} (best "
                         f"{_db(hosm.unbounded_search_mean)}; the tuned LQG: "
                         f"{_db(lqg.tuned_mean)})")
    return (f"- **Tuned** ({study.tune_trials} trials a loop, {study.tune_seeds} "
            "realisations, validated on fresh ones): " + "; ".join(parts) + ".")


def _tuned_section(study: Study) -> list[str]:
    t = study.tuned
    out = ["## Tuned (not in the paper)", "",
           f"Each loop tuned by `smartbeam tune` (Optuna's TPE, {study.tune_trials} trials, "
           f"{study.tune_seeds} realisations, the same for every loop; a modest budget, to "
           f"keep `reproduce` short) to the largest mean attenuation subject to "
           f"`{CONSTRAINT}` V, the peak control a piezo amplifier can be asked for (stated "
           "here, not the paper's). The ranges searched:", ""]
    for name, (kind, file, params) in CASES.items():
        out.append(f"- {name} (`{kind}/{file}`): "
                   + ", ".join(f"`{p}`" for p in params))
    out += ["", "The tuned and the scenario's own values are then run on "
            f"{4 * study.tune_seeds} fresh realisations (the search never saw them): the "
            "attenuation's mean [95 % CI], the share of realisations in which the control "
            "helps, and the 95th percentile of the peak control (tuned.csv has every "
            "number and the tuned values).", "",
            "| loop | noise | feasible trials | own values: attenuation | helps | tuned: "
            "attenuation | helps | q95 peak control, V | below the tuned LQG, dB |",
            "|---|---|---:|---|---:|---|---:|---:|---:|"]
    for _, r in t.iterrows():
        tuned = (("-", "-", "-", "-") if r.tuned_values == NONE else
                 (_interval(r, "tuned"), _pct(r.tuned_helps), f"{r.tuned_q95_peak:.3g}",
                  f"{r.below_lqg_db:.1f}"))
        out.append(f"| {r.loop} | {r.noise} | {r.feasible} of {r.trials} | "
                   f"{_interval(r, 'own')} | {_pct(r.own_helps)} | " + " | ".join(tuned) + " |")
    none = t[t.tuned_values == NONE]
    if len(none):
        out += ["", "No trial of " + ", ".join(f"{r.loop} at the {r.noise} noise"
                                              for _, r in none.iterrows())
                + f" kept the peak control within {PEAK_CONTROL:g} V. The search's "
                "reach there, bound or not (search realisations): "
                + "; ".join(f"{r.loop} at the {r.noise} noise: least q95 peak control "
                            f"{r.least_q95_peak:.3g} V, best attenuation "
                            f"{_db(r.unbounded_search_mean)}" for _, r in none.iterrows())
                + "."]
    return out + [""]


def _attenuation_section(study: Study) -> list[str]:
    rows = attenuation_rows(study)
    out = ["## Does the control help? Attenuation against the open loop (not in the paper)", "",
           "attenuation = 10 log10(open-loop output ISE / closed-loop output ISE), the open loop "
           "being the same beam, drive and initial state with u = 0; positive: the control "
           "reduces the vibration. Segment 0 is the 5.5 Hz drive (0-5 s), segment 1 the 30.4 Hz "
           "drive (5-10 s). Mean [95 % CI] over the realisations.", "",
           "| case | output ISE, shipped noise | helps in | peak | 5.5 Hz segment | 30.4 Hz "
           "segment | output ISE, stated noise | helps in (stated) |",
           "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        out.append(
            f"| {r['observer']}/{r['observer_input'].replace('_', ' ')} | "
            f"{_db(r['attenuation_db_mean'])} [{_fmt(r['attenuation_db_ci_low'])}, "
            f"{_fmt(r['attenuation_db_ci_high'])}] | {_pct(r['fraction_positive'])} | "
            f"{_db(r['peak_attenuation_db_mean'])} | {_db(r['segment_0_attenuation_db_mean'])} | "
            f"{_db(r['segment_1_attenuation_db_mean'])} | "
            f"{_db(r['attenuation_db_at_stated_noise_mean'])} | "
            f"{_pct(r['fraction_positive_at_stated_noise'])} |")
    return out + [""]


_INDEX_NAMES = {"observer_ise": "observer ISE", "observer_iae": "observer IAE",
                "output_ise": "output ISE", "output_iae": "output IAE",
                "max_abs_output": "peak output", "max_abs_control": "peak control",
                "attenuation_db": "attenuation", "peak_attenuation_db": "peak attenuation"}


def _winners_text(winners: pd.DataFrame, table: pd.DataFrame, noise: str) -> str:
    """One sentence per index: which combinations are best, by how much over the paper's."""
    part = table[table.noise == noise]
    parts = []
    for w in winners[winners.noise == noise].itertuples():
        col = f"{w.metric}_mean"
        # Equal means (the vector and the fused filter on sensors of one row) share the win.
        tied = part[np.isclose(part[col], w.mean, rtol=1e-9, atol=0)]
        names = " = ".join(f"{r.observer} + {r.controller}" for r in tied.itertuples())
        if w.metric in BEYOND_ATTENUATION:
            how = (f"{_db(w.mean)}, {w.difference_db:+.1f} dB over the paper's"
                   if (w.observer, w.controller) != PAPERS_COMBINATION else "the paper's own")
        else:
            how = (f"{_fmt(w.mean)}, {w.factor:.3g}x better than the paper's {_fmt(w.papers_mean)}"
                   if (w.observer, w.controller) != PAPERS_COMBINATION else "the paper's own")
        parts.append(f"{_INDEX_NAMES[w.metric]}: **{names}** ({how})")
    return "; ".join(parts)


def _beyond_section(study: Study) -> list[str]:
    table, wins, winners = beyond_table(study), beyond_wins(study), beyond_winners(study)
    n = len(study.seeds)
    ours = " + ".join(PAPERS_COMBINATION)
    out = ["## Beyond the paper: the field's baselines (not in the paper)", "",
           "Every observer (the paper's HOSM and conventional observers, a steady-state Kalman "
           "filter on the fused measurement, and one on both sensors as one vector "
           "measurement) with every controller (the paper's DSMC, an LQR), on the paper's "
           f"fused case: the same beam, drive and sensors, and the same {n} realisations as "
           "the tables (paired). The baselines' weights are set by rule, not tuned "
           "(scenarios/baselines/): the Kalman filter's process variance is the drive's own "
           "power and R the sensors' variances; the LQR has Bryson's r = (y_max / u_max)^2 "
           "with the open loop's peak output and the paper's HOSM + DSMC peak control. At the "
           "stated noise every design uses the stated variances. Smaller is better, but for "
           "the attenuation.", ""]
    for noise, title in (("shipped", "shipped noise"), ("stated", "paper's stated noise "
                                                                  "(0.01 / 0.05 V^2)")):
        if noise not in study.beyond:
            continue
        out += [f"**Best at the {title}**: {_winners_text(winners, table, noise)}.", ""]
        best = winners[(winners.noise == noise) & (winners.metric == "output_ise")].iloc[0]
        row = table[(table.noise == noise) & (table.observer == best.observer)
                    & (table.controller == best.controller)].iloc[0]
        if abs(row.attenuation_db_mean) < 0.5:
            others = table[(table.noise == noise) & ~((table.observer == best.observer)
                                                      & (table.controller == best.controller))]
            worse = int((others.attenuation_db_mean < 0).sum())
            out += [f"At the {title} the best output ISE, {best.observer} + "
                    f"{best.controller}'s, comes with an attenuation of "
                    f"{_db(row.attenuation_db_mean)} and a peak control of "
                    f"{_fmt(row.max_abs_control_mean)} V: its design, made for that noise, "
                    "barely acts. It does best by leaving the beam to the open loop's "
                    f"motion, not by suppressing it; {worse} of the other {len(others)} "
                    "combinations vibrate more than the open loop there.", ""]
    cols = ("observer_ise", "output_ise", "max_abs_output", "max_abs_control",
            "attenuation_db")
    for noise in study.beyond:
        out += [f"### Means [95 % CI] at the {noise} noise", "",
                "| observer | controller | " + " | ".join(_INDEX_NAMES[c] for c in cols) + " |",
                "|---|---|" + "---:|" * len(cols)]
        for r in table[table.noise == noise].itertuples():
            cells = []
            for c in cols:
                mean, lo, hi = (getattr(r, f"{c}_{x}") for x in ("mean", "ci_low", "ci_high"))
                cells.append(f"{_db(mean)}" if c in BEYOND_ATTENUATION
                             else f"{_fmt(mean)} [{_fmt(lo)}, {_fmt(hi)}]")
            out.append(f"| {r.observer} | {r.controller} | " + " | ".join(cells) + " |")
        out.append("")
    out += [f"### How often {ours} beats each other combination", "",
            f"Fraction of the {n} paired realisations in which {ours} has the smaller index "
            "(Wilson's 95 % interval in beyond_the_paper_wins.csv); *equal* where the two are "
            "the same to 1e-9 in every realisation (an observer's estimation indices do not "
            "depend on the controller; the vector filter is the fused one when both sensors "
            "measure the same row).", ""]
    for noise in study.beyond:
        part = wins[wins.noise == noise]
        out += [f"At the {noise} noise:", "",
                "| observer | controller | " + " | ".join(_INDEX_NAMES[m] for m in BEYOND_INDICES)
                + " |", "|---|---|" + "---:|" * len(BEYOND_INDICES)]
        for (o, c), g in part.groupby(["observer", "controller"], sort=False):
            by = {r.metric: ("equal" if r.fraction_equal == 1 else _pct(r.fraction_papers_better)
                             + (f" ({_pct(r.fraction_equal)} equal)" if r.fraction_equal else ""))
                  for r in g.itertuples()}
            out.append(f"| {o} | {c} | " + " | ".join(by[m] for m in BEYOND_INDICES) + " |")
        out.append("")
    return out


def _volts(v) -> str:
    """``v`` V, or "-" where no realisation finished (NaN)."""
    return "-" if v is None or not np.isfinite(v) else f"{_fmt(v)} V"


def _gaps(summary: pd.DataFrame, key: str, runs: list[tuple[float, float]]) -> str:
    """Why a claim's noise ranges have gaps: its lowest fraction between two of them."""
    parts = []
    for (_, end), (start, _) in zip(runs, runs[1:], strict=False):
        inside = summary[(summary.scale > end) & (summary.scale < start)]
        low = inside.loc[inside[f"claim_{key}"].idxmin()]
        parts.append(f"{_pct(low[f'claim_{key}'])} at {low.scale:.3g}")
    if not parts:
        return ""
    return (" (between them it is true in fewer than 95 % of the realisations: "
            f"{', '.join(parts)})")


def _slowest(eigenvalues) -> complex:
    """The eigenvalue of largest modulus, from the design report's JSON form."""
    values = from_complex_list(eigenvalues)
    return complex(values[np.argmax(np.abs(values))])


def _drift(study: Study) -> str:
    """Why the closed loops wander slowly in Fig. 3-4: their slowest pole, from the design."""
    from smartbeam_cli.experiment import describe

    report = describe(study.experiments[("hosm", "fused")])
    tau = report["plant"]["tau"]
    slow = _slowest(report["controller"]["sliding_mode_eigenvalues"])
    ol = _slowest(report["plant"]["open_loop_eigenvalues"])

    def seconds(z: complex) -> float:
        return -tau / np.log(abs(z))

    kind = "real " if abs(slow.imag) < 1e-12 else ""
    return (f"The closed loops drift slowly (visible at low frequency here and in Fig. 4): "
            f"on its sliding surface the DSMC loop has a {kind}pole at {abs(slow):.6f} (time "
            f"constant {seconds(slow):.3g} s), slower than the open loop's slowest, "
            f"|z| = {abs(ol):.6f} ({seconds(ol):.3g} s). The sensor noise drives the control "
            "at every frequency; its slow part passes through that pole and decays over "
            "seconds, where the open loop's response to it would have died out.")


def _calibration_section(study: Study) -> list[str]:
    """The calibrated beam: each single parameter fitted, and the scenarios on the best."""
    table = calibration_table(study)
    key, value = study.calibrated_change
    best = table.loc[table["parameter"] == key].iloc[0]
    out = ["## The calibrated beam (not in the paper)", "",
           "The finite-element beam of the paper's printed geometry and materials has its two "
           f"modes at {best.mode_1_before_hz:.4g} and {best.mode_2_before_hz:.4g} Hz, the "
           f"paper's identified model (its Eq. 1) at {best.mode_1_target_hz:.4g} and "
           f"{best.mode_2_target_hz:.4g} Hz. `smartbeam calibrate` fits one parameter at a "
           "time to both (bounded least squares on the relative residuals, a quarter to four "
           "times the paper's value; calibration.csv):", "",
           "| parameter | paper's value | calibrated | change | mode 1 residual | mode 2 "
           "residual | RMS |", "|---|---:|---:|---:|---:|---:|---:|"]
    for r in table.itertuples():
        bound = " (its bound)" if r.at_bound else ""
        out.append(f"| {r.parameter} | {r.paper_value:.4g} | "
                   f"{r.calibrated_value:.4g}{bound} | {r.change_percent:+.1f} % | "
                   f"{r.mode_1_residual_percent:+.2f} % | {r.mode_2_residual_percent:+.2f} % | "
                   f"{r.rms_residual_percent:.2f} % |")
    worst = max(abs(best.mode_1_residual_percent), abs(best.mode_2_residual_percent))
    out += ["", f"The single change that explains both modes best is {key} "
            f"{best.change_percent:+.1f} %: both within {worst:.2g} %. The physical scenarios "
            f"on the calibrated beam ({key} = {value:.4g}; its design models inherit it; the "
            "paper model's damping ratios), beside the uncalibrated, each driven at its own "
            "beam's modes (the scenarios' sines at 4.51 and 24.6 Hz moved to the calibrated modes; "
           "physical_calibrated.csv):", ""]
    cal = physical_table(study, "physical_calibrated").set_index("scenario")
    raw = physical_table(study).set_index("scenario")
    out += ["| scenario | attenuation, paper's geometry | attenuation, calibrated | failed, "
            "calibrated |", "|---|---:|---:|---:|"]
    for name, r in cal.iterrows():
        out.append(f"| {name} | {_db(raw.loc[name, 'attenuation_db_median'])} | "
                   f"{_db(r.attenuation_db_median)} | {_pct(r.fraction_failed)} |")
    return out + [""]


def _physical_section(study: Study) -> list[str]:
    table = physical_table(study)
    n = len(study.physical_seeds)
    out = ["## The physical beam: finite elements, a design model, uncertainty (not in the "
           "paper)", "",
           "Each scenario of scenarios/physical/: the paper's beam and patches as a "
           "finite-element model (`smartbeam model`: 4.51 and 24.60 Hz against the paper's "
           f"5.5 and 30.4 Hz), over the tables' first {n} realisations; an uncertain plant "
           "is drawn anew for each. Medians over the realisations that finished: a "
           "realisation whose state grows beyond 1e6 times the open loop's largest has "
           "diverged, and counts as failed and as worse than the open loop; every column: "
           "physical.csv. docs/paper-notes.md discusses them.", "",
           "| scenario | observer + controller | plant | designed on | attenuation (median, "
           "10th percentile) | worse than open loop | failed | peak control |",
           "|---|---|---|---|---:|---:|---:|---:|"]
    for r in table.itertuples():
        plant = r.plant + (", uncertain" if r.uncertain else "")
        out.append(f"| {r.scenario} | {r.observer} + {r.controller} | {plant} | "
                   f"{r.design_model} | {_db(r.attenuation_db_median)}, "
                   f"{_db(r.attenuation_db_p10)} | {_pct(r.fraction_worse_than_open_loop)} | "
                   f"{_pct(r.fraction_failed)} | {_volts(r.max_abs_control_median)} |")
    out += [""] + [f"- `{name}`: {sc.description}"
                   for name, sc in study.physical_scenarios.items()] + [""]
    return out


def _hardware_section(study: Study) -> list[str]:
    table = hardware_table(study)
    n = len(study.hardware_seeds)
    out = ["## Real hardware: limits, converters, delay, sensor faults (not in the paper)", "",
           f"The paper's six cases under each condition of scenarios/hardware/ (its actuator "
           "limits, delay, converters, faults and gating, on the paper's loop), over the "
           f"tables' first {n} realisations (paired with the loop without it, `none`). "
           "Means; the attenuation's change is paired. Every case: hardware.csv.", ""]
    descriptions = {name: sc.description for name, sc in study.hardware_scenarios.items()}
    cases = [("HOSM", "fused"), ("conventional", "fused")]
    out += ["| condition | " + " | ".join(f"{o}/{i}: output ISE | attenuation (change) | "
                                          "peak control" for o, i in cases) + " |",
            "|---|" + "---:|" * (3 * len(cases))]
    for name in study.hardware:
        cells = []
        for o, i in cases:
            r = table[(table.condition == name) & (table.observer == o)
                      & (table.observer_input == i)].iloc[0]
            change = "" if name == "none" else f" ({r.attenuation_change_db:+.1f} dB)"
            cells += [_fmt(r.output_ise_mean), f"{_db(r.attenuation_db_mean)}{change}",
                      f"{_fmt(r.max_abs_control_mean)} V"]
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    out += [""] + [f"- `{name}`: {text}" for name, text in descriptions.items()] + [""]
    shares = [c for c in table.columns if c.startswith("rejected_fraction_")
              and c.endswith("_mean")]
    gated = table[table[shares].notna().any(axis=1)]
    for r in gated[gated.observer_input == "fused"].itertuples():
        fractions = ", ".join(f"{c.removeprefix('rejected_fraction_').removesuffix('_mean')} "
                              f"{_pct(getattr(r, c))}" for c in shares)
        out.append(f"- `{r.condition}`, {r.observer}/{r.observer_input}: gating left out "
                   f"{fractions} of the readings.")
    return out + [""]


def _amplitude_section(study: Study, amp: pd.DataFrame) -> list[str]:
    n = len(study.amplitude_seeds)
    out = ["## Amplitude study: drive amplitude x noise level (not in the paper)", "",
           f"Both excitation segments at each of {len(study.amplitudes)} amplitudes from "
           f"{min(study.amplitudes):g} to {max(study.amplitudes):g} V, at each of the noise "
           f"study's {len(study.noise_scales)} scales, {n} realisations per point and case. "
           "Where does each claim hold (>= 95 % of the realisations)?", "",
           "| claim | points where it holds | region |", "|---|---:|---|"]
    for c in CLAIMS:
        pts = amp[amp[f"claim_{c.key}"] >= 0.95]
        out.append(f"| {c.name} | {len(pts)} of {len(amp)} | {_region(pts)} |")
    helps = amp[amp.hosm_fused_attenuation_db > 0]
    together = _together(amp)
    all_six = together
    for o in OBSERVERS:
        for i in INPUTS:
            all_six = all_six[all_six[f"claim_control_helps_{o}_{i}"] >= 0.95]
    counts = sum((amp[f"claim_{c.key}"] >= 0.95).astype(int) for c in PAPER_CLAIMS)
    best = amp[(amp.hosm_fused_attenuation_db > 0)].assign(held=counts)
    if not best.empty:
        top = best[best.held == best.held.max()]
        names = [c.name for c in PAPER_CLAIMS if (top[f"claim_{c.key}"] >= 0.95).all()]
        most = (f"{int(top.held.iloc[0])} of the paper's {len(PAPER_CLAIMS)} claims ("
                f"{', '.join(names)}) at {_region(top)}")
    else:
        most = "none: HOSM/fused attenuates nowhere"
    out += ["", f"- HOSM/fused attenuates (mean > 0 dB) at {_region(helps)}.",
            f"- Most paper claims holding where HOSM/fused attenuates: {most}.",
            f"- Every paper claim and a positive HOSM/fused attenuation together: "
            f"{_region(together)}.",
            f"- Every paper claim and all six closed loops beating the open loop together: "
            f"{_region(all_six)}.",
            "", "![amplitude study](fig_amplitude_study.png)", ""]
    return out


def _frf_section(study: Study) -> list[str]:
    first = next(iter(study.frf.values()))
    how = ("`smartbeam frf --noise`: with the shipped sensor noise, at each scenario's seed"
           if first.noise else "`smartbeam frf`: noise-free")
    out = ["## Frequency response of the six cases (not in the paper)", "",
           f"Stepped sine ({how}), drive amplitude "
           f"{first.amplitude:g} V: the closed loop's first-harmonic "
           "magnitude at each open-loop resonance, and where the closed loop exceeds the open "
           "loop most. Without noise the three inputs measure the same output and give the "
           "same response: the differences between inputs are the noise's. The fit also picks "
           "up the noise the loop feeds back; where the open loop barely responds (the band's "
           "ends) that dominates the largest amplification.",
           "", "| case | mode 1 (Hz) | attenuation there | mode 2 (Hz) | attenuation there | "
           "largest amplification |", "|---|---:|---:|---:|---:|---:|"]
    for (o, i), st in study.frf.items():
        cells = []
        for m in st.modes[:2]:
            cells += [f"{m['open_loop_peak_hz']:.3f}", _db(m["attenuation_db"])]
        cells += ["-"] * (4 - len(cells))
        worst = st.largest_amplification
        out.append(f"| {_case(o, i)} | {' | '.join(cells)} | {_db(worst['db'])} at "
                   f"{worst['frequency_hz']:.2f} Hz |")
    return out + ["", "![frequency responses](fig_frf_cases.png)", ""]




def frf_table(study: Study) -> pd.DataFrame:
    """The six cases' closed-loop FRF magnitudes beside the open loop's."""
    first = next(iter(study.frf.values()))
    cols = {"frequency_hz": first.open_loop.frequency,
            "open_loop_magnitude_db": first.open_loop.magnitude_db}
    for (o, i), st in study.frf.items():
        cols[f"{o}_{i}_magnitude_db"] = st.closed_loop.magnitude_db
    return pd.DataFrame(cols)


def frf_modes(study: Study) -> pd.DataFrame:
    """Per case and open-loop resonance: the attenuation there, and the worst amplification."""
    rows = []
    for (o, i), st in study.frf.items():
        for m in st.modes:
            rows.append({"observer": OBSERVER_NAMES[o], "observer_input": i, **m,
                         "largest_amplification_db": st.largest_amplification["db"],
                         "largest_amplification_hz": st.largest_amplification["frequency_hz"]})
    return pd.DataFrame(rows)


def write_reproduction(study: Study, out: Path, command: str,
                       with_figures: bool = True) -> list[str]:
    """Write every table, the claims, the noise study, the figures and REPORT.md to ``out``.

    ``out`` is replaced as a whole (staged, then renamed). Returns the file names.
    """
    from smartbeam_cli._json import finite_or_none
    from smartbeam_cli.atomic import write_folder_atomically
    from smartbeam_cli.output import to_json

    tabs = tables(study)
    summary = noise_summary(study)
    files: dict[str, str | bytes] = {}
    for name, df in tabs.items():
        files[f"{name}.csv"] = df.to_csv(index=False, float_format="%.10g")
        files[f"{name}.json"] = to_json([{k: finite_or_none(v) if isinstance(v, float) else v
                                          for k, v in row.items()}
                                         for row in df.to_dict(orient="records")])
    claims = evaluate_claims(study.metrics)
    files["claims.json"] = to_json({"realisations": len(study.seeds), "claims": claims})
    files["noise_study.csv"] = summary.to_csv(index=False, float_format="%.10g")
    amp = amplitude_summary(study) if study.amplitude_metrics else None
    if amp is not None:
        files["amplitude_study.csv"] = amp.to_csv(index=False, float_format="%.10g")
    if study.beyond:
        files["beyond_the_paper.csv"] = beyond_table(study).to_csv(index=False,
                                                                    float_format="%.10g")
        files["beyond_the_paper_wins.csv"] = beyond_wins(study).to_csv(index=False,
                                                                        float_format="%.10g")
    if study.tuned is not None:
        files["tuned.csv"] = study.tuned.to_csv(index=False, float_format="%.10g")
    if study.hardware:
        files["hardware.csv"] = hardware_table(study).to_csv(index=False, float_format="%.10g")
    if study.physical:
        files["physical.csv"] = physical_table(study).to_csv(index=False, float_format="%.10g")
    if study.calibration:
        files["calibration.csv"] = calibration_table(study).to_csv(index=False,
                                                                   float_format="%.10g")
        files["physical_calibrated.csv"] = physical_table(study, "physical_calibrated").to_csv(
            index=False, float_format="%.10g")
    if study.frf:
        files["frf_cases.csv"] = frf_table(study).to_csv(index=False, float_format="%.10g")
        files["frf_modes.csv"] = frf_modes(study).to_csv(index=False, float_format="%.10g")
    if with_figures:
        from smartbeam_cli.figures import all_figures

        files.update(all_figures(study, summary, best_scale(summary), amp))
    files["REPORT.md"] = report(study, tabs, summary, command, amp)
    write_folder_atomically(out, files)
    return sorted(files)
