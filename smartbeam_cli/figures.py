"""Figures of a reproduction (matplotlib, PNG and SVG, byte-reproducible)."""

from __future__ import annotations

import io

import numpy as np

from smartbeam_cli.reproduce import INPUTS, OBSERVER_NAMES, OBSERVERS, Study

#: Observer -> line colour, the same in every figure.
COLOURS = {"hosm": "tab:blue", "luenberger": "tab:orange"}
INPUT_COLOURS = {"sensor_I": "tab:green", "sensor_II": "tab:red", "fused": "tab:purple"}


def _pyplot():
    import sys

    import matplotlib

    # Files need no screen; a notebook keeps its own (inline) backend, so that
    # ``Run.plot()`` shows the figure there.
    if "ipykernel" not in sys.modules:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Reproducible files: no date in the SVG, a fixed id salt, no software tag.
    plt.rcParams.update({"svg.hashsalt": "smartbeam", "figure.dpi": 100, "font.size": 9})
    return plt


def _save(fig, name: str) -> dict[str, bytes]:
    files = {}
    for ext, meta in (("png", {"Software": None}), ("svg", {"Date": None, "Creator": None})):
        buf = io.BytesIO()
        fig.savefig(buf, format=ext, metadata=meta, bbox_inches="tight")
        files[f"{name}.{ext}"] = buf.getvalue()
    import matplotlib.pyplot as plt

    plt.close(fig)
    return files


def run_figure(result, title: str):
    """One run's drive, output (closed loop, open loop in grey) and applied control."""
    plt = _pyplot()
    fig, (ax_d, ax_y, ax_u) = plt.subplots(3, 1, sharex=True, figsize=(8, 6.4),
                                           gridspec_kw={"height_ratios": (1, 2, 2)})
    ax_d.plot(result.t, result.d, lw=0.8, color="tab:orange")
    ax_d.set_ylabel("d (V)")
    ax_y.plot(result.t, result.y_open_loop, color="0.7", lw=0.8, label="open loop")
    ax_y.plot(result.t, result.y, lw=0.8, label="closed loop")
    ax_y.set_ylabel("y (V)")
    ax_y.legend(loc="upper right")
    ax_u.plot(result.t, result.u, lw=0.8)
    ax_u.set_ylabel("u (V)")
    ax_u.set_xlabel("t (s)")
    ax_d.set_title(title)
    fig.tight_layout()
    return fig


def run_files(result, title: str) -> dict[str, bytes]:
    """``figure.png`` and ``figure.svg`` of :func:`run_figure` (``run --plot``)."""
    return _save(run_figure(result, title), "figure")


def mode_shapes(fe, count: int, title: str) -> dict[str, bytes]:
    """``modes.png``/``.svg``: the first ``count`` mode shapes of a finite-element beam.

    Each shape is its deflection at the nodes, scaled to a peak of 1; the patches are
    drawn above (top) and below (bottom) the beam line.
    """
    plt = _pyplot()
    w, phi = fe.modes(count)
    x = fe.nodes
    fig, ax = plt.subplots(figsize=(8.4, 3.6))
    for i in range(len(w)):
        shape = np.concatenate(([0.0], phi[0::2, i]))  # the clamp, then each node's w
        ax.plot(x, shape / np.max(np.abs(shape)), lw=1.2,
                label=f"mode {i + 1}: {w[i] / (2 * np.pi):.2f} Hz")
    colours = {"control": "tab:red", "disturbance": "tab:orange", "sensor": "tab:green"}
    for p in fe.patches:
        y = 1.12 if p.side == "top" else -1.22
        ax.add_patch(plt.Rectangle((p.position, y), min(p.length, fe.beam.length - p.position),
                                   0.1, color=colours[p.role], alpha=0.7, lw=0))
        ax.text(p.position, y + (0.13 if p.side == "top" else -0.12), p.name, fontsize=7)
    ax.axhline(0, color="0.5", lw=0.6)
    ax.set(xlabel="distance from the clamp (m)", ylabel="deflection (peak 1)", title=title,
           xlim=(0, fe.beam.length), ylim=(-1.5, 1.5))
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, "modes")


def open_loop(study: Study) -> dict[str, bytes]:
    """Paper Fig. 2: the beam's output without control."""
    plt = _pyplot()
    r = study.recorded["open_loop"]
    fig, (ax, zoom) = plt.subplots(2, 1, figsize=(7, 4.6),
                                   gridspec_kw={"height_ratios": [3, 2]})
    ax.plot(r.t, r.y, lw=0.8, color="0.2")
    ax.set(xlabel="time (s)", ylabel="output y = C x (V)",
           title="Open loop (paper Fig. 2): 5.5 Hz for 5 s, then 30.4 Hz")
    ax.grid(alpha=0.3)
    # 30.4 Hz has ~3 samples a period at 100 Hz: a zoom on half a second shows its shape.
    t0 = r.t[len(r.t) // 2] + 2.0
    keep = (r.t >= t0) & (r.t <= t0 + 0.5)
    zoom.plot(r.t[keep], r.y[keep], "-o", lw=0.8, ms=2.5, color="0.2")
    zoom.set(xlabel="time (s)", ylabel="y (V)",
             title=f"zoom: {t0:.1f}-{t0 + 0.5:.1f} s of the 30.4 Hz segment (every sample)")
    zoom.grid(alpha=0.3)
    ax.axvspan(t0, t0 + 0.5, color="tab:orange", alpha=0.2, lw=0)
    fig.tight_layout()
    return _save(fig, "fig2_open_loop")


def _per_input(study: Study, signal: str, ylabel: str, title: str, name: str,
               open_loop: bool = False):
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True, sharey=True)
    for ax, i in zip(axes, INPUTS, strict=True):
        if open_loop:
            r = study.recorded["open_loop"]
            ax.plot(r.t, getattr(r, signal), lw=0.9, color="0.75", label="open loop",
                    zorder=0)
        for o in reversed(OBSERVERS):
            r = study.recorded[(o, i)]
            ax.plot(r.t, getattr(r, signal), lw=0.7, color=COLOURS[o], label=OBSERVER_NAMES[o],
                    alpha=0.9)
        ax.set_ylabel(f"{ylabel}\n{i.replace('_', ' ')}")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", ncols=3, fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time (s)")
    return _save(fig, name)


def closed_loop_output(study: Study) -> dict[str, bytes]:
    """Paper Fig. 3: closed-loop output for each observer input, both observers."""
    return _per_input(study, "y", "y (V)", "Closed-loop output (paper Fig. 3), open loop in "
                      "grey", "fig3_closed_loop_output", open_loop=True)


def control_effort(study: Study) -> dict[str, bytes]:
    """Paper Fig. 4: controller output for each observer input, both observers."""
    return _per_input(study, "u", "u (V)", "Controller effort (paper Fig. 4), open loop "
                      "(u = 0) in grey", "fig4_control_effort", open_loop=True)


def disturbance_estimate(study: Study) -> dict[str, bytes]:
    """The true disturbance beside the HOSM observer's estimate (fused input)."""
    plt = _pyplot()
    r = study.recorded[("hosm", "fused")]
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 4.5), sharex=True,
                               gridspec_kw={"height_ratios": [2, 1]})
    a.plot(r.t, r.d, lw=1.2, color="0.6", label="d (true drive)")
    a.plot(r.t, r.d_hat, lw=0.6, color=COLOURS["hosm"], label="dhat (HOSM, fused)")
    a.set(ylabel="disturbance (V)", title="Disturbance and its HOSM estimate (not in the paper)")
    a.legend(loc="upper right", ncols=2)
    b.plot(r.t, r.d_hat - r.d, lw=0.6, color="0.2")
    b.set(xlabel="time (s)", ylabel="dhat - d (V)")
    for ax in (a, b):
        ax.grid(alpha=0.3)
    return _save(fig, "fig_disturbance_estimate")


def output_ise_boxplot(study: Study) -> dict[str, bytes]:
    """Closed-loop output ISE over the realisations, six cases."""
    plt = _pyplot()
    keys = [(o, i) for o in OBSERVERS for i in INPUTS]
    data = [study.metrics[k]["output_ise"][np.isfinite(study.metrics[k]["output_ise"])]
            for k in keys]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    box = ax.boxplot(data, patch_artist=True, widths=0.6, flierprops={"markersize": 2})
    ax.set_xticks(range(1, 7), [f"{OBSERVER_NAMES[o]}\n{i.replace('_', ' ')}" for o, i in keys])
    for patch, (o, _) in zip(box["boxes"], keys, strict=True):
        patch.set_facecolor(COLOURS[o])
        patch.set_alpha(0.5)
    # The open loop's ISE is the same in every realisation (no noise reaches it).
    open_loop = float(np.nanmedian(study.metrics[keys[0]]["open_loop_output_ise"]))
    ax.axhline(open_loop, color="0.4", lw=1.0, ls="--",
               label=f"open loop ({open_loop:.3g} V^2): above it the control makes it worse")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_yscale("log")
    ax.set(ylabel="output ISE (V^2)",
           title=f"Closed-loop output ISE over {len(study.seeds)} noise realisations")
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, "fig_output_ise_boxplot")


def noise_study(study: Study, summary, chosen: float) -> dict[str, bytes]:
    """Every closed-loop index and the closeness to the paper against the noise scale."""
    from smartbeam_cli.paper import printed_cell
    from smartbeam_cli.reproduce import TABLE_OF

    plt = _pyplot()
    panels = [("output_ise", "output ISE (V^2)"), ("output_iae", "output IAE (V)"),
              ("max_abs_output", "max |y| (V)"), ("max_abs_control", "max |u| (V)"),
              ("observer_ise", "observer ISE (V^2)")]
    fig, axes = plt.subplots(2, 3, figsize=(11, 6.5))
    scales = np.asarray(study.noise_scales)
    for ax, (metric, label) in zip(axes.flat, panels, strict=False):
        for o in OBSERVERS:
            for i in INPUTS:
                values = study.noise_metrics[(o, i)][metric]
                mean = np.nanmean(values, axis=1)
                style = "-" if o == "hosm" else "--"
                ax.plot(scales, mean, style, color=INPUT_COLOURS[i], lw=1,
                        label=f"{OBSERVER_NAMES[o]} {i.replace('_', ' ')}")
                table = "table3" if metric == "observer_ise" else TABLE_OF[o]
                ax.plot([scales[-1] * 1.6], [printed_cell(table, o, i, metric)],
                        "o" if o == "hosm" else "s", color=INPUT_COLOURS[i], ms=3,
                        mfc="none")
        ax.axvline(chosen, color="0.5", lw=0.8, ls=":")
        ax.set(xscale="log", yscale="log", xlabel="noise scale (x paper's 0.01 / 0.05 V^2)",
               ylabel=label)
        ax.grid(alpha=0.3)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    ax = axes.flat[5]
    for col, label in (("geometric_mean_ratio", "all 36 cells"),
                       ("geometric_mean_ratio_table3", "Table 3"),
                       ("geometric_mean_ratio_closed_loop", "Tables 4-5")):
        ax.plot(scales, summary[col], label=label, lw=1)
    ax.axvline(chosen, color="0.5", lw=0.8, ls=":")
    ax.set(xscale="log", yscale="log", xlabel="noise scale", ylabel="geometric-mean ratio to paper",
           title="closeness to the paper (1 = equal)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.suptitle("Noise-level study: means over realisations; paper's printed values at the "
                 "right edge (open markers); dotted: chosen scale", fontsize=9)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.legend(handles, labels, loc="lower center", ncols=6, fontsize=8, frameon=False)
    return _save(fig, "fig_noise_study")


def amplitude_study(study: Study, amp) -> dict[str, bytes]:
    """Heat maps of the mean attenuation (dB) over drive amplitude x noise scale."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    amps, scales = np.asarray(study.amplitudes), np.asarray(study.noise_scales)
    limit = 0.0
    grids = {}
    for o in OBSERVERS:
        g = amp.pivot(index="amplitude", columns="scale",
                      values=f"{o}_fused_attenuation_db").to_numpy()
        grids[o] = g
        limit = max(limit, float(np.nanmax(np.abs(g))))
    for ax, o in zip(axes, OBSERVERS, strict=True):
        mesh = ax.pcolormesh(scales, amps, grids[o], cmap="RdBu", vmin=-limit, vmax=limit,
                             shading="nearest")
        ax.contour(scales, amps, grids[o], levels=[0.0], colors="k", linewidths=1)
        ax.set(xscale="log", yscale="log", xlabel="noise scale (x paper's 0.01 / 0.05 V^2)",
               title=f"{OBSERVER_NAMES[o]} observer, fused input")
        ax.plot([1.0], [0.4], "k*", ms=8)
    axes[0].set_ylabel("drive amplitude (V)")
    fig.colorbar(mesh, ax=axes, label="mean attenuation (dB; blue: control helps)")
    fig.suptitle("Attenuation against the open loop; black line 0 dB; star: stated noise, "
                 "0.4 V", fontsize=9)
    return _save(fig, "fig_amplitude_study")


def frf_cases(study: Study) -> dict[str, bytes]:
    """Closed-loop FRF magnitude of the six cases over the open loop's (grey)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, o in zip(axes, OBSERVERS, strict=True):
        first = study.frf[(o, INPUTS[0])]
        ax.semilogx(first.open_loop.frequency, first.open_loop.magnitude_db, color="0.6",
                    lw=1.8, label="open loop")
        for i in INPUTS:
            st = study.frf[(o, i)]
            ax.semilogx(st.closed_loop.frequency, st.closed_loop.magnitude_db, lw=1,
                        color=INPUT_COLOURS[i], label=i.replace("_", " "))
        ax.set(xlabel="frequency (Hz)",
               title=f"{OBSERVER_NAMES[o]} observer ({first.conditions})")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("|y / d| (dB)")
    fig.tight_layout()
    return _save(fig, "fig_frf_cases")


def all_figures(study: Study, summary, chosen: float, amp=None) -> dict[str, bytes]:
    """Every figure of the report, ``name.ext -> bytes``."""
    files: dict[str, bytes] = {}
    for make in (open_loop, closed_loop_output, control_effort, disturbance_estimate,
                 output_ise_boxplot):
        files.update(make(study))
    files.update(noise_study(study, summary, chosen))
    if amp is not None:
        files.update(amplitude_study(study, amp))
    if study.frf:
        files.update(frf_cases(study))
    return files


def bode(study, title: str) -> dict[str, bytes]:
    """Bode plot of a :class:`smartbeam_cli.frf.Study`: open loop grey, closed loop coloured.

    With the coherence of an H1 estimate in a third panel.
    """
    plt = _pyplot()
    panels = 3 if study.open_loop.coherence is not None else 2
    fig, axes = plt.subplots(panels, 1, sharex=True, figsize=(7, 2.6 + 2.2 * panels))
    ax_m, ax_p = axes[0], axes[1]
    curves = [("open loop", study.open_loop, {"color": "0.55", "lw": 1.8}),
              ("closed loop", study.closed_loop, {"color": "tab:blue", "lw": 1.3})]
    for label, frf, style in curves:
        ax_m.semilogx(frf.frequency, frf.magnitude_db, label=f"{label} ({study.method})",
                      **style)
        ax_p.semilogx(frf.frequency, frf.phase_deg, **style)
        if panels == 3:
            axes[2].semilogx(frf.frequency, frf.coherence, **style)
    for label, frf, style in (("open loop, analytic", study.analytic_open_loop, "k--"),
                              ("closed loop, analytic", study.analytic_closed_loop, "m:")):
        if frf is not None:
            ax_m.semilogx(frf.frequency, frf.magnitude_db, style, lw=1.0, label=label)
            ax_p.semilogx(frf.frequency, frf.phase_deg, style, lw=1.0)
    for mode in study.modes:
        f = mode["open_loop_peak_hz"]
        ax_m.plot([f, f], [mode["closed_loop_db"], mode["open_loop_peak_db"]], color="tab:red",
                  lw=0.8)
        ax_m.annotate(f"{f:.2f} Hz\n{mode['attenuation_db']:+.1f} dB",
                      (f, mode["open_loop_peak_db"]), textcoords="offset points",
                      xytext=(-8, 6), fontsize=8, ha="right")
    worst = study.largest_amplification
    if np.isfinite(worst["db"]) and worst["db"] > 0:
        cl = study.closed_loop
        f = worst["frequency_hz"]
        at = float(np.interp(np.log(f), np.log(cl.frequency), cl.magnitude_db))
        ax_m.plot([f], [at], "v", color="tab:orange", ms=7,
                  label=f"largest amplification, {worst['db']:+.1f} dB")
        ax_m.annotate(f"{f:.2f} Hz\n{worst['db']:+.1f} dB", (f, at), textcoords="offset points",
                      xytext=(8, 6), fontsize=8, ha="left", color="tab:orange")
    ax_m.margins(y=0.18)
    ax_m.set_ylabel("|y / d|, dB")
    ax_p.set_ylabel("phase, deg")
    if panels == 3:
        axes[2].set_ylabel("coherence")
        axes[2].set_ylim(0, 1.05)
    axes[-1].set_xlabel("frequency, Hz")
    fig.suptitle(title)
    for ax in axes:
        ax.grid(True, which="both", lw=0.3)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    handles, labels = ax_m.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncols=4, fontsize=8, frameon=False)
    return _save(fig, "bode")


def tune_history(trials, columns: list[str], maximise: list[bool], title: str
                 ) -> dict[str, bytes]:
    """``history.png``/``.svg``: each trial's objective(s) by trial number.

    Feasible trials as dots, infeasible ones (a constraint broken) as crosses, and, for
    one objective, the best feasible value so far as a step line; failed trials (design
    refused, a run failed) have no value and are left out.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(len(columns), 1, sharex=True, figsize=(8, 2.6 * len(columns)),
                             squeeze=False)
    done = trials[trials.state == "COMPLETE"]
    for ax, col, up in zip(axes[:, 0], columns, maximise, strict=True):
        ok = done[done.feasible]
        ax.plot(ok.trial, ok[col], "o", ms=3, label="feasible")
        bad = done[~done.feasible]
        if len(bad):
            ax.plot(bad.trial, bad[col], "x", ms=4, color="tab:red", label="infeasible")
        if len(columns) == 1 and len(ok):
            best = ok[col].cummax() if up else ok[col].cummin()
            ax.step(ok.trial, best, where="post", color="k", lw=1, label="best so far")
        ax.set_ylabel(col)
        ax.legend(loc="best", fontsize=7)
    axes[-1, 0].set_xlabel("trial")
    axes[0, 0].set_title(title)
    fig.tight_layout()
    return _save(fig, "history")


def tune_importances(found: dict[str, dict[str, float]], title: str) -> dict[str, bytes]:
    """``importance.png``/``.svg``: each parameter's importance, a panel per objective.

    ``found`` maps an objective's column to {parameter: importance} (Optuna's PED-ANOVA,
    :func:`smartbeam_cli.tuning.importances`).
    """
    plt = _pyplot()
    n_params = max(len(v) for v in found.values())
    fig, axes = plt.subplots(1, len(found), figsize=(4.5 * len(found), 0.5 * n_params + 1.5),
                             squeeze=False)
    for ax, (col, values) in zip(axes[0], found.items(), strict=True):
        names = list(values)[::-1]  # the most important on top
        ax.barh(names, [values[k] for k in names])
        ax.set_xlim(0, 1)
        ax.set_xlabel(f"importance for {col}")
    axes[0, 0].set_title(title, loc="left", fontsize=9)
    fig.tight_layout()
    return _save(fig, "importance")


def tune_front(trials, columns: list[str], front: list[int], title: str) -> dict[str, bytes]:
    """``pareto.png``/``.svg``: the first two objectives of every feasible trial.

    The Pareto front (trial numbers ``front``) is marked and joined.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    done = trials[(trials.state == "COMPLETE") & trials.feasible]
    x, y = columns[:2]
    ax.plot(done[x], done[y], "o", ms=3, color="0.6", label="feasible trials")
    best = done[done.trial.isin(front)].sort_values(x)
    ax.plot(best[x], best[y], "o-", ms=5, color="tab:red", lw=1, label="Pareto front")
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.legend(loc="best", fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, "pareto")


def tuned_vs_default(default, tuned, title: str, responses=None, frf_title: str = ""
                     ) -> dict[str, bytes]:
    """``tuned.png``/``.svg``: the scenario's own loop against the tuned one, same seed.

    The output over time (open loop in grey), the applied control and, with
    ``responses`` (open loop, own closed loop, tuned closed loop: FRFs), the magnitude
    of each over frequency, titled ``frf_title``.
    """
    plt = _pyplot()
    rows = 3 if responses is not None else 2
    fig, axes = plt.subplots(rows, 1, figsize=(8, 2.5 * rows + 0.5))
    ax_y, ax_u = axes[0], axes[1]
    ax_u.sharex(ax_y)
    ax_y.plot(default.t, default.y_open_loop, color="0.75", lw=0.8, label="open loop")
    ax_y.plot(default.t, default.y, lw=0.8, label="scenario's values")
    ax_y.plot(tuned.t, tuned.y, lw=0.8, label="tuned")
    ax_y.set_ylabel("y (V)")
    ax_y.legend(loc="upper right", fontsize=7)
    ax_u.plot(default.t, default.u, lw=0.8)
    ax_u.plot(tuned.t, tuned.u, lw=0.8)
    ax_u.set_ylabel("u (V)")
    ax_u.set_xlabel("t (s)")
    ax_y.set_title(title)
    if responses is not None:
        ax_f = axes[2]
        for frf_, style in zip(responses, ({"color": "0.75"}, {}, {}), strict=True):
            ax_f.semilogx(frf_.frequency, frf_.magnitude_db, lw=0.8, **style)
        ax_f.set_xlabel("frequency (Hz)")
        ax_f.set_ylabel("|y/d| (dB)")
        ax_f.set_title(frf_title, fontsize=9)
    fig.tight_layout()
    return _save(fig, "tuned")


def identification(model, doc: dict, u: np.ndarray, y: np.ndarray, title: str
                   ) -> dict[str, bytes]:
    """The singular values, the validation part against the model, and the model's FRF.

    The FRF of each input to the first output beside the data's own H1 estimate
    (:func:`scipy.signal.csd` over :func:`scipy.signal.welch`), an estimate the model
    does not enter.
    """
    import scipy.signal

    plt = _pyplot()
    files = {}
    sv = np.asarray(doc["singular_values"])
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.semilogy(np.arange(1, len(sv) + 1), sv, "o-", ms=3)
    ax.axvline(doc["order"] + 0.5, color="0.5", ls="--", lw=0.8, label=f"order {doc['order']}")
    ax.set_xlabel("index")
    ax.set_ylabel("singular value")
    ax.set_title(f"{title}: singular values")
    ax.legend()
    files.update(_save(fig, "fig_singular_values"))

    n_est = doc["samples"]["estimation"]
    y_model = model.simulate(u, model.x0)
    t = np.arange(len(u)) * model.tau
    fig, axes = plt.subplots(len(doc["outputs"]), 1, sharex=True, squeeze=False,
                             figsize=(8, 2.4 * len(doc["outputs"])))
    part = slice(n_est, None) if doc["samples"]["validation"] else slice(None)
    for i, (ax, name) in enumerate(zip(axes[:, 0], doc["outputs"], strict=True)):
        ax.plot(t[part], y[part, i], lw=0.7, color="0.5", label="measured")
        ax.plot(t[part], y_model[part, i], lw=0.7, label="model (free run)")
        ax.set_ylabel(f"{name} (V)")
    axes[0, 0].legend(loc="upper right")
    shown = "validation part" if doc["samples"]["validation"] else "record"
    axes[0, 0].set_title(f"{title}: {shown}")
    axes[-1, 0].set_xlabel("t (s)")
    files.update(_save(fig, "fig_validation"))

    # The data's own H1 with every input at once: H(f) = S_yu(f) S_uu(f)^-1 (one input's
    # alone would count the others as noise), where each input has power.
    fs = 1 / model.tau
    m = u.shape[1]
    # At least 8 averaged segments: with fewer, S_uu of two inputs is (nearly) singular.
    seg = int(min(1024, max(16, len(u) // 8)))
    f, _ = scipy.signal.welch(u[:, 0], fs=fs, nperseg=seg)
    Suu = np.empty((len(f), m, m), dtype=complex)
    Syu = np.empty((len(f), m), dtype=complex)
    for a in range(m):
        for b in range(m):
            Suu[:, a, b] = scipy.signal.csd(u[:, b], u[:, a], fs=fs, nperseg=seg)[1]
        Syu[:, a] = scipy.signal.csd(u[:, a], y[:, 0], fs=fs, nperseg=seg)[1]
    power = np.real(np.einsum("kii->ki", Suu))
    fig, ax = plt.subplots(figsize=(7, 4))
    h_model = model.response(f[1:])
    for j, spec in enumerate(doc["inputs"]):
        h1 = np.full(len(f), np.nan, dtype=complex)
        ok = (power.min(axis=1) > 1e-6 * power.max(axis=0).min()) & (
            np.linalg.cond(Suu) < 1e8)
        h1[ok] = np.linalg.solve(np.transpose(Suu[ok], (0, 2, 1)), Syu[ok][..., None])[:, j, 0]
        ax.semilogy(f[1:], np.abs(h1[1:]), color="0.6", lw=0.7)
        ax.semilogy(f[1:], np.abs(h_model[:, 0, j]), lw=1.0,
                    label=f"{spec['column']} -> {doc['outputs'][0]}")
    ax.plot([], [], color="0.6", lw=0.7, label="H1 from the data")
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("|H| (V/V)")
    ax.set_title(f"{title}: the model's frequency response")
    ax.legend()
    files.update(_save(fig, "fig_frf"))
    return files


def modal_fit_figure(frequency, measured, fitted, title: str) -> dict[str, bytes]:
    """A measured frequency response against its modal fit: magnitude and phase."""
    plt = _pyplot()
    fig, (ax_m, ax_p) = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    for h, style, label in ((measured, {"color": "0.5", "lw": 0.8}, "measured"),
                            (fitted, {"lw": 1.0}, "modal fit")):
        ax_m.semilogy(frequency, np.abs(h), label=label, **style)
        ax_p.plot(frequency, np.rad2deg(np.unwrap(np.angle(h))), **style)
    ax_m.set_ylabel("|H| (V/V)")
    ax_p.set_ylabel("phase (deg)")
    ax_p.set_xlabel("frequency (Hz)")
    ax_m.set_title(f"{title}: modal fit")
    ax_m.legend()
    return _save(fig, "fig_frf_fit")
