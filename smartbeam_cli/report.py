"""REPORT.md of a reproduction: every verdict and number computed, none written by hand."""

from __future__ import annotations

import numpy as np
import pandas as pd

from smartbeam_cli import __version__
from smartbeam_cli.paper import paper_values
from smartbeam_cli.reproduce import (
    CLAIMS,
    OBSERVER_NAMES,
    Study,
    best_scale,
    evaluate_claims,
    holding_ranges,
    shipped_scale,
)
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


def report(study: Study, tables: dict[str, pd.DataFrame], summary: pd.DataFrame,
           command: str) -> str:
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
        where = where or "none of the study's"
        own = all(p["paper"] for p in c["comparisons"])
        out.append(f"| {c['statement']} | {c['source']} | {'yes' if own else '**no**'} | "
                   f"**{c['verdict']}** | {_pct(c['fraction'])} of {c['n']} "
                   f"[{_pct(c['low'])}, {_pct(c['high'])}] | {where} |")
    out += ["", "Each comparison on its own (fraction of realisations in which it is true):", ""]
    for c in claims:
        out.append(f"- {c['statement']}:")
        for p in c["comparisons"]:
            out.append(f"  - {p['comparison']}: {_pct(p['fraction'])}"
                       + ("" if p["paper"] else " (false in the paper's own tables)"))
    out += [
        "",
        "At the paper's stated covariances (scale 1) the claims hold in: "
        + ", ".join(f"{c.key} {_pct(paper_row[f'claim_{c.key}'])}" for c in CLAIMS) + ".",
        "",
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
    out += ["![output ISE over realisations](fig_output_ise_boxplot.png)", "",
            "## Figures", "",
            "- [Fig. 2: open loop](fig2_open_loop.png)",
            "- [Fig. 3: closed-loop output](fig3_closed_loop_output.png)",
            "- [Fig. 4: controller effort](fig4_control_effort.png)",
            "- [Disturbance and its HOSM estimate](fig_disturbance_estimate.png)",
            "- [Output ISE over realisations](fig_output_ise_boxplot.png)",
            "- [Noise study](fig_noise_study.png)", "",
            "Every figure is also written as SVG.", "",
            "![closed-loop output](fig3_closed_loop_output.png)", "",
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
