"""Compiled inner loop of the batch engine (numba).

Each function here is the same per-sample sequence as the reference loop
:func:`smartbeam_cli.engine.simulate` (measure, fuse, correct, control,
predict, advance the plant), written out on scalars so that numba compiles it
into one tight loop per run; :func:`run_batch` runs independent runs in
parallel over the batch axis. Keep the two in step: ``tests/test_batch.py``
checks that they agree on every block combination.

Integer codes (the engine's packing in :mod:`smartbeam_cli.batch` is the only
caller):

- observer: ``LUENBERGER`` (prediction form), ``HOSM`` (current form);
- controller: ``OPEN`` (u = 0), ``DSMC``;
- feed-forward: ``FF_NONE``, ``FF_ESTIMATED``, ``FF_MEASURED``;
- failure block: ``FAIL_OBSERVER``, ``FAIL_CONTROLLER``, ``FAIL_PLANT`` with
  reason ``NONFINITE`` or ``BOUND``.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

LUENBERGER, HOSM = 0, 1
OPEN, DSMC = 0, 1
FF_NONE, FF_ESTIMATED, FF_MEASURED = 0, 1, 2
FAIL_NONE, FAIL_OBSERVER, FAIL_CONTROLLER, FAIL_PLANT = -1, 0, 1, 2
NONFINITE, BOUND = 0, 1

#: Order of the metric columns written by the kernel (that of metrics.DEFINITIONS).
METRICS = ("observer_ise", "observer_iae", "innovation_ise", "innovation_iae", "state_error_rms",
           "output_ise", "output_iae", "max_abs_output", "max_abs_control",
           "disturbance_estimate_rms_error", "n_samples")

_jit = nb.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _st_step(e_free, z, tau, lam, W, rho):
    """Implicit super-twisting step (observers/super_twisting.py); returns (v, z_new)."""
    w = e_free + tau * z
    dead = tau * tau * W
    excess = max(abs(w) - dead, 0.0)
    if rho == 0.5:
        root = 0.5 * (-tau * lam + math.sqrt((tau * lam) ** 2 + 4.0 * excess))
        r = root * root
    else:
        lo, hi = 0.0, excess
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if mid + tau * lam * mid**rho > excess:
                hi = mid
            else:
                lo = mid
        r = 0.5 * (lo + hi)
    if abs(w) <= dead:
        sigma = w / dead
        e_new = 0.0
    else:
        sigma = 1.0 if w > 0 else -1.0
        e_new = sigma * r
    return (e_new - e_free) / tau, z - tau * W * sigma


@_jit
def _dot(a, b):
    acc = 0.0
    for i in range(a.shape[0]):
        acc += a[i] * b[i]
    return acc


@_jit
def _fail(k, x_hat, u, x_next, bound):
    """First failing block at sample k, in the reference loop's order; (block, reason)."""
    n = x_hat.shape[0]
    for i in range(n):
        if not math.isfinite(x_hat[i]):
            return FAIL_OBSERVER, NONFINITE
    for i in range(n):
        if abs(x_hat[i]) > bound:
            return FAIL_OBSERVER, BOUND
    if not math.isfinite(u):
        return FAIL_CONTROLLER, NONFINITE
    for i in range(n):
        if not math.isfinite(x_next[i]):
            return FAIL_PLANT, NONFINITE
    for i in range(n):
        if abs(x_next[i]) > bound:
            return FAIL_PLANT, BOUND
    return FAIL_NONE, NONFINITE


@_jit
def run_one(Phi, Gam, Ed, Cy, rows, std, weights, obs_row, obs_kind, Ke, Gl, Gn, st,
            ctrl_kind, ff, c, F, gamma, d_gain, x0, xh0, bound, d, noise, metrics, status,
            record, rec_x, rec_xh, rec_z, rec_ym, rec_u, rec_s, rec_dh, rec_inn):
    """Simulate one run; fill ``metrics`` (len(METRICS),) and ``status`` (3,).

    ``st`` = (tau, lam, W, rho, C E_tau) of the HOSM observer. ``noise`` is the
    run's standard-normal draw, shape (N + 1, m), scaled here by ``std``.
    ``status`` = (failed sample or -1, block, reason). With ``record`` the
    ``rec_*`` arrays (one row per sample) receive the signals.
    """
    n = Phi.shape[0]
    m = rows.shape[0]
    N = d.shape[0]
    tau, lam, W, rho, CE = st[0], st[1], st[2], st[3], st[4]
    x = x0.copy()
    x_next = np.empty(n)
    prior = xh0.copy()
    x_hat = np.empty(n)
    z_int = 0.0
    d_estimate = 0.0
    zk = np.empty(m)
    ise = iae = inn_ise = inn_iae = ex2 = out_ise = out_iae = max_y = max_u = 0.0
    dh2 = 0.0
    status[0] = -1
    for k in range(N):
        y_meas = 0.0
        for i in range(m):
            zk[i] = _dot(rows[i], x) + noise[k, i] * std[i]
            y_meas += zk[i] * weights[i]
        innovation = _dot(prior, obs_row) - y_meas
        if obs_kind == HOSM:
            v, z_int_new = _st_step(innovation, z_int, tau, lam, W, rho)
            z_int = z_int_new
            for i in range(n):
                x_hat[i] = prior[i] + (tau * v) * Gn[i]
            if k > 0:
                d_hat = tau * z_int / CE
                dh2 += (d_hat - d[k - 1]) ** 2
                d_estimate = d_hat
                if record:
                    rec_dh[k - 1] = d_hat
        else:
            for i in range(n):
                x_hat[i] = prior[i]
        if ctrl_kind == DSMC:
            s = _dot(x_hat, c)
            sgn = 1.0 if s > 0 else (-1.0 if s < 0 else 0.0)
            u = _dot(x_hat, F) + gamma * sgn
            if ff == FF_MEASURED:
                u = u + d_gain * d[k]
            elif ff == FF_ESTIMATED:
                u = u + d_gain * d_estimate
        else:
            s = np.nan
            u = 0.0
        e_y = _dot(x_hat, obs_row) - y_meas
        for i in range(n):
            acc = 0.0
            acc_x = 0.0
            for j in range(n):
                acc += Phi[i, j] * x_hat[j]
                acc_x += Phi[i, j] * x[j]
            if obs_kind == HOSM:
                prior[i] = acc + u * Gam[i] - e_y * Gl[i]
            else:
                prior[i] = acc + u * Gam[i] - e_y * Ke[i]
            x_next[i] = acc_x + u * Gam[i] + d[k] * Ed[i]
        y = _dot(x, Cy)
        err_y = _dot(x_hat, Cy) - y
        ise += err_y * err_y
        iae += abs(err_y)
        inn_ise += innovation * innovation
        inn_iae += abs(innovation)
        for i in range(n):
            ex2 += (x_hat[i] - x[i]) ** 2
        out_ise += y * y
        out_iae += abs(y)
        max_y = max(max_y, abs(y))
        max_u = max(max_u, abs(u))
        if record:
            for i in range(n):
                rec_x[k, i] = x[i]
                rec_xh[k, i] = x_hat[i]
            for i in range(m):
                rec_z[k, i] = zk[i]
            rec_ym[k] = y_meas
            rec_u[k] = u
            rec_s[k] = s
            rec_inn[k] = innovation
        block, reason = _fail(k, x_hat, u, x_next, bound)
        if block != FAIL_NONE:
            status[0], status[1], status[2] = k, block, reason
            metrics[:] = np.nan
            return
        for i in range(n):
            x[i] = x_next[i]
    if obs_kind == HOSM:
        y_meas = 0.0
        for i in range(m):
            y_meas += (_dot(rows[i], x) + noise[N, i] * std[i]) * weights[i]
        v, z_int = _st_step(_dot(prior, obs_row) - y_meas, z_int, tau, lam, W, rho)
        d_hat = tau * z_int / CE
        dh2 += (d_hat - d[N - 1]) ** 2
        if record:
            rec_dh[N - 1] = d_hat
    metrics[0] = ise
    metrics[1] = iae
    metrics[2] = inn_ise
    metrics[3] = inn_iae
    metrics[4] = math.sqrt(ex2 / N)
    metrics[5] = out_ise
    metrics[6] = out_iae
    metrics[7] = max_y
    metrics[8] = max_u
    metrics[9] = math.sqrt(dh2 / N) if obs_kind == HOSM else np.nan
    metrics[10] = N


@nb.njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def run_batch(loop_index, Phi, Gam, Ed, Cy, rows, std, weights, obs_row, obs_kind, Ke, Gl, Gn,
              st, ctrl_kind, ff, c, F, gamma, d_gain, x0, xh0, bound, d, noise, metrics,
              status):
    """Run ``len(loop_index)`` runs in parallel; run ``b`` uses loop ``loop_index[b]``.

    Loop-level arrays have the loop as first axis; ``noise`` (B, N + 1, m),
    ``metrics`` (B, len(METRICS)) and ``status`` (B, 3) the run.
    """
    empty1 = np.empty(0)
    empty2 = np.empty((0, 0))
    for b in nb.prange(loop_index.shape[0]):
        j = loop_index[b]
        run_one(Phi[j], Gam[j], Ed[j], Cy[j], rows[j], std[j], weights[j], obs_row[j],
                obs_kind[j], Ke[j], Gl[j], Gn[j], st[j], ctrl_kind[j], ff[j], c[j], F[j],
                gamma[j], d_gain[j], x0[j], xh0[j], bound[j], d[j], noise[b], metrics[b],
                status[b], False, empty2, empty2, empty2, empty1, empty1, empty1, empty1,
                empty1)
