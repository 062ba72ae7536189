"""Compiled inner loop of the batch engine (numba).

The same per-sample sequence as the reference loop
:func:`smartbeam_cli.engine.simulate` (measure, fuse, correct, control,
predict, advance the plant), in the same order of floating-point operations,
compiled for each loop shape by :func:`kernel`: ``run_lanes`` (a block of runs
of one loop side by side; also records every signal of a single run) and
``run_blocks`` (blocks in parallel). Keep it in step with the reference:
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
from collections.abc import Callable
from contextlib import contextmanager
from functools import cache, wraps
from typing import NamedTuple

import llvmlite.binding as llvm
import numba as nb
import numpy as np
from numba.extending import overload
from numba.np.unsafe.ndarray import to_fixed_tuple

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
#: pass over the runs pays a fixed cost of run-time checks besides its vector work:
#: on one thread 64 lanes took 12.3 ns per run-sample (noise read from memory), 32
#: took 35.0 and 128 took 14.7 (same session, one process each).
LANES = 64

_BIG = np.finfo(np.float64).max


@_inline
def _x_hat(prior, i, ln, tau_v, Gn):
    """State estimate i of run ln: the prior plus tau times the HOSM injection (0 otherwise)."""
    return prior[i, ln] + tau_v * Gn[i]


#: LLVM's loop vectoriser gives up on a loop that needs more run-time alias checks than
#: this (its ``-vectorize-memory-check-threshold``, 128 by default). The fused pass over
#: the runs touches ~30 arrays and needs 512-1024: with the limit raised while smartbeam's
#: kernels compile, a batch ran 7.9e7 sample-steps/s instead of 3.7e7 (same process pair).
VECTORISER_CHECKS = 1024
_DEFAULT_CHECKS = 128


@contextmanager
def _vectoriser_checks():
    """Raise LLVM's run-time check limit for the duration (compilation happens inside)."""
    llvm.set_option("", f"-vectorize-memory-check-threshold={VECTORISER_CHECKS}")
    try:
        yield
    finally:
        llvm.set_option("", f"-vectorize-memory-check-threshold={_DEFAULT_CHECKS}")


class Kernel(NamedTuple):
    """The compiled loop for one shape of loop (see :func:`kernel`)."""

    run_lanes: Callable
    run_blocks: Callable


def _fixed(arr, like):
    """``arr`` as a tuple of ``len(like)`` floats, a compile-time length (numba only)."""
    raise NotImplementedError("compiled code only")


@overload(_fixed)
def _fixed_impl(arr, like):
    count = like.count

    def impl(arr, like):
        return to_fixed_tuple(arr, count)

    return impl


@_inline
def _measure(x, prior, eps, rows_t, std_t, w_t, obs_t, z, y_meas, inn):
    """Sensor readings ``z``, observer input ``y_meas`` and innovation of every run."""
    NS, NM = len(obs_t), len(std_t)
    for ln in range(y_meas.shape[0]):
        y = 0.0
        for i in range(NM):
            a = rows_t[i * NS] * x[0, ln]
            for j in range(1, NS):
                a += rows_t[i * NS + j] * x[j, ln]
            zi = a + eps[i, ln] * std_t[i]
            z[i, ln] = zi
            y = y + zi * w_t[i]
        y_meas[ln] = y
        p = obs_t[0] * prior[0, ln]
        for j in range(1, NS):
            p += obs_t[j] * prior[j, ln]
        inn[ln] = p - y


@_jit
def run_lanes(Phi, Gam, Ed, Cy, rows, std, weights, obs_row, obs_kind, Ke, Gl, Gn, st,
              ctrl_kind, ff, c, F, gamma, d_gain, x0, xh0, bound, d, noise, rng, zig_w,
              zig_k, zig_f, metrics, status, record, rec_x, rec_xh, rec_z, rec_ym, rec_u,
              rec_s, rec_dh, rec_inn, n_like, m_like, nn_like, mn_like):
    """Simulate L runs of one loop together, in the reference loop's order of operations.

    ``st`` = (tau, lam, W, rho, C E_tau) of the HOSM observer. The standard-normal
    noise, scaled here by ``std``, comes from ``noise`` of shape (>= L, N + 1, m),
    each run's draw contiguous as numpy fills it, or, if ``rng`` has columns, is
    drawn here from each run's generator (``rng`` (STATE_ROWS, >= L) and the ziggurat
    tables ``zig_*``, see :mod:`smartbeam_cli._noise`) in the same order.
    ``metrics`` (L, len(METRICS)) and ``status`` (L, 3) = (failed sample or -1,
    block, reason). With ``record`` the ``rec_*`` arrays (one row per sample)
    receive lane 0's signals. ``n_like``, ``m_like``, ``nn_like`` and ``mn_like``
    are tuples of n, m, n * n and m * n zeros: their lengths, part of their types,
    make the shape a compile-time constant (see :func:`kernel`).
    """
    NS, NM = len(n_like), len(m_like)
    N = d.shape[0]
    L = metrics.shape[0]
    tau, lam, W, rho, CE = st[0], st[1], st[2], st[3], st[4]
    hosm, dsmc = obs_kind == HOSM, ctrl_kind == DSMC
    lim = min(bound, _BIG)
    Phi_t, rows_t = _fixed(Phi.ravel(), nn_like), _fixed(rows.ravel(), mn_like)
    Gam_t, Ed_t, Cy_t = _fixed(Gam, n_like), _fixed(Ed, n_like), _fixed(Cy, n_like)
    obs_t, c_t, F_t = (_fixed(obs_row, n_like), _fixed(c, n_like),
                       _fixed(F, n_like))
    Gn_t = _fixed(Gn, n_like)
    gain_t = _fixed(Gl if hosm else Ke, n_like)
    std_t, w_t = _fixed(std, m_like), _fixed(weights, m_like)
    x = np.empty((NS, L))
    prior = np.empty((NS, L))
    for i in range(NS):
        for ln in range(L):
            x[i, ln] = x0[i]
            prior[i, ln] = xh0[i]
    x_next = np.empty((NS, L))
    prior_next = np.empty((NS, L))
    x_hat = np.empty(NS)
    eps = np.empty((NM, L))
    z = np.empty((NM, L))
    z_int = np.zeros(L)
    d_est = np.zeros(L)
    y_meas = np.empty(L)
    inn = np.empty(L)
    tau_v = np.zeros(L)  # tau times the HOSM injection; stays 0 for Luenberger
    u = np.empty(L)
    s_val = np.empty(L)
    r_tmp = np.empty(L)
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
    scratch = np.empty(L, np.uint64)
    fast = np.empty(L, np.bool_)
    draw = rng.shape[1] > 0
    for ln in range(L):
        status[ln, 0] = -1
    alive = L
    for k in range(N):
        dk = d[k]
        for i in range(NM):
            _noise_lanes(noise, k, i, rng, zig_w, zig_k, zig_f, draw, eps[i], scratch, fast)
        _measure(x, prior, eps, rows_t, std_t, w_t, obs_t, z, y_meas, inn)
        if hosm:
            _st_lanes(inn, z_int, tau, lam, W, rho, r_tmp, tau_v)
            if k > 0:
                dprev = d[k - 1]
                for ln in range(L):
                    d_hat = tau * z_int[ln] / CE
                    dh2[ln] += (d_hat - dprev) ** 2
                    d_est[ln] = d_hat
                if record:
                    rec_dh[k - 1] = d_est[0]
        if record:
            for i in range(NS):
                rec_x[k, i] = x[i, 0]
        # Correct, control, predict, advance the plant and accumulate the metrics:
        # one pass over the runs. It reads x and prior and writes only other arrays
        # (x_hat is not stored: each use recomputes it from prior), so that the runs
        # are independent and LLVM vectorises the pass.
        for ln in range(L):
            tv = tau_v[ln]
            s = c_t[0] * _x_hat(prior, 0, ln, tv, Gn_t)
            ux = F_t[0] * _x_hat(prior, 0, ln, tv, Gn_t)
            ey = obs_t[0] * _x_hat(prior, 0, ln, tv, Gn_t)
            for j in range(1, NS):
                s += c_t[j] * _x_hat(prior, j, ln, tv, Gn_t)
                ux += F_t[j] * _x_hat(prior, j, ln, tv, Gn_t)
                ey += obs_t[j] * _x_hat(prior, j, ln, tv, Gn_t)
            sgn = 1.0 if s > 0 else (-1.0 if s < 0 else 0.0)
            feed = (d_gain * dk if ff == FF_MEASURED
                    else (d_gain * d_est[ln] if ff == FF_ESTIMATED else 0.0))
            uk = ux + gamma * sgn + feed if dsmc else 0.0
            u[ln] = uk
            s_val[ln] = s
            ey = ey - y_meas[ln]
            y = Cy_t[0] * x[0, ln]
            yh = Cy_t[0] * _x_hat(prior, 0, ln, tv, Gn_t)
            for j in range(1, NS):
                y += Cy_t[j] * x[j, ln]
                yh += Cy_t[j] * _x_hat(prior, j, ln, tv, Gn_t)
            err = yh - y
            ise[ln] += err * err
            iae[ln] += abs(err)
            e_in = inn[ln]
            inn_ise[ln] += e_in * e_in
            inn_iae[ln] += abs(e_in)
            out_ise[ln] += y * y
            out_iae[ln] += abs(y)
            max_y[ln] = max(max_y[ln], abs(y))
            max_u[ln] = max(max_u[ln], abs(uk))
            # NaN fails every comparison; the rare failing run is examined below.
            flag = not abs(uk) <= _BIG
            e2 = ex2[ln]
            for i in range(NS):
                xh_i = _x_hat(prior, i, ln, tv, Gn_t)
                e2 += (xh_i - x[i, ln]) ** 2
                a = Phi_t[i * NS] * _x_hat(prior, 0, ln, tv, Gn_t)
                b = Phi_t[i * NS] * x[0, ln]
                for j in range(1, NS):
                    a += Phi_t[i * NS + j] * _x_hat(prior, j, ln, tv, Gn_t)
                    b += Phi_t[i * NS + j] * x[j, ln]
                prior_next[i, ln] = a + uk * Gam_t[i] - ey * gain_t[i]
                xn = b + uk * Gam_t[i] + dk * Ed_t[i]
                x_next[i, ln] = xn
                flag = flag | (not abs(xh_i) <= lim) | (not abs(xn) <= lim)
            ex2[ln] = e2
            bad[ln] = flag
        if record:
            for i in range(NS):
                rec_xh[k, i] = _x_hat(prior, i, 0, tau_v[0], Gn_t)
            for i in range(NM):
                rec_z[k, i] = z[i, 0]
            rec_ym[k] = y_meas[0]
            rec_u[k] = u[0]
            rec_inn[k] = inn[0]
            if dsmc:
                rec_s[k] = s_val[0]
        any_bad = False
        for ln in range(L):
            any_bad = any_bad | (bad[ln] & ok[ln])
        if any_bad:
            for ln in range(L):
                if bad[ln] and ok[ln]:
                    for i in range(NS):
                        x_hat[i] = _x_hat(prior, i, ln, tau_v[ln], Gn_t)
                    block, reason = _fail(x_hat, u[ln], x_next[:, ln].copy(), bound)
                    ok[ln] = False
                    status[ln, 0], status[ln, 1], status[ln, 2] = k, block, reason
                    alive -= 1
        if alive == 0:
            break
        for i in range(NS):
            for ln in range(L):
                x[i, ln] = x_next[i, ln]
                prior[i, ln] = prior_next[i, ln]
    if hosm and alive > 0:
        # One more measurement and correction give the estimate of the last d.
        for i in range(NM):
            _noise_lanes(noise, N, i, rng, zig_w, zig_k, zig_f, draw, eps[i], scratch, fast)
        _measure(x, prior, eps, rows_t, std_t, w_t, obs_t, z, y_meas, inn)
        _st_lanes(inn, z_int, tau, lam, W, rho, r_tmp, tau_v)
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
        metrics[ln, 9] = math.sqrt(dh2[ln] / N) if hosm else np.nan
        metrics[ln, 10] = N


@nb.njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def run_blocks(block_loop, block_start, block_size, Phi, Gam, Ed, Cy, rows, std, weights,
               obs_row, obs_kind, Ke, Gl, Gn, st, ctrl_kind, ff, c, F, gamma, d_gain, x0,
               xh0, bound, d, noise, rng, zig_w, zig_k, zig_f, metrics, status, n_like,
               m_like, nn_like, mn_like):
    """Run blocks of runs in parallel.

    Block ``i`` is runs ``block_start[i] : block_start[i] + block_size[i]`` of
    ``metrics`` and ``status``, all of loop ``block_loop[i]``, with noise
    ``noise[i]`` of shape (LANES, N + 1, m) or, if ``rng`` (blocks, STATE_ROWS,
    LANES) has columns, drawn from the generators ``rng[i]`` (see run_lanes, also
    for the ``*_like`` shape tuples). Each block's generators are contiguous: a
    strided slice of one array for all runs made the loop 1.45x slower.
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
                  rng[i], zig_w, zig_k, zig_f, metrics[s:e], status[s:e], False,
                  empty2, empty2, empty2, empty1, empty1, empty1, empty1, empty1, n_like, m_like,
                  nn_like, mn_like)



@cache
def kernel(n: int, m: int) -> Kernel:
    """The compiled loop for loops of ``n`` states and ``m`` sensors.

    ``n`` and ``m`` are compile-time constants of the compiled code (the lengths of
    tuples it is passed; numba compiles and caches each shape once). That lets
    numba unroll the loops over states and sensors and keep the loop's matrices in
    registers (tuples), so that each stage of a sample is one loop over the runs
    that LLVM vectorises: 1.4-1.5x faster per run-sample than a loop per
    matrix-vector product, which LLVM could not fuse.
    """
    like = tuple((0.0,) * k for k in (n, m, n * n, m * n))

    def with_shape(dispatcher):
        @wraps(dispatcher.py_func)
        def call(*args):
            with _vectoriser_checks():
                return dispatcher(*args, *like)

        return call

    return Kernel(with_shape(run_lanes), with_shape(run_blocks))
