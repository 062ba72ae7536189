"""Independent end-to-end oracles: every recorded signal and metric against the equations.

What this file is for: correctness of the whole chain (drive -> sensors -> fusion ->
observer -> controller -> actuator -> plant -> metrics), not only "compiled engine =
reference engine". Each oracle rebuilds the loop from the paper's and README's equations
in this file, with numpy/scipy only. It reads from smartbeam only the discrete models (the
simulated plant's and the design model's Phi, Gamma, E_d, C; an uncertain beam's drawn
realisation), the drive d(k), the sensor rows and the conventional observer's Ke
(checked here against its placed eigenvalues); every other gain (the HOSM's
G_l and G_n from Eq. 8's closed form, the DSMC's F, gamma and feed-forward gain, the LQR,
the Kalman filter by scipy's DARE) is recomputed here from the equations. It never calls
smartbeam's step, simulate or metrics functions.

- ``recurrence_oracle``: a plain per-sample recurrence of the equations, for every
  observer x controller kind (nonlinear blocks included: the implicit super-twisting
  step written out from its definition, the DSMC switching term, saturation, rate
  limit and delay), and for the README's hardware chain (each converter, every fault
  kind, gating) and the plant kept apart from the design model (the finite-element
  beam under a reduced design, other coordinates, an uncertain beam's realisation).
- ``dlsim_oracle``: for the linear loops, the augmented closed loop [x; w] as one
  state-space model simulated by ``scipy.signal.dlsim``.
- the open loop: its exact discrete response (a convolution with the Markov
  parameters) and the analytic steady-state amplitude and phase |H(e^{jwT})| A.

The sensor noise is the same as the engines': ``numpy.random.default_rng(seed)
.standard_normal((N + 1, m)) * sqrt(R)`` (the draw the engines document: README,
"For developers", and ``SensorArray.draw_noise``'s docstring), so the comparison is
exact up to floating-point reordering.

Tolerance: 1e-9 of each signal's largest magnitude (metrics: 1e-9 relative). The two
engines already agree to ~1e-12; a recurrence summing its products in another order
differs by rounding (~1e-15 per step), amplified by the loop's slowest mode (|z| =
0.996, ~250 samples) to ~1e-12; 1e-9 leaves room for that and is far below any real
error (a wrong amplitude, sign or index moves signals by >1e-3 relative).

Two loops need more room, each said where it is set: the HOSM + DSMC loop with
converters (``QUANTISED_HOSM_RTOL``, 1e-6: it amplifies rounding to ~5e-8 in 300
samples, the engines differ from each other by as much).

Both engines meet the oracles on the loop shapes ``tests/test_batch.py`` and
``tests/test_physical.py`` compile already (the paper's beam, n = 4, with two sensors;
the 6-mode beam, n = 12, in the wide kernel): no new numba compilation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import scipy.signal

from smartbeam_cli.experiment import build, realisation, run
from smartbeam_cli.scenario import load_scenario

from .test_batch import OBSERVER_SETS

SCENARIO = "scenarios/paper/hosm_fused.yaml"
#: 1.5 s of each of the paper's two modes: 300 samples, enough for every branch below
#: (the tests count the branches they exercise).
SHORT = ("excitation=[{kind: sine, frequency: 5.5, amplitude: 0.4, duration: 1.5}, "
         "{kind: sine, frequency: 30.4, amplitude: 0.4, duration: 1.5}]")
ENGINES = ("reference", "compiled")
SIGNALS = ("x", "x_hat", "y", "y_hat", "u", "s", "d_hat", "innovation", "y_meas",
           "y_open_loop", "z")
RTOL = 1e-9

# Every observer variant of the engines' registry (tests/test_batch.py): a kind registered
# there meets these oracles too.
OBSERVERS = OBSERVER_SETS
CONTROLLERS = {
    "dsmc": [],
    "dsmc_linear": ["controller.eps_tau=0"],
    "lqr": ["controller={kind: lqr, r: 1e-3}"],
    "state_feedback": ["controller={kind: state_feedback, gain: [0.5, 0.1, 0.0, 0.2]}"],
    "none": ["controller={kind: none}"],
}
FEEDFORWARD = {
    "dsmc_measured": ["controller.feedforward=measured"],
    "dsmc_estimated": ["controller.feedforward=estimated"],
    "lqr_measured": ["controller={kind: lqr, q_state: 1e-3, r: 1e-3, feedforward: measured}"],
    "lqr_estimated": ["controller={kind: lqr, r: 1e-3, feedforward: estimated}"],
}
ESTIMATING = ("hosm", "kalman_walk", "kalman_sine_vector_prediction")
HARDWARE = {
    "saturation_slew": ["controller.limits={u_max: 0.03, slew_rate: 3}"],
    "delay": ["loop.delay=1"],
    "delay_saturation": ["loop.delay=1", "controller.limits={u_max: 0.08}"],
}
INPUTS = {"fused": [], "sensor_II": ["fusion={enabled: false, sensor: sensor_II}"]}
LINEAR_OBSERVERS = [o for o in OBSERVERS if not o.startswith("hosm")]
LINEAR_CONTROLLERS = ["dsmc_linear", "lqr", "state_feedback", "none"]


def experiment(*overrides, scenario=SCENARIO):
    return build(load_scenario(scenario, [SHORT, *overrides]))


# --- the equations ------------------------------------------------------------------------

def model(exp):
    """The observer's and controller's discrete model and the measurement set-up.

    ``(Phi, Gamma, E, C, S, R, omega, vector)``: the design model's matrices (the plant's
    unless ``design_model:`` is given), the sensors' rows as the observer sees them, the
    noise variances, the observer input's weights and whether it reads every sensor.
    """
    sc, pl = exp.scenario, exp.loop.model
    Phi, Gam, E, C = pl.Phi, pl.Gamma[:, 0], pl.E_d[:, 0], pl.C[0]
    R = np.array([s.variance for s in sc.sensors])
    S = np.asarray(exp.loop.model_rows, dtype=float)
    if sc.plant.model == "matrices" and exp.loop.design is None:
        # Every sensor of a matrices plant without a row of its own measures C.
        np.testing.assert_allclose(S, np.vstack([C] * len(R)), rtol=0, atol=1e-12)
    names = [s.name for s in sc.sensors]
    if sc.fusion.enabled:
        omega = (1 / R) / np.sum(1 / R)  # Eq. 13-14: inverse-variance weights
    else:
        omega = np.eye(len(R))[names.index(sc.fusion.sensor)]
    vector = sc.observer.kind == "kalman" and sc.observer.measurement == "vector"
    return Phi, Gam, E, C, S, R, omega, vector


def plant_model(exp):
    """``(Phi, Gamma, E, C, S)`` of the simulated plant and the sensors' rows on it."""
    pl = exp.loop.plant
    return pl.Phi, pl.Gamma[:, 0], pl.E_d[:, 0], pl.C[0], np.asarray(exp.loop.sensors.rows)


def initial_conditions(sc, n_plant, n_model):
    """x(0) and x_hat(0) as the scenario gives them (zeros by default)."""
    x0 = sc.plant.initial_state or [0.0] * n_plant
    xh0 = sc.observer.initial_estimate or [0.0] * n_model
    return np.array(x0, dtype=float), np.array(xh0, dtype=float)


def separate_design(sc):
    """The observer's model is not the simulated plant: a ``design_model:``, or the
    nominal beam of an uncertain one (README), so x_hat has no state error."""
    return sc.design_model is not None or (sc.plant.model == "beam"
                                           and sc.plant.uncertainty is not None)


def front_end(sc, samples):
    """Each sensor's faults and converter, by the README's definitions ("Scenario format").

    A fault acts on samples round(start / tau) <= k < round((start + duration) / tau);
    returns (offset, noise scale, stuck, present), each (samples, m), and the converters'
    steps and ranges (step 0: none).
    """
    tau, m = sc.plant.tau, len(sc.sensors)
    offset, scale = np.zeros((samples, m)), np.ones((samples, m))
    stuck, present = np.zeros((samples, m), bool), np.ones((samples, m), bool)
    step, full = np.zeros(m), np.full(m, np.inf)
    for i, sensor in enumerate(sc.sensors):
        if sensor.adc is not None:
            step[i] = 2 * sensor.adc.range / 2**sensor.adc.bits
            full[i] = sensor.adc.range
        for f in sensor.faults:
            for k in range(samples):
                if not round(f.start / tau) <= k < round((f.start + f.duration) / tau):
                    continue
                if f.kind == "bias":
                    offset[k, i] += f.value
                elif f.kind == "drift":
                    offset[k, i] += f.rate * (k * tau - f.start)
                elif f.kind == "noise_burst":
                    scale[k, i] *= math.sqrt(f.factor)  # the variance times factor
                elif f.kind == "stuck":
                    stuck[k, i] = True
                elif f.kind == "dropout":
                    present[k, i] = False
                else:
                    raise AssertionError(f"fault kind {f.kind!r} has no oracle")
    return offset, scale, stuck, present, step, full


def converter(z, step, full):
    """Mid-tread quantisation to the nearest level (halves to even), then clipping."""
    return np.array([min(max(q * round(v / q), -r), r) if q > 0 else v
                     for v, q, r in zip(z, step, full, strict=True)])


def segment_ends(sc):
    return tuple(np.cumsum([int(round(s.duration / sc.plant.tau)) for s in sc.excitation]))


def hosm_gains(Phi, E, c, A22s):
    """Eq. 8 in closed form: G_n = E / (c E), G_l = (Phi - A22s I) G_n.

    From T E = [0; c E] and c T^-1 = [0 1]: T^-1 e_n = E / (c E), and
    T^-1 [A12; A22] = Phi T^-1 e_n, so G_l = T^-1 [A12; A22 - A22s] = (Phi - A22s) G_n.
    """
    Gn = E / (c @ E)
    return (Phi - A22s * np.eye(len(E))) @ Gn, Gn


def kalman_design(spec, Phi, Gam, E, rows, R, d, tau):
    """Aw, Bw, H, the current-form gain M, Dprev, Dff and the prior covariance P, from
    the DARE (scipy)."""
    n = len(Gam)
    pv = float(np.mean(d**2)) if spec.process_variance == "auto" else spec.process_variance
    Q = pv * np.outer(E, E) + (spec.state_variance or 0.0) * np.eye(n)
    if spec.disturbance == "none":
        Ad, h = np.zeros((0, 0)), np.zeros(0)
    elif spec.disturbance == "random_walk":
        Ad, h = np.ones((1, 1)), np.ones(1)
    else:
        th = 2 * math.pi * spec.frequency * tau
        Ad, h = np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]]), \
            np.array([1.0, 0.0])
    q = len(h)
    Aw = np.block([[Phi, np.outer(E, h)], [np.zeros((q, n)), Ad]])
    Bw = np.concatenate([Gam, np.zeros(q)])
    H = np.hstack([rows, np.zeros((len(rows), q))])
    Qw = scipy.linalg.block_diag(Q, (spec.disturbance_variance or 0.0) * np.eye(q))
    Rm = np.diag(R)
    if len(rows) > 1 and np.allclose(rows, rows[0]):
        # Equal rows: the filter sees them only through H^T R^-1 H (one merged row).
        P = scipy.linalg.solve_discrete_are(Aw.T, H[:1].T, Qw,
                                            np.array([[1 / np.sum(1 / R)]]))
    else:
        P = scipy.linalg.solve_discrete_are(Aw.T, H.T, Qw, Rm)
    M = P @ H.T @ np.linalg.inv(H @ P @ H.T + Rm)
    if q:
        Dff = np.concatenate([np.zeros(n), h])
        Dprev = np.concatenate([np.zeros(n), h @ np.linalg.inv(Ad)])
    else:
        Dff = Dprev = None
    return Aw, Bw, H, M, Dprev, Dff, P


def controller_law(exp, Phi, Gam, E, C):
    """(Kx, gamma, c, g_d, feedforward): u = Kx x_hat + gamma sgn(c x_hat) + g_d d_ff."""
    spec = exp.scenario.controller
    n = len(Gam)
    if spec.kind == "dsmc":
        c = np.asarray(spec.c, dtype=float)
        cG = c @ Gam
        F = -(c @ Phi - c + spec.q_tau * c) / cG  # Eq. 19
        return F, -spec.eps_tau / cG, c, -(c @ E) / cG, spec.feedforward  # Eq. 19-20
    if spec.kind == "lqr":
        Q = spec.q_output * np.outer(C, C) + spec.q_state * np.eye(n)
        P = scipy.linalg.solve_discrete_are(Phi, Gam[:, None], Q, np.array([[spec.r]]))
        S = spec.r + Gam @ P @ Gam
        return -(Gam @ P @ Phi) / S, 0.0, None, -(Gam @ P @ E) / S, spec.feedforward
    if spec.kind == "state_feedback":
        return -np.asarray(spec.gain, dtype=float), 0.0, None, 0.0, "none"
    return np.zeros(n), 0.0, None, 0.0, "none"


def super_twisting(e_free, z, tau, lam, W, rho):
    """The implicit super-twisting step, from its defining equations (branch returned).

    e = e_free + tau v, v = -lam |e|^rho sigma + z', z' = z - tau W sigma,
    sigma in Sgn(e). With w = e_free + tau z: |w| <= tau^2 W gives e = 0 and
    sigma = w / (tau^2 W); else sigma = sgn(w) and r = |e| solves
    r + tau lam r^rho = |w| - tau^2 W.
    """
    w = e_free + tau * z
    dead = tau * tau * W
    if abs(w) <= dead:
        sigma, e = w / dead, 0.0
    else:
        sigma = math.copysign(1.0, w)
        b = abs(w) - dead
        r = scipy.optimize.brentq(lambda r: r + tau * lam * r**rho - b, 0.0, b, xtol=1e-300,
                                  rtol=1e-15, maxiter=500)
        e = sigma * r
    z_new = z - tau * W * sigma
    v = (e - e_free) / tau
    # The step satisfies its own equations (checked here, not assumed):
    assert abs(e - (e_free + tau * (-lam * abs(e) ** rho * sigma + z_new))) <= 1e-12 * max(
        abs(w), 1e-300)
    return v, z_new, abs(w) <= dead


def linear_observer(exp, Phi, Gam, E, S, R, omega, vector, row):
    """``(Aw, Bw, H, M, G, Dprev, Dff, P)`` of a conventional or Kalman observer, from its
    equations (the recurrence and the dlsim oracle share it; P None without covariance)."""
    o, sc, n = exp.scenario.observer, exp.scenario, len(Gam)
    if o.kind == "luenberger":
        Ke = exp.loop.observer.Ke
        # Ke is read from the design; its defining property is checked here.
        np.testing.assert_allclose(np.sort(np.linalg.eigvals(Phi - np.outer(Ke, row)).real),
                                   np.sort(np.asarray(o.poles, dtype=float)), atol=1e-9)
        return Phi, Gam, row[None, :], np.zeros((n, 1)), Ke[:, None], None, None, None
    rows = S if vector else row[None, :]
    Rv = R if vector else np.array([1 / np.sum(1 / R) if sc.fusion.enabled
                                    else R[np.argmax(omega)]])
    Aw, Bw, H, M, Dprev, Dff, P = kalman_design(o, Phi, Gam, E, rows, Rv, exp.disturbance,
                                                  sc.plant.tau)
    if o.form == "prediction":
        M, G = np.zeros_like(M), Aw @ M  # L = Aw M
    else:
        G = np.zeros_like(M)
    return Aw, Bw, H, M, G, Dprev, Dff, P


def recurrence_oracle(exp, seed, plant=None):
    """Every recorded signal of one run, by the per-sample equations (module docstring).

    The plant (its own matrices and sensor rows) and the observer and controller (the
    design model's) are kept apart, and each reading passes the README's hardware chain:
    z = c x + s n + a, the converter, a stuck sensor's hold, a dropout, the gating test
    against the observer's prediction, fusion renormalised over the readings in use.
    ``plant``: the experiment whose plant is simulated (an uncertain beam's realisation),
    by default ``exp``, whose model the observer and the controller are designed on.
    """
    sc = exp.scenario
    Phi, Gam, E, C, S, R, omega, vector = model(exp)
    Phi_p, Gam_p, E_p, C_p, S_p = plant_model(exp if plant is None else plant)
    n, m, tau = len(Gam), len(R), sc.plant.tau
    d = exp.disturbance
    N = len(d)
    noise = np.random.default_rng(seed).standard_normal((N + 1, m)) * np.sqrt(R)
    offset, scale, stuck, present, step, full = front_end(sc, N + 1)
    o = sc.observer
    if vector:
        yw = (1 / R) / np.sum(1 / R)  # what is recorded as y_meas (README)
    else:
        yw = omega
    row = yw @ S
    P = None
    if o.kind == "hosm":
        Gl, Gn = hosm_gains(Phi, E, row, o.A22s)
        CE = row @ E
    else:
        Aw, Bw, H, M, G, Dprev, Dff, P = linear_observer(exp, Phi, Gam, E, S, R, omega,
                                                         vector, row)
    gating = sc.fusion.gating
    if gating is not None:  # S_i = R_i + c_i P c_i^T, R_i alone without a covariance
        Sg = R + (0.0 if P is None else np.einsum("ij,jk,ik->i", S, P[:n, :n], S))
    Kx, gamma, c, g_d, ff = controller_law(exp, Phi, Gam, E, C)
    lim = getattr(sc.controller, "limits", None)
    u_max = math.inf if lim is None or lim.u_max is None else lim.u_max
    du = math.inf if lim is None or lim.slew_rate is None else lim.slew_rate * tau
    delay = sc.loop.delay

    out = {k: np.full(N, np.nan) for k in ("y", "y_hat", "u", "u_cmd", "s", "d_hat",
                                           "innovation", "y_meas")}
    out["x"], out["x_hat"], out["z"] = np.zeros((N, len(Gam_p))), np.zeros((N, n)), \
        np.zeros((N, m))
    x0, xh0 = initial_conditions(sc, len(Gam_p), n)
    x = x0.copy()
    if o.kind == "hosm":
        w, zint = xh0.copy(), 0.0
    else:
        w = np.concatenate([xh0, np.zeros(len(Aw) - n)])
    queue, last = [0.0] * delay, 0.0
    branches = {"inside": 0, "outside": 0, "s+": 0, "s-": 0, "sat": 0, "slew": 0,
                "clipped": 0, "held": 0, "none_used": 0, "rejected_at_N": 0}
    rejected = np.zeros(m)
    held = np.zeros(m)  # each sensor's last reading (0 V before the first)
    d_est = 0.0
    for k in range(N + 1):
        raw = S_p @ x + scale[k] * noise[k] + offset[k]
        z = converter(raw, step, full)
        branches["clipped"] += int(np.sum(np.abs(raw) > full))
        live = z
        z = np.where(stuck[k], held, z)
        branches["held"] += int(np.sum(stuck[k] & (z != live)))
        held = np.where(present[k], z, held)
        prior = w[:n].copy()
        accepted = np.ones(m, bool)
        if gating is not None:
            accepted = (z - S @ prior) ** 2 <= gating.threshold * Sg
            if k < N:
                rejected += present[k] & ~accepted
            else:  # the extra measurement after the last sample (for d_hat(N-1)) is gated
                branches["rejected_at_N"] += int(np.sum(present[k] & ~accepted))
        use = present[k] & accepted
        wts = np.where(use, yw, 0.0)
        ym = float(np.where(use, z, 0.0) @ wts / wts.sum()) if wts.sum() > 0 else math.nan
        if vector:
            mu, mask = np.where(use, z, 0.0), use
        else:
            mu, mask = np.array([ym]), np.array([math.isfinite(ym)])
        branches["none_used"] += k < N and not mask.any()
        if o.kind == "hosm":
            if mask[0]:
                v, zint, inside = super_twisting(row @ prior - ym, zint, tau, o.lam, o.W,
                                                 o.rho)
                branches["inside" if inside else "outside"] += k < N
                xh = prior + tau * v * Gn
            else:  # no measurement: no injection, the integral term holds
                xh = prior
            if k > 0:
                out["d_hat"][k - 1] = tau * zint / CE  # the equivalent injection
            d_est = out["d_hat"][k - 1] if k > 0 else 0.0
        else:
            innov = np.where(mask, mu - H @ w, 0.0)  # a missing channel corrects nothing
            wh = w + M @ innov
            xh = wh[:n]
            if Dprev is not None:
                if k > 0:
                    out["d_hat"][k - 1] = Dprev @ wh
                d_est = Dff @ wh
        if k == N:
            break
        out["x"][k], out["x_hat"][k] = x, xh
        out["z"][k] = np.where(present[k], z, np.nan)
        out["y"][k], out["y_hat"][k], out["y_meas"][k] = C_p @ x, C @ xh, ym
        out["innovation"][k] = row @ prior - ym
        d_ff = {"measured": d[k], "estimated": d_est}.get(ff, 0.0)
        sw = 0.0
        if c is not None:
            out["s"][k] = c @ xh
            sw = gamma * np.sign(out["s"][k])
            branches["s+" if out["s"][k] > 0 else "s-"] += 1
        ucmd = Kx @ xh + sw + g_d * d_ff
        out["u_cmd"][k] = ucmd
        queue.append(ucmd)
        delayed = queue.pop(0)
        u = min(max(delayed, last - du), last + du)
        branches["slew"] += u != delayed
        u2 = min(max(u, -u_max), u_max)
        branches["sat"] += u2 != u
        last = u = u2
        out["u"][k] = u
        if o.kind == "hosm":
            e_y = row @ xh - ym if mask[0] else 0.0
            w = Phi @ xh + Gam * u - Gl * e_y  # Eq. 6, discrete
        else:
            w = Aw @ wh + Bw * u - G @ np.where(mask, H @ wh - mu, 0.0)
        x = Phi_p @ x + Gam_p * u + E_p * d[k]
    # The open-loop baseline: the same plant, drive and x(0), u = 0.
    xo, yo = x0.copy(), np.zeros(N)
    for k in range(N):
        yo[k] = C_p @ xo
        xo = Phi_p @ xo + E_p * d[k]
    out["y_open_loop"] = yo
    out["rejected"] = rejected / N if gating is not None else None
    out["separate"] = separate_design(sc)
    return out, branches


def readme_metrics(sig, sc, open_loop):
    """Every metric by the README's definitions (section "Metrics")."""
    y, yo = sig["y"], sig["y_open_loop"]
    ends = segment_ends(sc)
    starts = (0, *ends[:-1])

    def db(a, b, p=10):
        if a == 0 and b == 0:
            return 0.0
        return p * math.log10(a / b) if b else math.inf

    out = {
        "observer_ise": np.sum((sig["y_hat"] - y) ** 2),
        "observer_iae": np.sum(np.abs(sig["y_hat"] - y)),
        # Over the samples with a measurement (none when every sensor is out).
        "innovation_ise": np.nansum(sig["innovation"] ** 2),
        "innovation_iae": np.nansum(np.abs(sig["innovation"])),
        # x_hat in another model's coordinates has no state error.
        "state_error_rms": math.nan if sig["separate"] else np.sqrt(np.mean(np.sum(
            (sig["x_hat"] - sig["x"]) ** 2, axis=1))),
        "output_ise": np.sum(y**2), "output_iae": np.sum(np.abs(y)),
        "max_abs_output": np.max(np.abs(y)), "max_abs_control": np.max(np.abs(sig["u"])),
        "disturbance_estimate_rms_error": (
            math.nan if np.all(np.isnan(sig["d_hat"]))
            else np.sqrt(np.mean((sig["d_hat"] - sig["d"]) ** 2))),
        "n_samples": len(y),
        "saturation_fraction": np.mean(sig["u"] != np.concatenate(
            [np.zeros(sc.loop.delay), sig["u_cmd"]])[: len(y)]),
        "open_loop_output_ise": np.sum(yo**2), "open_loop_output_iae": np.sum(np.abs(yo)),
        "open_loop_max_abs_output": np.max(np.abs(yo)),
    }
    out["attenuation_db"] = db(out["open_loop_output_ise"], out["output_ise"])
    out["peak_attenuation_db"] = db(out["open_loop_max_abs_output"], out["max_abs_output"], 20)
    for i, (a, b) in enumerate(zip(starts, ends, strict=True)):
        out[f"segment_{i}_attenuation_db"] = db(np.sum(yo[a:b] ** 2), np.sum(y[a:b] ** 2))
    if sig.get("rejected") is not None:
        for name, f in zip([s.name for s in sc.sensors], sig["rejected"], strict=True):
            out[f"rejected_fraction_{name}"] = f
    if open_loop:
        assert np.allclose(y, yo, rtol=0, atol=1e-12 * np.max(np.abs(yo)))
    return {k: float(v) for k, v in out.items()}


def assert_matches(result, metrics, sig, sc, open_loop, rtol=RTOL):
    for name in SIGNALS:
        got, want = np.asarray(getattr(result, name), float), np.asarray(sig[name], float)
        assert got.shape == want.shape, name
        assert np.array_equal(np.isnan(got), np.isnan(want)), f"{name}: NaN pattern"
        if np.all(np.isnan(want)):
            continue
        scale = max(np.nanmax(np.abs(want)), 1e-300)
        err = np.nanmax(np.abs(got - want))
        assert err <= rtol * scale, f"{name}: off by {err:.3g} (scale {scale:.3g})"
    N = len(sig["y"])
    np.testing.assert_allclose(result.t, np.arange(N) * sc.plant.tau, rtol=1e-15, atol=0)
    assert result.open_loop == (sc.controller.kind == "none")
    lim = getattr(sc.controller, "limits", None)
    assert result.actuated == (sc.loop.delay > 0 or (lim is not None and (
        lim.u_max is not None or lim.slew_rate is not None)))  # u_cmd gets a column
    # The command before delay and limits (u itself above).
    np.testing.assert_allclose(result.u_command, sig["u_cmd"], rtol=0,
                               atol=rtol * max(np.max(np.abs(sig["u_cmd"])), 1e-300))
    want = readme_metrics({**sig, "d": result.d}, sc, open_loop)
    assert set(metrics) == set(want)
    for name, value in want.items():
        if math.isnan(value):
            assert math.isnan(metrics[name]), name
        elif name.endswith("_db"):
            assert metrics[name] == pytest.approx(value, abs=10 * rtol), name
        else:
            assert metrics[name] == pytest.approx(value, rel=rtol, abs=1e-300), name


def check_against_recurrence(overrides, seed=3, scenario=SCENARIO, rtol=RTOL, exact_z=False):
    """Both engines against one recurrence oracle; returns each engine's result.

    ``exact_z``: every reading must be the very level the oracle's converter gives.
    """
    exp = experiment(*overrides, scenario=scenario)
    sig, branches = recurrence_oracle(exp, seed, realisation(exp, seed))
    results = {}
    for engine in ENGINES:
        result, metrics = run(exp, seed, engine=engine)
        np.testing.assert_array_equal(result.d, exp.disturbance)
        assert_matches(result, metrics, sig, exp.scenario,
                       exp.scenario.controller.kind == "none", rtol)
        if exact_z:
            np.testing.assert_array_equal(result.z, sig["z"])
        results[engine] = result
    return exp, results, branches


# --- the recurrence oracle: every observer x controller -----------------------------------

def _observer_controller_combos():
    # rho != 1/2 (a bisection in the reference loop, 10x slower) with two controllers only.
    return [(o, c) for o in OBSERVERS for c in CONTROLLERS
            if o != "hosm_rho" or c in ("dsmc", "none")]


@pytest.mark.parametrize("obs,ctrl", _observer_controller_combos())
def test_every_observer_and_controller_meets_the_recurrence(obs, ctrl):
    _, results, br = check_against_recurrence(OBSERVERS[obs] + CONTROLLERS[ctrl])
    if obs.startswith("hosm"):
        # Both branches of the implicit step: exact sliding and the reaching phase.
        assert br["inside"] > 0 and br["outside"] > 0, br
    if ctrl == "dsmc":
        assert br["s+"] > 0 and br["s-"] > 0, br  # the switching term takes both signs
    if ctrl != "none":
        assert np.max(np.abs(results["reference"].u)) > 1e-3  # the control acts


@pytest.mark.parametrize("obs", ["hosm", "luenberger", "kalman"])
def test_single_sensor_input_meets_the_recurrence(obs):
    check_against_recurrence(OBSERVERS[obs] + INPUTS["sensor_II"])


def _feedforward_combos():
    out = [(o, f) for o in ("hosm", "luenberger", "kalman_vector") for f in FEEDFORWARD
           if f.endswith("measured")]
    out += [(o, f) for o in ESTIMATING for f in FEEDFORWARD if f.endswith("estimated")]
    return out


@pytest.mark.parametrize("obs,ff", _feedforward_combos())
def test_every_feedforward_meets_the_recurrence(obs, ff):
    check_against_recurrence(OBSERVERS[obs] + FEEDFORWARD[ff])


@pytest.mark.parametrize("hw", HARDWARE)
@pytest.mark.parametrize("obs,ctrl", [("hosm", "dsmc"), ("kalman", "lqr")])
def test_actuator_limits_and_delay_meet_the_recurrence(obs, ctrl, hw):
    _, results, br = check_against_recurrence(OBSERVERS[obs] + CONTROLLERS[ctrl]
                                              + HARDWARE[hw])
    result = results["compiled"]
    if "saturation" in hw:
        assert br["sat"] > 0, br
        assert result.saturation_fraction > 0
    if "slew" in hw:
        assert br["slew"] > 0, br
    if "delay" in hw:
        # u(k) is the command of k - 1 (here unlimited in between).
        j = np.flatnonzero(np.abs(result.u_command[:-1]) < 0.05)
        np.testing.assert_allclose(result.u[j + 1], result.u_command[j], rtol=0, atol=1e-15)


def test_a_longer_delay_through_both_limits_meets_the_recurrence():
    """Three samples of delay, then the rate limit and the saturation, with the LQG (two
    samples already destabilise HOSM + DSMC: x reaches 1e41)."""
    _, results, br = check_against_recurrence(
        OBSERVERS["kalman"] + CONTROLLERS["lqr"]
        + ["loop.delay=3", "controller.limits={u_max: 0.03, slew_rate: 3}"])
    result = results["compiled"]
    assert br["sat"] > 0 and br["slew"] > 0, br
    assert (result.u[:3] == 0).all()  # nothing reaches the plant before sample 3


# Each sensor's converter, every fault kind, and gating: the README's hardware chain,
# against the recurrence. The windows start and end off the sample grid (0.497 s is
# sample 49.7: rounded to 50), a drift starts after its first sample (negative there),
# two faults overlap on sensor II, sensor I is stuck from the start (at 0 V), a stuck
# fault starts where a dropout ends (it holds the reading before the dropout), no sensor
# reads from 1.6 to 1.8 s, and a bias covers the last 0.1 s and the extra measurement
# after it (gated too: it gives d_hat(N-1)).
FAULTS = [
    "sensors.0.faults=[{kind: stuck, start: 0.0, duration: 0.05}, "
    "{kind: bias, start: 0.497, duration: 0.5, value: 0.02}, "
    "{kind: stuck, start: 1.2, duration: 0.3}, {kind: dropout, start: 1.6, duration: 0.2}, "
    "{kind: noise_burst, start: 2.2, duration: 0.4, factor: 25}, "
    "{kind: bias, start: 2.9, duration: 0.5, value: 0.05}]",
    "sensors.1.faults=[{kind: drift, start: 0.303, duration: 0.8, rate: 0.02}, "
    "{kind: bias, start: 0.6, duration: 0.3, value: -0.01}, "
    "{kind: dropout, start: 1.0, duration: 1.0}, {kind: stuck, start: 2.0, duration: 0.2}]",
]
#: 8 bits over +/-50 mV (a 0.39 mV step), 6 bits over +/-10 mV (clips the peaks).
ADC = ["sensors.0.adc={bits: 8, range: 0.05}", "sensors.1.adc={bits: 6, range: 0.01}"]
FRONT_END = {
    "adc": ADC,
    "faults": FAULTS,
    "adc_faults": [*ADC, *FAULTS],  # the order: c x + s n + a, then the converter, the hold
    "gated": [*FAULTS, "fusion.gating={threshold: 100}"],
}
# The conventional observer with the LQR: with DSMC its loop diverges under the converters
# (docs/testing.md: its state passes any bound within 4 s), which no oracle can follow.
FRONT_END_LOOPS = {"hosm": "dsmc", "luenberger": "lqr", "kalman": "lqr",
                   "kalman_walk": "lqr", "kalman_vector": "lqr", "kalman_vector_walk": "lqr"}
#: The observers of these loops: the registry's, and a vector filter with a disturbance
#: model (its extra measurement after the last sample reads every sensor, faults and all;
#: the fused filter with one, kalman_walk, reads their renormalised fusion: the HOSM's
#: integral term sees only the sign of its error there).
FRONT_END_OBSERVERS = {**OBSERVERS, "kalman_vector_walk": [
    "observer={kind: kalman, measurement: vector, disturbance: random_walk, "
    "disturbance_variance: 1e-4}"]}
#: The HOSM + DSMC loop with converters amplifies rounding (1e-14 at sample 150 grows to
#: 5e-8 of the state's scale by sample 300; the two engines differ from each other by as
#: much), though every reading is the same level in all three (asserted): its tolerance
#: is 1e-6.
QUANTISED_HOSM_RTOL = 1e-6
#: With a covariance (Kalman) the test is the chi-square one at 3 sigma, with a state
#: variance that makes c P c^T 1-3 times R (so that any other P, the posterior one say,
#: changes decisions); the HOSM and conventional observers' S_i is R_i alone, so their
#: threshold leaves room for their prediction error (README).
KALMAN_GATING = ["fusion.gating={threshold: 9}", "observer.state_variance=1e-6"]


@pytest.mark.parametrize("fe", FRONT_END)
@pytest.mark.parametrize("obs", FRONT_END_LOOPS)
def test_converters_faults_and_gating_meet_the_recurrence(obs, fe):
    extra = KALMAN_GATING if fe == "gated" and obs.startswith("kalman") else []
    quantised = fe.startswith("adc")
    # The paper's HOSM + DSMC loop diverges under converters and faults together (|x|
    # passes 5e14 within 1.5 s): a failed run since runs have a divergence bound, which
    # no oracle follows. With the LQR the same front end keeps |x| within 0.02.
    controller = "lqr" if (obs, fe) == ("hosm", "adc_faults") else FRONT_END_LOOPS[obs]
    exp, results, br = check_against_recurrence(
        FRONT_END_OBSERVERS[obs] + CONTROLLERS[controller] + FRONT_END[fe] + extra,
        rtol=QUANTISED_HOSM_RTOL if quantised and obs == "hosm" else RTOL,
        exact_z=quantised)
    result = results["compiled"]
    if quantised:
        assert br["clipped"] > 0, br
        for i, step in enumerate((2 * 0.05 / 2**8, 2 * 0.01 / 2**6)):  # on each grid
            z = result.z[:, i][~np.isnan(result.z[:, i])]
            np.testing.assert_allclose(z / step, np.rint(z / step), rtol=0, atol=1e-9)
    if fe != "adc":
        assert br["held"] > 0 and br["none_used"] > 0, br
        assert np.isnan(result.z[100:200, 1]).all() and np.isnan(result.y_meas[160:180]).all()
        # Sensor II's stuck fault (2.0-2.2 s) holds its last reading, that of 0.99 s;
        # sensor I, stuck from the start, reads 0 V until 0.05 s.
        assert (result.z[200:220, 1] == result.z[99, 1]).all()
        assert (result.z[:5, 0] == 0.0).all() and (result.z[5:10, 0] != 0.0).any()
    if fe == "gated":
        rejected = result.rejected_fraction
        assert rejected is not None and 0 < rejected[0] < 1, rejected
        assert br["rejected_at_N"] > 0, br  # the extra measurement is gated, not counted


@pytest.mark.parametrize("fe", ["faults", "gated"])
def test_a_single_faulty_sensor_meets_the_recurrence(fe):
    """Sensor II alone: while it drops out (1-2 s) the observer predicts only; gated at
    9 R, its drift and bias are left out too."""
    extra = ["fusion.gating={threshold: 9}"] if fe == "gated" else []
    _, results, br = check_against_recurrence(OBSERVERS["hosm"] + INPUTS["sensor_II"]
                                              + FRONT_END[fe] + extra)
    assert br["none_used"] >= 100, br
    assert np.isnan(results["reference"].innovation[100:200]).all()
    if fe == "gated":
        assert results["compiled"].rejected_fraction[1] > 0


def test_every_registered_kind_meets_an_oracle():
    """A controller kind or fault kind registered without a case here fails: the oracles
    grow with the registries (the observers' variants come from them already)."""
    from smartbeam_cli.controllers import CONTROLLERS as REGISTERED
    from smartbeam_cli.faults import KINDS
    from smartbeam_cli.observers import OBSERVERS as REGISTERED_OBSERVERS

    kinds = {experiment(*CONTROLLERS[c]).scenario.controller.kind for c in CONTROLLERS}
    assert kinds == set(REGISTERED)
    assert {experiment(*FRONT_END_OBSERVERS[o]).scenario.observer.kind
            for o in FRONT_END_LOOPS} == set(
        REGISTERED_OBSERVERS)
    faults = {f.kind for sensor in experiment(*FAULTS).scenario.sensors for f in sensor.faults}
    assert faults == set(KINDS)


def test_hosm_gains_are_eq8():
    """G_l, G_n of the design equal Eq. 8's closed form, and place the error eigenvalues."""
    exp = experiment()
    Phi, Gam, E, C, *_ = model(exp)
    Gl, Gn = hosm_gains(Phi, E, C, 0.05)
    np.testing.assert_allclose(exp.loop.observer.Gl, Gl, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(exp.loop.observer.Gn, Gn, rtol=1e-9, atol=1e-12)
    # Phi - G_l c has eigenvalues A22s and the invariant zeros of (Phi, E, c), the
    # zeros of c (zI - Phi)^-1 E (numerator of scipy's transfer function).
    num, _ = scipy.signal.ss2tf(Phi, E[:, None], C[None, :], np.zeros((1, 1)))
    zeros = np.roots(np.trim_zeros(num[0], "f"))
    want = np.sort_complex(np.concatenate([zeros, [0.05]]))
    got = np.sort_complex(np.linalg.eigvals(Phi - np.outer(Gl, C)))
    np.testing.assert_allclose(got, want, atol=1e-8)


@pytest.mark.parametrize("start", ["growing", "kicked"])
@pytest.mark.parametrize("engine", ENGINES)
def test_the_state_bound_stops_the_run_at_the_first_sample_beyond_it(engine, start):
    """plant.state_bound: the run stops at the first k with |x_hat(k)| or |x(k+1)| above
    it (README), and says which block and when. "kicked": x(0) = 0.1 and the estimate 0,
    so the plant's next state is the first beyond 0.05."""
    from smartbeam_cli.errors import SimulationError

    extra = ["plant.initial_state=[0.1, 0.0, 0.0, 0.0]"] if start == "kicked" else []
    sig, _ = recurrence_oracle(experiment(*extra), 3)
    x_next = np.vstack([sig["x"][1:], np.full((1, sig["x"].shape[1]), np.nan)])
    bound = 0.05 if start == "kicked" else 0.5 * float(np.max(np.abs(sig["x"])))
    k = int(np.argmax(np.nanmax(np.abs(np.hstack([sig["x_hat"], x_next])), axis=1) > bound))
    block = "observer (state estimate)" if np.max(np.abs(sig["x_hat"][k])) > bound else \
        "plant (state)"
    if start == "kicked":
        assert (k, block) == (0, "plant (state)")
    bounded = experiment(*extra, f"plant.state_bound={bound!r}")
    with pytest.raises(SimulationError) as err:
        run(bounded, 3, engine=engine)
    assert f"sample {k} (t = {k * 0.01:.6g} s): {block} exceeds the bound" in str(err.value)


# --- the linear loops as one state-space model (scipy.signal.dlsim) -----------------------

def dlsim_oracle(exp, seed, plant=None):
    """The linear loop [x; w] driven by [d; noise], simulated by scipy.signal.dlsim.

    x is the plant's state (its own matrices and sensor rows), w the observer's (the
    design model's); ``plant`` as for :func:`recurrence_oracle`.
    """
    sc = exp.scenario
    Phi, Gam, E, C, S, R, omega, vector = model(exp)
    Phi_p, Gam_p, E_p, C_p, S_p = plant_model(exp if plant is None else plant)
    n, m, n_p = len(Gam), len(R), len(Gam_p)
    d = exp.disturbance
    N = len(d)
    noise = np.random.default_rng(seed).standard_normal((N + 1, m)) * np.sqrt(R)
    yw = (1 / R) / np.sum(1 / R) if vector else omega
    row = yw @ S
    Aw, Bw, H, M, G, Dprev, Dff, _ = linear_observer(exp, Phi, Gam, E, S, R, omega, vector,
                                                     row)
    Kx, gamma, c, g_d, ff = controller_law(exp, Phi, Gam, E, C)
    assert gamma == 0.0
    nw = len(Aw)
    Wm = np.eye(m) if vector else omega[None, :]  # measurement mu = Wm z
    # xi = [x; w], v = [d; n_1..n_m]. Each quantity as (row block on xi, on v).
    mu_xi, mu_v = np.hstack([Wm @ S_p, np.zeros((len(Wm), nw))]), np.hstack(
        [np.zeros((len(Wm), 1)), Wm])
    wh_xi = np.hstack([np.zeros((nw, n_p)), np.eye(nw)]) + M @ (mu_xi - np.hstack(
        [np.zeros((len(H), n_p)), H]))
    wh_v = M @ mu_v
    dff_xi, dff_v = np.zeros((1, n_p + nw)), np.zeros((1, 1 + m))
    if ff == "measured":
        dff_v[0, 0] = 1.0
    elif ff == "estimated":
        dff_xi, dff_v = Dff @ wh_xi, Dff @ wh_v
    u_xi = Kx @ wh_xi[:n] + g_d * dff_xi
    u_v = Kx @ wh_v[:n] + g_d * dff_v
    u_xi, u_v = np.atleast_2d(u_xi), np.atleast_2d(u_v)
    A = np.vstack([np.hstack([Phi_p, np.zeros((n_p, nw))]) + Gam_p[:, None] @ u_xi,
                   (Aw - G @ H) @ wh_xi + G @ mu_xi + Bw[:, None] @ u_xi])
    B = np.vstack([np.hstack([E_p[:, None], np.zeros((n_p, m))]) + Gam_p[:, None] @ u_v,
                   (Aw - G @ H) @ wh_v + G @ mu_v + Bw[:, None] @ u_v])
    ym_xi = np.hstack([yw @ S_p, np.zeros(nw)])[None, :]
    ym_v = np.concatenate([[0.0], yw])[None, :]
    inn_xi = np.hstack([np.zeros(n_p), row, np.zeros(nw - n)])[None, :] - ym_xi
    outs = [(np.hstack([np.eye(n_p), np.zeros((n_p, nw))]), np.zeros((n_p, 1 + m))),  # x
            (wh_xi[:n], wh_v[:n]),  # x_hat
            (u_xi, u_v), (inn_xi, -ym_v), (ym_xi, ym_v)]
    if Dprev is not None:
        outs.append((Dprev @ wh_xi[None, :][0][None, :], (Dprev @ wh_v)[None, :]))
    Cm = np.vstack([a for a, _ in outs])
    Dm = np.vstack([b for _, b in outs])
    vin = np.column_stack([np.append(d, 0.0), noise])
    x0, xh0 = initial_conditions(sc, n_p, n)
    xi0 = np.concatenate([x0, xh0, np.zeros(nw - n)])
    _, yout, _ = scipy.signal.dlsim((A, B, Cm, Dm, sc.plant.tau), vin, x0=xi0)
    j = n_p + n  # the first column after x and x_hat
    sig = {"x": yout[:N, :n_p], "x_hat": yout[:N, n_p:j], "u": yout[:N, j],
           "innovation": yout[:N, j + 1], "y_meas": yout[:N, j + 2]}
    sig["y"], sig["y_hat"] = sig["x"] @ C_p, sig["x_hat"] @ C
    sig["z"] = sig["x"] @ S_p.T + noise[:N]
    sig["u_cmd"] = sig["u"]
    sig["s"] = sig["x_hat"] @ c if c is not None else np.full(N, np.nan)
    # dhat(k), the estimate of d(k), is known at sample k + 1 (from w_hat(k+1)).
    sig["d_hat"] = yout[1:, j + 3] if Dprev is not None else np.full(N, np.nan)
    _, yo, _ = scipy.signal.dlsim((Phi_p, E_p[:, None], C_p[None, :], np.zeros((1, 1)),
                                   sc.plant.tau), d, x0=x0)
    sig["y_open_loop"] = yo[:, 0]
    sig["separate"] = separate_design(sc)
    return sig


def check_against_dlsim(overrides, open_loop, scenario=SCENARIO):
    exp = experiment(*overrides, scenario=scenario)
    sig = dlsim_oracle(exp, 5, realisation(exp, 5))
    for engine in ENGINES:
        result, metrics = run(exp, 5, engine=engine)
        assert_matches(result, metrics, sig, exp.scenario, open_loop)


@pytest.mark.parametrize("ctrl", LINEAR_CONTROLLERS)
@pytest.mark.parametrize("obs", LINEAR_OBSERVERS)
def test_linear_loops_meet_dlsim(obs, ctrl):
    check_against_dlsim(OBSERVERS[obs] + CONTROLLERS[ctrl], ctrl == "none")


@pytest.mark.parametrize("obs,ff", [("luenberger", "dsmc_measured"),
                                    ("kalman_vector", "lqr_measured"),
                                    ("kalman_walk", "lqr_estimated"),
                                    ("kalman_sine_vector_prediction", "lqr_estimated")])
def test_linear_feedforward_loops_meet_dlsim(obs, ff):
    extra = ["controller.eps_tau=0"] if ff.startswith("dsmc") else []
    check_against_dlsim(OBSERVERS[obs] + FEEDFORWARD[ff] + extra, False)


# --- the open loop ------------------------------------------------------------------------

@pytest.mark.parametrize("engine", ENGINES)
def test_open_loop_is_the_exact_discrete_response(engine):
    """y(k) = C Phi^k x0 + sum_j C Phi^(k-1-j) E d(j): a convolution with the Markov
    parameters, independent of any recurrence, from a non-zero initial state."""
    exp = experiment("controller={kind: none}", "plant.initial_state=[0.01, -0.02, 0.0, 0.03]")
    result, metrics = run(exp, 2, engine=engine)
    Phi, _, E, C, *_ = model(exp)
    N = len(exp.disturbance)
    markov, free, P = np.zeros(N), np.zeros(N), np.eye(4)
    for k in range(N):
        markov[k] = C @ P @ E  # C Phi^k E
        free[k] = C @ P @ exp.x0
        P = P @ Phi
    y = free + np.concatenate([[0.0], np.convolve(exp.disturbance, markov)[: N - 1]])
    scale = np.max(np.abs(y))
    assert np.max(np.abs(result.y - y)) <= 1e-9 * scale
    assert np.max(np.abs(result.y_open_loop - y)) <= 1e-9 * scale
    assert np.all(result.u == 0) and np.all(np.isnan(result.s))
    assert metrics["attenuation_db"] == 0.0 and metrics["peak_attenuation_db"] == 0.0


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("f", [5.5, 30.4])
def test_open_loop_sine_reaches_the_analytic_steady_state(f, engine):
    """After the transient (|z|max^k < 1e-6), y(k) = |H| A sin(w k T + arg H), with
    H = C (e^{jwT} I - Phi)^-1 E_tau. A least-squares fit of sin and cos over the last
    1000 samples recovers |H| A and arg H; the leftover transient is < 1e-5 relative."""
    A = 0.4
    exp = experiment("controller={kind: none}",
                     f"excitation=[{{kind: sine, frequency: {f}, amplitude: {A}, "
                     "duration: 45}]")
    result, _ = run(exp, 1, engine=engine)
    Phi, _, E, C, *_ = model(exp)
    wT = 2 * np.pi * f * 0.01
    H = C @ np.linalg.solve(np.exp(1j * wT) * np.eye(4) - Phi, E)
    k = np.arange(len(result.y))[-1000:]
    basis = np.column_stack([np.sin(wT * k), np.cos(wT * k)])
    (a, b), *_ = np.linalg.lstsq(basis, result.y[-1000:], rcond=None)
    assert math.hypot(a, b) == pytest.approx(abs(H) * A, rel=1e-5)
    assert math.atan2(b, a) == pytest.approx(np.angle(H), abs=1e-5)
    # 0.4 |H(30.4 Hz)| = 0.01314 V (issue 17); 0.4 |H(5.5 Hz)|, the first mode's peak.
    if f == 30.4:
        assert abs(H) * A == pytest.approx(0.01314, abs=5e-6)


# --- a finite-element plant, a design model other than the plant, an uncertain beam -------

SPILLOVER = "scenarios/physical/spillover_lqg.yaml"
HOSM_ON_BEAM = ["observer={kind: hosm, A22s: 0.05, lam: 14, W: 4, rho: 0.5}"]
THREE_PATCHES = [
    'plant.patches=[{name: sensor_I, role: sensor, position: 0.01, side: bottom}, '
    '{name: sensor_II, role: sensor, position: 0.105, side: bottom}, '
    '{name: sensor_III, role: sensor, position: 0.25, side: bottom}, '
    '{name: control, role: control, position: 0.01}, '
    '{name: disturbance, role: disturbance, position: 0.375}]',
    "sensors+={name: sensor_III, variance: 2.0e-6}", "observer.measurement=vector",
    "fusion.enabled=true", "design_model.modes=3",
]
#: name -> (scenario, overrides, linear). The plant: the 6-mode beam (12 states, the
#: compiled engine's wide kernel) under a 2- or 3-mode design, the paper's beam simulated
#: in its own coordinates under a design in the canonical ones, and an uncertain 2-mode
#: beam (its realisation simulated, the nominal design kept).
BEAM_CASES = {
    "spillover_lqg": (SPILLOVER, [], True),
    # At the shipped r the HOSM + LQR designed on 2 modes diverges on the 6-mode beam
    # (|x| 6e49 in 1.5 s, a failed run); at r = 0.1 it keeps |x| within 0.09.
    "spillover_hosm_lqr": (SPILLOVER, [*HOSM_ON_BEAM, "controller.r=0.1"], False),
    "three_patches_vector_kalman": (SPILLOVER, THREE_PATCHES, True),
    # Its extra measurement after the last sample reads three different rows.
    "three_patches_vector_walk": (SPILLOVER, [*THREE_PATCHES, "observer.disturbance=random_walk",
                                              "observer.disturbance_variance=1e-4"], True),
    # The paper's printed A is within 1e-6 of its discrete canonical form already, so
    # this case hardly moves a coordinate; the beam's modal coordinates are another world.
    "paper_in_other_coordinates": (SCENARIO, ["design_model={canonical: true}"], False),
    "beam_in_other_coordinates": (SPILLOVER, ["plant.modes=2",
                                              "design_model={canonical: true}"], True),
    # Gating tests the plant's readings against the design model's rows.
    "beam_in_other_coordinates_hosm_gated": (SPILLOVER, [
        "plant.modes=2", "design_model={canonical: true}", *HOSM_ON_BEAM, *FAULTS,
        "fusion.gating={threshold: 100}"], False),
    "uncertain_lqg": ("scenarios/physical/uncertain_beam.yaml", [], True),
    "uncertain_hosm_lqr": ("scenarios/physical/uncertain_beam_hosm.yaml", [], False),
}


@pytest.mark.parametrize("case", BEAM_CASES)
def test_beam_plants_and_design_models_meet_the_recurrence(case):
    scenario, overrides, _ = BEAM_CASES[case]
    exp, results, br = check_against_recurrence(overrides, scenario=scenario)
    result = results["compiled"]
    real = realisation(exp, 3).loop
    plant, model_ = real.plant, exp.loop.model
    assert result.x.shape[1] == plant.n and result.x_hat.shape[1] == model_.n
    if case.startswith("uncertain"):
        # The realisation is not the nominal plant, and its sensors read with their drawn
        # gains, but y is the output patch with its nominal gain (README).
        assert not np.allclose(plant.Phi, exp.loop.plant.Phi, rtol=1e-6, atol=0)
        assert not np.allclose(real.sensors.rows, exp.loop.sensors.rows, rtol=1e-6, atol=0)
        np.testing.assert_array_equal(plant.C, exp.loop.plant.C)
    elif case.startswith("beam_in_other"):
        # One beam in two coordinate systems: other matrices, the same eigenvalues.
        assert not np.allclose(plant.Phi, model_.Phi, rtol=1e-3, atol=1e-6)
        np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(plant.Phi)),
                                   np.sort_complex(np.linalg.eigvals(model_.Phi)), atol=1e-12)
    elif case != "paper_in_other_coordinates":
        assert plant.n > model_.n
    if case.endswith("gated"):
        assert 0 < result.rejected_fraction[0] < 1
    assert np.max(np.abs(result.u)) > 1e-3


@pytest.mark.parametrize("case", [c for c in BEAM_CASES if BEAM_CASES[c][2]])
def test_linear_beam_loops_meet_dlsim(case):
    scenario, overrides, _ = BEAM_CASES[case]
    check_against_dlsim(overrides, False, scenario=scenario)
