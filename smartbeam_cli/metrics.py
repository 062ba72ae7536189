"""Performance indices of one run (paper Tables 3-5), computed from a SimulationResult.

All indices are **sums over the N samples** ``k = 0..N-1``, not integrals:
the paper's Table 3 values are consistent only with sums (for Gaussian-like
errors, IAE^2 / (ISE * 2/pi) gives N = 1005-1072 samples, against the
1000 samples of its 10 s run at 0.01 s). Multiply by ``tau`` for the
integral approximation.
"""

from __future__ import annotations

import numpy as np

from smartbeam_cli.engine import SimulationResult

#: name -> (unit, definition); the order is the order of metrics.csv.
DEFINITIONS = {
    "observer_ise": ("V^2", "sum_k (yhat(k) - y(k))^2, yhat = C xhat(k), y = C x(k) true output"),
    "observer_iae": ("V", "sum_k |yhat(k) - y(k)|"),
    "innovation_ise": ("V^2", "sum_k (C xhat_prior(k) - y_meas(k))^2, prediction vs measurement "
                              "(over the samples with a measurement)"),
    "innovation_iae": ("V", "sum_k |C xhat_prior(k) - y_meas(k)|"),
    "state_error_rms": ("state units", "sqrt(mean_k ||xhat(k) - x(k)||^2) (NaN when the "
                                       "design model is not the plant)"),
    "output_ise": ("V^2", "sum_k y(k)^2, true controlled output"),
    "output_iae": ("V", "sum_k |y(k)|"),
    "max_abs_output": ("V", "max_k |y(k)|"),
    "max_abs_control": ("V", "max_k |u(k)|, u the drive applied to the plant"),
    "disturbance_estimate_rms_error": ("V", "sqrt(mean_k (dhat(k) - d(k))^2); NaN without dhat"),
    "n_samples": ("1", "N, number of samples summed"),
    "saturation_fraction": ("1", "share of the samples at which the actuator's saturation or "
                                 "rate limit changed the (delayed) command; 0 without limits"),
    "open_loop_output_ise": ("V^2", "sum_k y_ol(k)^2, y_ol the output with u = 0 (same plant, "
                                    "disturbance and initial state)"),
    "open_loop_output_iae": ("V", "sum_k |y_ol(k)|"),
    "open_loop_max_abs_output": ("V", "max_k |y_ol(k)|"),
    "attenuation_db": ("dB", "10 log10(open_loop_output_ise / output_ise); positive: the "
                             "control reduces the vibration"),
    "peak_attenuation_db": ("dB", "20 log10(open_loop_max_abs_output / max_abs_output)"),
}
#: The metrics every run has, whatever its excitation (those of DEFINITIONS).
BASE_METRICS = tuple(DEFINITIONS)


def segment_metric(i: int) -> str:
    """Name of the attenuation metric of excitation segment ``i`` (0-based)."""
    return f"segment_{i}_attenuation_db"


def rejected_metric(sensor: str) -> str:
    """Name of the gating metric of sensor ``sensor``."""
    return f"rejected_fraction_{sensor}"


def metric_names(n_segments: int, gated: tuple[str, ...] = ()) -> tuple[str, ...]:
    """Every metric of a run with ``n_segments`` excitation segments, in file order.

    ``gated`` names the sensors of a loop with gating, each with its rejected fraction.
    """
    return (BASE_METRICS + tuple(segment_metric(i) for i in range(n_segments))
            + tuple(rejected_metric(name) for name in gated))


def definition(name: str) -> tuple[str, str]:
    """``(unit, definition)`` of a metric, the per-segment ones included."""
    if name in DEFINITIONS:
        return DEFINITIONS[name]
    if name.startswith("rejected_fraction_"):
        return ("1", f"share of the samples at which gating left sensor "
                     f"{name.removeprefix('rejected_fraction_')} out of the fusion (it had a "
                     "reading, but its innovation failed the chi-square test)")
    i = name.removeprefix("segment_").removesuffix("_attenuation_db")
    return ("dB", f"10 log10 of the open-loop over the closed-loop sum y(k)^2 over the samples "
                  f"of excitation segment {i}")


def compute_metrics(result: SimulationResult) -> dict[str, float]:
    """Return every index of :func:`metric_names` for one run.

    The attenuation metrics compare the run with its open-loop baseline
    ``result.y_open_loop`` (:func:`smartbeam_cli.baseline.attenuation`).
    """
    from smartbeam_cli.baseline import attenuation, from_output, segment_bounds

    e_y = result.y_hat - result.y
    # With a design model other than the plant, x_hat and x live in different coordinates.
    e_x = (np.full_like(result.x, np.nan) if getattr(result, "separate_design", False)
           else result.x_hat - result.x)
    if np.all(np.isnan(result.d_hat)):
        d_rms = float("nan")
    else:
        d_rms = float(np.sqrt(np.mean((result.d_hat - result.d) ** 2)))
    y2 = result.y ** 2
    segment_ise = [float(np.sum(y2[a:b])) for a, b in segment_bounds(result.segment_ends)]
    base = from_output(result.y_open_loop, result.segment_ends, result.open_loop_stable)
    output_ise, max_abs_output = float(np.sum(y2)), float(np.max(np.abs(result.y)))
    output_iae = float(np.sum(np.abs(result.y)))
    versus = attenuation(output_ise, output_iae, max_abs_output, segment_ise, base,
                         result.open_loop)
    return {
        "observer_ise": float(np.sum(e_y**2)),
        "observer_iae": float(np.sum(np.abs(e_y))),
        "innovation_ise": float(np.nansum(result.innovation**2)),
        "innovation_iae": float(np.nansum(np.abs(result.innovation))),
        "state_error_rms": float(np.sqrt(np.mean(np.sum(e_x**2, axis=1)))),
        "output_ise": output_ise,
        "output_iae": output_iae,
        "max_abs_output": max_abs_output,
        "max_abs_control": float(np.max(np.abs(result.u))),
        "disturbance_estimate_rms_error": d_rms,
        "n_samples": float(len(result.t)),
        "saturation_fraction": float(result.saturation_fraction),
        **{k: float(v) for k, v in versus.items()},
        **({} if result.rejected_fraction is None else {
            rejected_metric(name): float(f)
            for name, f in zip(result.sensor_names, result.rejected_fraction, strict=True)}),
    }
