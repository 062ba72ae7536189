"""Compiled inner loop of the batch engine (numba).

Each function here is the same per-sample sequence as the reference loop
:func:`smartbeam_cli.engine.simulate` (measure, fuse, correct, control,
predict, advance the plant), written out on scalars so that numba compiles it
into one tight loop: :func:`run_lanes` (a block of runs of one loop side by
side; also records every signal of a single run) and :func:`run_blocks`
(blocks in parallel). Keep them in step with the reference:
``tests/test_batch.py`` checks that they agree on every block combination.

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

from smartbeam_cli._noise import normal_lanes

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
# Helpers called every sample are inlined by numba itself (a compiled call passes
# each array as a struct and counts references): a single recorded run took 0.32 ms
# instead of 0.46, a batch 20.3 ns per run-sample instead of 22.2 (same process).
_inline = nb.njit(cache=True, nogil=True, error_model="numpy", inline="always")


@_inline
def _st_lanes(e_free, z_int, tau, lam, W, rho, r, tau_v):
    """Implicit super-twisting step of every lane (observers/super_twisting.py).

    ``e_free`` is each lane's error without injection; ``z_int`` is updated in
    place and ``tau_v`` receives tau times the injection; ``r`` is scratch.
    """
    L = e_free.shape[0]
    dead = tau * tau * W
    tl = tau * lam
    tl2 = tl * tl
    # r = |e_new| solves r + tau lam r^rho = excess; closed form for rho = 1/2,
    # in its own loop so that it vectorises across lanes.
    for ln in range(L):
        w = e_free[ln] + tau * z_int[ln]
        excess = max(abs(w) - dead, 0.0)
        if rho == 0.5:
            root = 0.5 * (-tl + math.sqrt(tl2 + 4.0 * excess))
            r[ln] = root * root
        else:
            r[ln] = excess
    if rho != 0.5:
        for ln in range(L):
            lo, hi = 0.0, r[ln]
            for _ in range(200):
                mid = 0.5 * (lo + hi)
                if mid + tl * mid**rho > r[ln]:
                    hi = mid
                else:
                    lo = mid
            r[ln] = 0.5 * (lo + hi)
    for ln in range(L):
        w = e_free[ln] + tau * z_int[ln]
        sg = 1.0 if w > 0 else -1.0
        inside = abs(w) <= dead
        sigma = w / dead if inside else sg
        e_new = 0.0 if inside else sg * r[ln]
        v = (e_new - e_free[ln]) / tau
        z_int[ln] = z_int[ln] - tau * W * sigma
        tau_v[ln] = tau * v


@_jit
def _vector_fault(v, bound):
    """NONFINITE or BOUND for the first fault of the vector ``v``, -1 if none."""
    for i in range(v.shape[0]):
        if not math.isfinite(v[i]):
            return NONFINITE
    for i in range(v.shape[0]):
        if abs(v[i]) > bound:
            return BOUND
    return -1


@_jit
def _fail(x_hat, u, x_next, bound):
    """First failing block, in the reference loop's order: (block, reason)."""
    reason = _vector_fault(x_hat, bound)
    if reason >= 0:
        return FAIL_OBSERVER, reason
    if not math.isfinite(u):
        return FAIL_CONTROLLER, NONFINITE
    reason = _vector_fault(x_next, bound)
    if reason >= 0:
        return FAIL_PLANT, reason
    return FAIL_NONE, NONFINITE


@_inline
def _dot_lanes(w, X, out):
    """``out[l] = sum_j w[j] X[j, l]`` for every lane l, summed in j order."""
    L = out.shape[0]
    # The first term is assigned, not added to zeros: LLVM turns a loop of zero
    # stores into a call of memset, which cost a single run ~0.3 us a sample.
    w0 = w[0]
    for ln in range(L):
        out[ln] = w0 * X[0, ln]
    for j in range(1, w.shape[0]):
        wj = w[j]
        for ln in range(L):
            out[ln] += wj * X[j, ln]


@_inline
def _noise_lanes(noise, k, i, rng, zig_w, zig_k, zig_f, draw, eps, scratch, fast):
    """``eps[l]`` = run l's standard-normal draw for sample k, sensor i (see run_lanes)."""
    if draw:
        normal_lanes(rng, zig_w, zig_k, zig_f, eps, scratch, fast)
    else:
        for ln in range(eps.shape[0]):
            eps[ln] = noise[ln, k, i]


#: Runs of one loop advanced side by side by :func:`run_lanes`. One run is a chain
#: of dependent operations (latency-bound, 0.25-0.5 us per sample here); independent
#: runs in the inner loop let the CPU overlap them and vectorise across runs. Each
#: lane loop costs a fixed ~25 cycles of checks besides its vector work, so wider
#: blocks pay less of it: 64 lanes took 20.5-21 ns per run-sample on one thread,
#: 32 took 25.6-32 (same process pairs), 16 fell to scalar code (8-wide vectors,
#: unrolled 4 times).
LANES = 64

_BIG = np.finfo(np.float64).max


@_jit
def run_lanes(Phi, Gam, Ed, Cy, rows, std, weights, obs_row, obs_kind, Ke, Gl, Gn, st,
              ctrl_kind, ff, c, F, gamma, d_gain, x0, xh0, bound, d, noise, rng, zig_w, zig_k,
              zig_f, metrics, status, record, rec_x, rec_xh, rec_z, rec_ym, rec_u, rec_s,
              rec_dh, rec_inn):
    """Simulate L runs of one loop together, in the reference loop's order of operations.

    ``st`` = (tau, lam, W, rho, C E_tau) of the HOSM observer. The standard-normal
    noise, scaled here by ``std``, comes from ``noise`` of shape (>= L, N + 1, m),
    each run's draw contiguous as numpy fills it, or, if ``rng`` has columns, is
    drawn here from each run's generator (``rng`` (STATE_ROWS, L) and the ziggurat
    tables ``zig_*``, see :mod:`smartbeam_cli._noise`) in the same order.
    ``metrics`` (L, len(METRICS)) and ``status`` (L, 3) = (failed sample or -1,
    block, reason). With ``record`` the ``rec_*`` arrays (one row per sample)
    receive lane 0's signals.
    """
    n = Phi.shape[0]
    m = rows.shape[0]
    N = d.shape[0]
    L = metrics.shape[0]
    tau, lam, W, rho, CE = st[0], st[1], st[2], st[3], st[4]
    lim = min(bound, _BIG)
    x = np.empty((n, L))
    prior = np.empty((n, L))
    for i in range(n):
        for ln in range(L):
            x[i, ln] = x0[i]
            prior[i, ln] = xh0[i]
    x_next = np.empty((n, L))
    x_hat = np.empty((n, L))
    z_int = np.zeros(L)
    d_est = np.zeros(L)
    y_meas = np.empty(L)
    inn = np.empty(L)
    u = np.empty(L)
    acc = np.empty(L)
    acc_x = np.empty(L)
    e_y = np.empty(L)
    ok = np.ones(L, dtype=np.bool_)
    bad = np.zeros(L, dtype=np.bool_)
    ise = np.zeros(L)
    iae = np.zeros(L)
    inn_ise = np.zeros(L)
    inn_iae = np.zeros(L)
    ex2 = np.zeros(L)
    out_ise = np.zeros(L)
    out_iae = np.zeros(L)
    max_y = np.zeros(L)
    max_u = np.zeros(L)
    dh2 = np.zeros(L)
    eps = np.empty(L)
    scratch = np.empty(L, np.uint64)
    fast = np.empty(L, np.bool_)
    draw = rng.shape[1] > 0
    for ln in range(L):
        status[ln, 0] = -1
    alive = L
    for k in range(N):
        dk = d[k]
        for i in range(m):
            _noise_lanes(noise, k, i, rng, zig_w, zig_k, zig_f, draw, eps, scratch, fast)
            _dot_lanes(rows[i], x, acc)
            si, wi = std[i], weights[i]
            for ln in range(L):
                y_meas[ln] = (y_meas[ln] if i > 0 else 0.0) + (acc[ln] + eps[ln] * si) * wi
            if record:
                rec_z[k, i] = acc[0] + eps[0] * si
        _dot_lanes(obs_row, prior, inn)
        for ln in range(L):
            inn[ln] -= y_meas[ln]
        if obs_kind == HOSM:
            _st_lanes(inn, z_int, tau, lam, W, rho, e_y, acc)
            for i in range(n):
                g = Gn[i]
                for ln in range(L):
                    x_hat[i, ln] = prior[i, ln] + acc[ln] * g
            if k > 0:
                dprev = d[k - 1]
                for ln in range(L):
                    d_hat = tau * z_int[ln] / CE
                    dh2[ln] += (d_hat - dprev) ** 2
                    d_est[ln] = d_hat
                if record:
                    rec_dh[k - 1] = d_est[0]
        else:
            for i in range(n):
                for ln in range(L):
                    x_hat[i, ln] = prior[i, ln]
        if ctrl_kind == DSMC:
            _dot_lanes(c, x_hat, acc)
            _dot_lanes(F, x_hat, acc_x)
            for ln in range(L):
                s = acc[ln]
                sgn = 1.0 if s > 0 else (-1.0 if s < 0 else 0.0)
                u[ln] = acc_x[ln] + gamma * sgn
            if record:
                rec_s[k] = acc[0]
            if ff == FF_MEASURED:
                for ln in range(L):
                    u[ln] = u[ln] + d_gain * dk
            elif ff == FF_ESTIMATED:
                for ln in range(L):
                    u[ln] = u[ln] + d_gain * d_est[ln]
        else:
            u[:] = 0.0
        _dot_lanes(obs_row, x_hat, e_y)
        for ln in range(L):
            e_y[ln] -= y_meas[ln]
        for i in range(n):
            _dot_lanes(Phi[i], x_hat, acc)
            _dot_lanes(Phi[i], x, acc_x)
            gi, ei = Gam[i], Ed[i]
            gain = Gl[i] if obs_kind == HOSM else Ke[i]
            for ln in range(L):
                prior[i, ln] = acc[ln] + u[ln] * gi - e_y[ln] * gain
                x_next[i, ln] = acc_x[ln] + u[ln] * gi + dk * ei
        _dot_lanes(Cy, x, acc)
        _dot_lanes(Cy, x_hat, acc_x)
        for ln in range(L):
            y = acc[ln]
            err = acc_x[ln] - y
            ise[ln] += err * err
            iae[ln] += abs(err)
            inn_ise[ln] += inn[ln] * inn[ln]
            inn_iae[ln] += abs(inn[ln])
            out_ise[ln] += y * y
            out_iae[ln] += abs(y)
            max_y[ln] = max(max_y[ln], abs(y))
            max_u[ln] = max(max_u[ln], abs(u[ln]))
        for i in range(n):
            for ln in range(L):
                ex2[ln] += (x_hat[i, ln] - x[i, ln]) ** 2
        if record:
            for i in range(n):
                rec_x[k, i] = x[i, 0]
                rec_xh[k, i] = x_hat[i, 0]
            rec_ym[k] = y_meas[0]
            rec_u[k] = u[0]
            rec_inn[k] = inn[0]
        # Cheap per-lane test; NaN fails every comparison. Written without early exits
        # (`|`, not `and`) so that it vectorises: a quarter of the loop's time before.
        # The rare failing lane is then examined in the reference order to name its block.
        for ln in range(L):
            bad[ln] = not abs(u[ln]) <= _BIG
        for i in range(n):
            for ln in range(L):
                bad[ln] = (bad[ln] | (not abs(x_hat[i, ln]) <= lim)
                           | (not abs(x_next[i, ln]) <= lim))
        any_bad = False
        for ln in range(L):
            any_bad = any_bad | (bad[ln] & ok[ln])
        if any_bad:
            for ln in range(L):
                if bad[ln] and ok[ln]:
                    block, reason = _fail(x_hat[:, ln].copy(), u[ln], x_next[:, ln].copy(), bound)
                    ok[ln] = False
                    status[ln, 0], status[ln, 1], status[ln, 2] = k, block, reason
                    alive -= 1
        if alive == 0:
            break
        for i in range(n):
            for ln in range(L):
                x[i, ln] = x_next[i, ln]
    if obs_kind == HOSM and alive > 0:
        # One more measurement and correction give the estimate of the last d.
        for i in range(m):
            _noise_lanes(noise, N, i, rng, zig_w, zig_k, zig_f, draw, eps, scratch, fast)
            _dot_lanes(rows[i], x, acc)
            for ln in range(L):
                y_meas[ln] = ((y_meas[ln] if i > 0 else 0.0)
                              + (acc[ln] + eps[ln] * std[i]) * weights[i])
        _dot_lanes(obs_row, prior, inn)
        for ln in range(L):
            inn[ln] -= y_meas[ln]
        _st_lanes(inn, z_int, tau, lam, W, rho, e_y, acc)
        for ln in range(L):
            d_hat = tau * z_int[ln] / CE
            dh2[ln] += (d_hat - d[N - 1]) ** 2
        if record:
            rec_dh[N - 1] = tau * z_int[0] / CE
    for ln in range(L):
        if not ok[ln]:
            metrics[ln, :] = np.nan
            continue
        metrics[ln, 0] = ise[ln]
        metrics[ln, 1] = iae[ln]
        metrics[ln, 2] = inn_ise[ln]
        metrics[ln, 3] = inn_iae[ln]
        metrics[ln, 4] = math.sqrt(ex2[ln] / N)
        metrics[ln, 5] = out_ise[ln]
        metrics[ln, 6] = out_iae[ln]
        metrics[ln, 7] = max_y[ln]
        metrics[ln, 8] = max_u[ln]
        metrics[ln, 9] = math.sqrt(dh2[ln] / N) if obs_kind == HOSM else np.nan
        metrics[ln, 10] = N


@nb.njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def run_blocks(block_loop, block_start, block_size, Phi, Gam, Ed, Cy, rows, std, weights,
               obs_row, obs_kind, Ke, Gl, Gn, st, ctrl_kind, ff, c, F, gamma, d_gain, x0, xh0,
               bound, d, noise, rng, zig_w, zig_k, zig_f, metrics, status):
    """Run blocks of runs in parallel.

    Block ``i`` is runs ``block_start[i] : block_start[i] + block_size[i]`` of
    ``metrics``, ``status`` and ``rng``'s columns, all of loop ``block_loop[i]``,
    with noise ``noise[i]`` of shape (LANES, N + 1, m) or, if ``rng`` has
    columns, drawn from them (see run_lanes).
    """
    empty1 = np.empty(0)
    empty2 = np.empty((0, 0))
    for i in nb.prange(block_loop.shape[0]):
        j = block_loop[i]
        s = block_start[i]
        e = s + block_size[i]
        run_lanes(Phi[j], Gam[j], Ed[j], Cy[j], rows[j], std[j], weights[j], obs_row[j],
                  obs_kind[j], Ke[j], Gl[j], Gn[j], st[j], ctrl_kind[j], ff[j], c[j], F[j],
                  gamma[j], d_gain[j], x0[j], xh0[j], bound[j], d[j], noise[i],
                  rng[:, s:e], zig_w, zig_k, zig_f, metrics[s:e],
                  status[s:e], False, empty2, empty2, empty2, empty1, empty1, empty1, empty1,
                  empty1)
