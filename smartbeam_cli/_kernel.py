"""Compiled inner loop of the batch engine (numba): the blocks' lane steps, composed.

The same per-sample sequence as the reference loop
:func:`smartbeam_cli.engine.simulate` (measure, fuse, correct, control,
predict, advance the plant), compiled for each loop shape by :func:`kernel`:
``run_lanes`` (a block of runs of one loop side by side; also records every
signal of a single run) and ``run_blocks`` (blocks of runs on threads). Up to
:data:`WIDE_STATES` states the shape is a compile-time constant and the products are
unrolled over tuples; beyond, the same source runs over arrays (one compile serves every
size: the unrolled loop took ~100 s to compile at 12 states). The plant is read through
its own rows and output row, the observer's model through its own (a design model other
than the plant, :attr:`smartbeam_cli.engine.Loop.design`). Its products
are summed left to right, where numpy's (BLAS) may group or fuse terms: the two
agree to ~5e-13 relative on the metrics. No fused multiply-add: with it (15 %
faster) a run's numbers depended on its place in the batch, the vector code and
the scalar remainder loops fusing differently. Keep it in step with the reference:
``tests/test_batch.py`` checks that they agree on every registered block kind.

Each block owns its lane step, beside its plain step, as numba source that this
module compiles and inlines (so that the block modules need not import numba):
:func:`smartbeam_cli.observers.super_twisting.st_lanes`,
:func:`smartbeam_cli.observers.linear.injection_lanes` and ``innovation_lanes``,
:func:`smartbeam_cli.actuator.actuation_lanes` and
:func:`smartbeam_cli.adc.adc_lanes`; the faults (tables of
:mod:`smartbeam_cli.faults`) and the gating test are applied in ``_measure``.
Every observer is one of the steps of :mod:`smartbeam_cli.observers.base`
(``STEP_*``: prediction, super-twisting or linear current form) and every
controller one of those of :mod:`smartbeam_cli.controllers.base`, given by the
block's ``packing()``; :mod:`smartbeam_cli.batch` packs them. numba's cache
checks only this file's time stamp: after editing a block's lane step, delete
``smartbeam_cli/__pycache__/_kernel*.nb*``.

Integer codes: feed-forward ``FF_NONE``, ``FF_ESTIMATED``, ``FF_MEASURED``;
failure block ``FAIL_OBSERVER``, ``FAIL_CONTROLLER``, ``FAIL_PLANT`` with reason
``NONFINITE`` or ``BOUND``.

A loop's first call in a process compiles it (or loads it from numba's cache) under a
file lock shared by every process (:func:`_compile_lock_path`): processes that start
together on a fresh install compile it once, not once each.

This module may import numba, numpy, the standard library, :mod:`smartbeam_cli._noise`
and the block modules' lane steps and step codes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import cache, wraps
from typing import NamedTuple

import numba as nb
import numpy as np
from numba.extending import overload
from numba.np.unsafe.ndarray import to_fixed_tuple

from smartbeam_cli import actuator as _actuator
from smartbeam_cli import adc as _adc
from smartbeam_cli._noise import normal_lanes
from smartbeam_cli.controllers.base import STEP_FEEDBACK
from smartbeam_cli.observers import linear as _linear
from smartbeam_cli.observers import super_twisting as _st
from smartbeam_cli.observers.base import (
    STEP_LINEAR_CURRENT,
    STEP_PREDICTION,
    STEP_SUPER_TWISTING,
)

#: Largest number of states compiled with unrolled products (tuples); beyond it, loops.
WIDE_STATES = 8

FF_NONE, FF_ESTIMATED, FF_MEASURED = 0, 1, 2
FAIL_NONE, FAIL_OBSERVER, FAIL_CONTROLLER, FAIL_PLANT = -1, 0, 1, 2
NONFINITE, BOUND = 0, 1

#: Order of the metric columns written by the kernel (that of metrics.DEFINITIONS).
METRICS = ("observer_ise", "observer_iae", "innovation_ise", "innovation_iae", "state_error_rms",
           "output_ise", "output_iae", "max_abs_output", "max_abs_control",
           "disturbance_estimate_rms_error", "n_samples", "saturation_fraction")

_jit = nb.njit(cache=True, nogil=True, error_model="numpy")
# Helpers called every sample are inlined by numba itself (a compiled call passes
# each array as a struct and counts references): a single recorded run took 0.32 ms
# instead of 0.46, a batch 20.3 ns per run-sample instead of 22.2 (same process).
_inline = nb.njit(cache=True, nogil=True, error_model="numpy", inline="always")

_st_lanes = _inline(_st.st_lanes)
_injection_lanes = _inline(_linear.injection_lanes)
_actuation_lanes = _inline(_actuator.actuation_lanes)
_adc_lanes = _inline(_adc.adc_lanes)
_innovation_lanes = _inline(_linear.innovation_lanes)


@_inline
def _dhat_lanes(S, L, Z_INT, D_EST, DH2, tau, CE, d_prev):
    """Super-twisting disturbance estimate tau z / (C E_tau) of every lane into ``D_EST``.

    Its squared error against ``d_prev``, the disturbance it estimates (that of
    the previous sample), is added to row ``DH2``.
    """
    for ln in range(L):
        d_hat = tau * S[Z_INT, ln] / CE
        S[DH2, ln] += (d_hat - d_prev) ** 2
        S[D_EST, ln] = d_hat


@_inline
def _twist_lanes(S, L, INN, Z_INT, V, R_TMP, Z_SAVE, HAS, tau, lam, Wst, rho, masked):
    """The super-twisting step of every lane that has a measurement.

    With ``masked`` some lanes may have none: they get no injection and keep their
    integral term.
    """
    if masked:
        for ln in range(L):
            S[Z_SAVE, ln] = S[Z_INT, ln]
    _st_lanes(S, L, INN, Z_INT, V, R_TMP, tau, lam, Wst, rho)
    if masked:
        for ln in range(L):
            if not S[HAS, ln] > 0:
                S[Z_INT, ln] = S[Z_SAVE, ln]
                S[V, ln] = 0.0


@_inline
def _row_lanes(S, L, XH, OUT, D_t, NO):
    """``OUT = D . w_hat`` of every lane (a linear observer's disturbance estimates)."""
    for ln in range(L):
        a = D_t[0] * S[XH, ln]
        for i in range(1, NO):
            a += D_t[i] * S[XH + i, ln]
        S[OUT, ln] = a


@_inline
def _estimate_lanes(S, L, XH, D_EST, DH2, Dp_t, NO, d_prev):
    """A linear observer's estimate of d(k-1), ``Dprev . w_hat``, into ``D_EST``.

    Its squared error against ``d_prev`` is added to ``DH2`` (the linear twin of
    :func:`_dhat_lanes`).
    """
    _row_lanes(S, L, XH, D_EST, Dp_t, NO)
    for ln in range(L):
        S[DH2, ln] += (S[D_EST, ln] - d_prev) ** 2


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
#: runs in the inner loop let the CPU overlap them and vectorise across runs. Fewer
#: lanes pay each pass's fixed cost over fewer runs, more overflow the L1 cache: on
#: one thread, noise read from memory, 64 lanes took 9.2 ns per run-sample, 16 took
#: 11.2, 32 took 11.3 and 128 took 12.7 (best of 7, interleaved in one process).
LANES = 64

_BIG = np.finfo(np.float64).max


class Kernel(NamedTuple):
    """The compiled loop for one shape of loop (see :func:`kernel`)."""

    run_lanes: Callable
    run_blocks: Callable


def _fixed(arr, like):
    """``arr`` as a tuple of ``len(like)`` floats, a compile-time length (numba only).

    With an array for ``like`` (a wide loop, see :func:`kernel`), ``arr`` itself.
    """
    raise NotImplementedError("compiled code only")


@overload(_fixed)
def _fixed_impl(arr, like):
    if isinstance(like, nb.types.Array):
        def wide(arr, like):
            return arr

        return wide
    count = like.count

    def impl(arr, like):
        return to_fixed_tuple(arr, count)

    return impl


@_inline
def _measure(S, L, k, X, OW, EPS, Z, HELD, USE, HAS, Y_MEAS, INN, REJ, rows_t, orows_t, std_t,
             w_t, obs_t, adc_step, adc_range, faulty, f_offset, f_scale, f_stuck, f_present,
             gated, gate_thr, gate_var, count):
    """Sensor readings, observer input and innovation of every run (rows of ``S``).

    Each reading goes through its faults and converter (:mod:`smartbeam_cli.faults`,
    :mod:`smartbeam_cli.adc`); ``USE`` marks the readings the observer uses (present,
    and passing the gating test), ``HAS`` whether the observer input has one. ``count``:
    add the gating's rejections to ``REJ``. The plant is read through ``rows_t``; the
    gating predicts each reading through ``orows_t``, the rows in the observer's model.
    """
    NM, NO = len(std_t), len(obs_t)
    NS = len(rows_t) // NM
    for i in range(NM):
        if faulty:
            off, scale = f_offset[k, i], f_scale[k, i]
            stuck, present = f_stuck[k, i] > 0, f_present[k, i] > 0
        else:
            off, scale, stuck, present = 0.0, 1.0, False, True
        for ln in range(L):
            a = rows_t[i * NS] * S[X, ln]
            for j in range(1, NS):
                a += rows_t[i * NS + j] * S[X + j, ln]
            S[Z + i, ln] = a + S[EPS + i, ln] * std_t[i] * scale + off if faulty else (
                a + S[EPS + i, ln] * std_t[i])
            S[USE + i, ln] = 1.0
        _adc_lanes(S, L, Z, i, adc_step[i], adc_range[i])
        if faulty:
            for ln in range(L):
                zi = S[HELD + i, ln] if stuck else S[Z + i, ln]
                if present:
                    S[HELD + i, ln] = zi
                S[Z + i, ln] = zi if present else np.nan
                S[USE + i, ln] = 1.0 if present else 0.0
        if gated:
            for ln in range(L):
                p = orows_t[i * NS] * S[OW, ln]
                for j in range(1, NS):
                    p += orows_t[i * NS + j] * S[OW + j, ln]
                nu = S[Z + i, ln] - p
                if S[USE + i, ln] > 0 and not nu * nu <= gate_thr * gate_var[i]:
                    S[USE + i, ln] = 0.0
                    if count:
                        S[REJ + i, ln] += 1.0
    for ln in range(L):
        y = 0.0
        if faulty or gated:
            ws, every = 0.0, True
            for i in range(NM):
                if S[USE + i, ln] > 0:
                    y = y + S[Z + i, ln] * w_t[i]
                    ws += w_t[i]
                elif w_t[i] != 0.0:
                    every = False
            if not every:
                y = y / ws if ws > 0 else np.nan
            S[HAS, ln] = 1.0 if (every or ws > 0) else 0.0
        else:
            for i in range(NM):
                y = y + S[Z + i, ln] * w_t[i]
        S[Y_MEAS, ln] = y
        p = obs_t[0] * S[OW, ln]
        for j in range(1, NO):
            p += obs_t[j] * S[OW + j, ln]
        S[INN, ln] = p - y


@_jit
def run_lanes(blocks, block_loop, block_start, block_size, Phi_, Gam_, Ed_, Cy_, Cyh_, rows_,
              obs_rows_, std_, weights_, obs_row_, obs_step_, vector_, has_dh_, H_, Aw_, Bw_, M_,
              G_, Dprev_, Dff_, st_, ctrl_step_, sliding_, ff_, c_, F_, gamma_, d_gain_, x0_, wh0_,
              bound_, d_, seg_end_, adc_step_, adc_range_, faulty_, f_offset_, f_scale_, f_stuck_,
              f_present_, gated_, gate_thr_, gate_var_, delay_, du_max_, u_max_, noise_, rng_,
              zig_w, zig_k, zig_f, metrics_, seg_ise_, rej_, status_, record, rec_x, rec_xh, rec_z,
              rec_ym, rec_u, rec_ucmd, rec_s, rec_dh, rec_inn, n_like, m_like, nn_like, mn_like,
              o_like, oo_like, v_like, ov_like):
    """Simulate blocks of L <= LANES runs of one loop each, as the reference loop does one.

    Block ``i`` (one entry of ``blocks``, in turn) is runs ``block_start[i] :
    block_start[i] + block_size[i]`` of ``metrics_``, ``seg_ise_``, ``rej_`` and
    ``status_``, all of loop ``block_loop[i]``: each argument ``<name>_`` of
    :data:`LOOP_ARGS` has a leading loop axis, of which the block reads ``<name>``, and
    the block's noise is ``noise_[i]``, its generators ``rng_[i]``. The rest of this
    describes one block.

    The plant (``Phi``, ``Gam``, ``Ed``, output row ``Cy``) is read through the sensors'
    ``rows``; the observer's model has output row ``Cyh`` and sensor rows ``obs_rows``
    (the plant's own unless a design model differs, padded with zeros to n).

    The observer is the step ``obs_step`` (``STEP_*`` of
    :mod:`smartbeam_cli.observers.base`) with state ``w`` of NO entries, ``H``
    (NV, NO), ``Aw`` (NO, NO), ``Bw`` (NO,), ``M`` and ``G`` (NO, NV), the
    disturbance-estimate rows ``Dprev`` and ``Dff`` (NO,) (used if ``has_dh`` and
    not super-twisting), ``vector`` (the NV channels are the sensors) and ``st`` =
    (tau, lam, W, rho, C E_tau) of a super-twisting step; ``obs_row`` (NO,) gives
    the recorded innovation. The controller is ``ctrl_step`` (``STEP_*`` of
    :mod:`smartbeam_cli.controllers.base`), ``sliding`` whether ``s`` is recorded.
    The sensors have converters ``adc_step``, ``adc_range`` (m,) (step 0: none)
    and, if ``faulty``, the fault tables ``f_*`` (N + 1, m) of
    :class:`smartbeam_cli.faults.FaultTable`; with ``gated`` a reading whose squared
    innovation exceeds ``gate_thr`` times ``gate_var`` (m,) is not used
    (:class:`smartbeam_cli.fusion.Gating`), each one counted in ``rej`` (L, m).
    The actuation (:mod:`smartbeam_cli.actuator`) delays the command by ``delay``
    samples and limits its change per sample to ``du_max`` and its size to
    ``u_max`` V.
    The standard-normal noise, scaled here by ``std``, comes from ``noise`` of shape
    (>= L, N + 1, m), each run's draw contiguous as numpy fills it, or, if ``rng``
    has columns, is drawn here from each run's generator (``rng`` (STATE_ROWS, >= L)
    and the ziggurat tables ``zig_*``, see :mod:`smartbeam_cli._noise`) in the same
    order. ``metrics`` (L, len(METRICS)) and ``status`` (L, 3) = (failed sample or
    -1, block, reason). ``seg_ise`` (L, S) receives each run's sum of y(k)^2 over
    each excitation segment, whose exclusive end samples are ``seg_end`` (S,)
    (padded with -1 beyond the loop's segments; those columns are left as they
    are). With ``record`` the ``rec_*`` arrays (one row per sample) receive lane 0's
    signals. The ``*_like`` tuples of zeros have the lengths n, m, n * n, m * n, NO,
    NO * NO, NV and NO * NV: part of their types, they make the shape a
    compile-time constant (see :func:`kernel`).
    """
    for blk in range(blocks.shape[0]):
        i = blocks[blk]
        j, first = block_loop[i], block_start[i]
        last = first + block_size[i]
        Phi, Gam, Ed, Cy = Phi_[j], Gam_[j], Ed_[j], Cy_[j]
        Cyh, rows, obs_rows, std = Cyh_[j], rows_[j], obs_rows_[j], std_[j]
        weights, obs_row, obs_step, vector = weights_[j], obs_row_[j], obs_step_[j], vector_[j]
        has_dh, H, Aw, Bw = has_dh_[j], H_[j], Aw_[j], Bw_[j]
        M, G, Dprev, Dff = M_[j], G_[j], Dprev_[j], Dff_[j]
        st, ctrl_step, sliding, ff = st_[j], ctrl_step_[j], sliding_[j], ff_[j]
        c, F, gamma, d_gain = c_[j], F_[j], gamma_[j], d_gain_[j]
        x0, wh0, bound, d = x0_[j], wh0_[j], bound_[j], d_[j]
        seg_end, adc_step, adc_range = seg_end_[j], adc_step_[j], adc_range_[j]
        faulty, f_offset, f_scale = faulty_[j], f_offset_[j], f_scale_[j]
        f_stuck, f_present = f_stuck_[j], f_present_[j]
        gated, gate_thr, gate_var, delay = gated_[j], gate_thr_[j], gate_var_[j], delay_[j]
        du_max, u_max = du_max_[j], u_max_[j]
        noise, rng = noise_[i], rng_[i]
        metrics, seg_ise = metrics_[first:last], seg_ise_[first:last]
        rej, status = rej_[first:last], status_[first:last]
        NS, NM, NO, NV = len(n_like), len(m_like), len(o_like), len(v_like)
        N = d.shape[0]
        L = metrics.shape[0]
        if L > LANES:
            raise ValueError("run_lanes simulates at most LANES runs")
        tau, lam, Wst, rho, CE = st[0], st[1], st[2], st[3], st[4]
        twist = obs_step == STEP_SUPER_TWISTING
        current = obs_step == STEP_LINEAR_CURRENT
        linear_dh = has_dh and not twist
        feedback = ctrl_step == STEP_FEEDBACK
        masked = faulty or gated  # a sample may lack a measurement
        actuated = delay > 0 or du_max < np.inf or u_max < np.inf
        lim = min(bound, _BIG)
        Phi_t, rows_t = _fixed(Phi.ravel(), nn_like), _fixed(rows.ravel(), mn_like)
        orows_t = _fixed(obs_rows.ravel(), mn_like)
        Gam_t, Ed_t, Cy_t = _fixed(Gam, n_like), _fixed(Ed, n_like), _fixed(Cy, n_like)
        Cyh_t = _fixed(Cyh, n_like)
        c_t, F_t = _fixed(c, n_like), _fixed(F, n_like)
        obs_t, Bw_t = _fixed(obs_row, o_like), _fixed(Bw, o_like)
        Dp_t, Df_t = _fixed(Dprev, o_like), _fixed(Dff, o_like)
        Aw_t = _fixed(Aw.ravel(), oo_like)
        H_t, M_t, G_t = (_fixed(H.ravel(), ov_like), _fixed(M.ravel(), ov_like),
                         _fixed(G.ravel(), ov_like))
        std_t, w_t = _fixed(std, m_like), _fixed(weights, m_like)
        # Every per-run value is a row of one array S (row, lane), at a row that is a
        # compile-time constant: LLVM then proves that no pass over the lanes writes a
        # row it also reads at another lane, and vectorises without run-time alias
        # checks. With an array per signal the fused pass needed 512-1024 checks, over
        # LLVM's limit of 128: it stayed scalar unless that limit was raised.
        X, OW = 0, NS  # plant state (n rows), observer state w (NO rows)
        X_NEXT, W_NEXT, XH = NS + NO, 2 * NS + NO, 2 * NS + 2 * NO  # XH: corrected w
        EPS = 2 * NS + 3 * NO  # m rows each: noise draws, readings, held readings, used,
        Z, HELD, USE, REJ = EPS + NM, EPS + 2 * NM, EPS + 3 * NM, EPS + 4 * NM  # rejections
        V, RES = EPS + 5 * NM, EPS + 5 * NM + NV  # NV rows each: injection, residual
        Y_MEAS = RES + NV
        INN, U, S_VAL, R_TMP = Y_MEAS + 1, Y_MEAS + 2, Y_MEAS + 3, Y_MEAS + 4
        Z_INT, D_EST, D_FF, BAD = Y_MEAS + 5, Y_MEAS + 6, Y_MEAS + 7, Y_MEAS + 8
        ISE, IAE, INN_ISE, INN_IAE = Y_MEAS + 9, Y_MEAS + 10, Y_MEAS + 11, Y_MEAS + 12
        EX2, OUT_ISE, OUT_IAE = Y_MEAS + 13, Y_MEAS + 14, Y_MEAS + 15
        MAX_Y, MAX_U, DH2, SEG = Y_MEAS + 16, Y_MEAS + 17, Y_MEAS + 18, Y_MEAS + 19
        U_CMD, HAS, Z_SAVE, SAT = Y_MEAS + 20, Y_MEAS + 21, Y_MEAS + 22, Y_MEAS + 23
        S = np.zeros((Y_MEAS + 24, LANES))  # V stays 0 in prediction form
        ubuf = np.zeros((max(delay, 1), LANES))  # queued commands of the delay
        for ln in range(L):
            for i in range(NS):
                S[X + i, ln] = x0[i]
            for i in range(NO):
                S[OW + i, ln] = wh0[i]
            S[HAS, ln] = 1.0
        x_hat = np.empty(NS)
        ok = np.ones(L, dtype=np.bool_)
        scratch = np.empty(L, np.uint64)
        fast = np.empty(L, np.bool_)
        draw = rng.shape[1] > 0
        for ln in range(L):
            status[ln, 0] = -1
        alive = L
        seg = 0  # the excitation segment sample k is in
        MASK = USE if vector else HAS  # which channels of the observer's measurement exist
        # Sample N only measures and corrects: the estimate of the last d (one copy of
        # the measurement and correction, not two: each inlined copy costs compile time).
        for k in range(N + 1):
            if k == N and not has_dh:
                break
            for i in range(NM):
                _noise_lanes(noise, k, i, rng, zig_w, zig_k, zig_f, draw,
                             S[EPS + i, :L], scratch, fast)
            _measure(S, L, k, X, OW, EPS, Z, HELD, USE, HAS, Y_MEAS, INN, REJ, rows_t, orows_t,
                     std_t, w_t, obs_t, adc_step, adc_range, faulty, f_offset, f_scale, f_stuck,
                     f_present, gated, gate_thr, gate_var, k < N)
            # The observer's correction: XH = w + M V.
            if twist:
                _twist_lanes(S, L, INN, Z_INT, V, R_TMP, Z_SAVE, HAS, tau, lam, Wst, rho, masked)
                if k > 0:
                    _dhat_lanes(S, L, Z_INT, D_EST, DH2, tau, CE, d[k - 1])
                    if record:
                        rec_dh[k - 1] = S[D_EST, 0]
                for ln in range(L):
                    S[D_FF, ln] = S[D_EST, ln]  # 0 before the first estimate
            elif current:
                _innovation_lanes(S, L, OW, V, Z, Y_MEAS, MASK, H_t, NO, NV, vector)
            if obs_step == STEP_PREDICTION:
                for i in range(NO):
                    for ln in range(L):
                        S[XH + i, ln] = S[OW + i, ln]
            else:
                _injection_lanes(S, L, OW, XH, V, M_t, NO, NV)
            if linear_dh:
                _row_lanes(S, L, XH, D_FF, Df_t, NO)
                if k > 0:
                    _estimate_lanes(S, L, XH, D_EST, DH2, Dp_t, NO, d[k - 1])
                    if record:
                        rec_dh[k - 1] = S[D_EST, 0]
            if k == N:
                break
            dk = d[k]
            # The residual after correction, which the prediction feeds back (0 where the
            # channel has no reading).
            for j in range(NV):
                for ln in range(L):
                    p = H_t[j * NO] * S[XH, ln]
                    for i in range(1, NO):
                        p += H_t[j * NO + i] * S[XH + i, ln]
                    r = p - (S[Z + j, ln] if vector else S[Y_MEAS, ln])
                    if masked:
                        r = r if S[MASK + (j if vector else 0), ln] > 0 else 0.0
                    S[RES + j, ln] = r
            if record:
                for i in range(NS):
                    rec_x[k, i] = S[X + i, 0]
            # The controller's command, then the actuation path, then one pass over the runs
            # for the plant, the observer's prediction and the metrics. Each pass reads rows
            # that it does not write, so that the runs are independent and LLVM vectorises it.
            for ln in range(L):
                s = c_t[0] * S[XH, ln]
                ux = F_t[0] * S[XH, ln]
                for j in range(1, NS):
                    s += c_t[j] * S[XH + j, ln]
                    ux += F_t[j] * S[XH + j, ln]
                sgn = 1.0 if s > 0 else (-1.0 if s < 0 else 0.0)
                feed = (d_gain * dk if ff == FF_MEASURED
                        else (d_gain * S[D_FF, ln] if ff == FF_ESTIMATED else 0.0))
                S[U_CMD, ln] = ux + gamma * sgn + feed if feedback else 0.0
                S[S_VAL, ln] = s
            if actuated:
                _actuation_lanes(S, L, U_CMD, U, SAT, ubuf, k, delay, du_max, u_max)
            else:
                for ln in range(L):
                    S[U, ln] = S[U_CMD, ln]
            for ln in range(L):
                uk = S[U, ln]
                y = Cy_t[0] * S[X, ln]
                yh = Cyh_t[0] * S[XH, ln]
                for j in range(1, NS):
                    y += Cy_t[j] * S[X + j, ln]
                    yh += Cyh_t[j] * S[XH + j, ln]
                err = yh - y
                S[ISE, ln] += err * err
                S[IAE, ln] += abs(err)
                e_in = S[INN, ln]
                if masked:
                    e_in = e_in if S[HAS, ln] > 0 else 0.0
                S[INN_ISE, ln] += e_in * e_in
                S[INN_IAE, ln] += abs(e_in)
                S[OUT_ISE, ln] += y * y
                S[SEG, ln] += y * y
                S[OUT_IAE, ln] += abs(y)
                S[MAX_Y, ln] = max(S[MAX_Y, ln], abs(y))
                S[MAX_U, ln] = max(S[MAX_U, ln], abs(uk))
                # NaN fails every comparison; the rare failing run is examined below.
                flag = not abs(S[U_CMD, ln]) <= _BIG
                e2 = S[EX2, ln]
                for i in range(NS):
                    xh_i = S[XH + i, ln]
                    e2 += (xh_i - S[X + i, ln]) ** 2
                    b = Phi_t[i * NS] * S[X, ln]
                    for j in range(1, NS):
                        b += Phi_t[i * NS + j] * S[X + j, ln]
                    xn = b + uk * Gam_t[i] + dk * Ed_t[i]
                    S[X_NEXT + i, ln] = xn
                    flag = flag | (not abs(xh_i) <= lim) | (not abs(xn) <= lim)
                for i in range(NO):
                    a = Aw_t[i * NO] * S[XH, ln]
                    for j in range(1, NO):
                        a += Aw_t[i * NO + j] * S[XH + j, ln]
                    a = a + uk * Bw_t[i]
                    for j in range(NV):
                        a = a - S[RES + j, ln] * G_t[i * NV + j]
                    S[W_NEXT + i, ln] = a
                S[EX2, ln] = e2
                S[BAD, ln] = 1.0 if flag else 0.0
            if record:
                for i in range(NS):
                    rec_xh[k, i] = S[XH + i, 0]
                for i in range(NM):
                    rec_z[k, i] = S[Z + i, 0]
                rec_ym[k] = S[Y_MEAS, 0]
                rec_u[k] = S[U, 0]
                rec_ucmd[k] = S[U_CMD, 0]
                rec_inn[k] = S[INN, 0]
                if sliding:
                    rec_s[k] = S[S_VAL, 0]
            if seg < seg_end.shape[0] and k + 1 == seg_end[seg]:
                # The segment's last sample: its sum is complete (rare, outside the fused pass).
                for ln in range(L):
                    seg_ise[ln, seg] = S[SEG, ln]
                    S[SEG, ln] = 0.0
                seg += 1
            any_bad = False
            for ln in range(L):
                any_bad = any_bad | ((S[BAD, ln] != 0.0) & ok[ln])
            if any_bad:
                for ln in range(L):
                    if S[BAD, ln] != 0.0 and ok[ln]:
                        for i in range(NS):
                            x_hat[i] = S[XH + i, ln]
                        block, reason = _fail(x_hat, S[U_CMD, ln], S[X_NEXT:X_NEXT + NS, ln],
                                              bound)
                        ok[ln] = False
                        status[ln, 0], status[ln, 1], status[ln, 2] = k, block, reason
                        alive -= 1
            if alive == 0:
                break
            for ln in range(L):
                for i in range(NS):
                    S[X + i, ln] = S[X_NEXT + i, ln]
                for i in range(NO):
                    S[OW + i, ln] = S[W_NEXT + i, ln]
        for ln in range(L):
            for i in range(NM):
                rej[ln, i] = S[REJ + i, ln] / N if ok[ln] else np.nan
            if not ok[ln]:
                metrics[ln, :] = np.nan
                for i in range(seg_end.shape[0]):
                    if seg_end[i] >= 0:
                        seg_ise[ln, i] = np.nan
                continue
            metrics[ln, 0] = S[ISE, ln]
            metrics[ln, 1] = S[IAE, ln]
            metrics[ln, 2] = S[INN_ISE, ln]
            metrics[ln, 3] = S[INN_IAE, ln]
            metrics[ln, 4] = math.sqrt(S[EX2, ln] / N)
            metrics[ln, 5] = S[OUT_ISE, ln]
            metrics[ln, 6] = S[OUT_IAE, ln]
            metrics[ln, 7] = S[MAX_Y, ln]
            metrics[ln, 8] = S[MAX_U, ln]
            metrics[ln, 9] = math.sqrt(S[DH2, ln] / N) if has_dh else np.nan
            metrics[ln, 10] = N
            metrics[ln, 11] = S[SAT, ln] / N


#: The loop-level arguments of run_lanes, in order (those that batch packs per loop).
LOOP_ARGS = ("Phi", "Gam", "Ed", "Cy", "Cyh", "rows", "obs_rows", "std", "weights", "obs_row",
             "obs_step", "vector", "has_dh", "H", "Aw", "Bw", "M", "G", "Dprev", "Dff", "st",
             "ctrl_step", "sliding", "ff", "c", "F", "gamma", "d_gain", "x0", "wh0", "bound", "d",
             "seg_end", "adc_step", "adc_range", "faulty", "f_offset", "f_scale", "f_stuck",
             "f_present", "gated", "gate_thr", "gate_var", "delay", "du_max", "u_max")


def run_blocks(block_loop, block_start, block_size, *args):
    """Run blocks of runs, on :func:`numba.get_num_threads` threads.

    The arguments are :func:`run_lanes`' after ``blocks``. The blocks are dealt in
    turn to the threads, each one call of the compiled run_lanes (which releases the
    GIL). With ``record`` (one block of one run: a single recorded run,
    :func:`smartbeam_cli.batch.simulate_one`) the ``rec_*`` arrays receive its signals.
    Each block's generators are contiguous: a strided slice of one array for all runs
    made the loop 1.45x slower. A compiled parallel loop over the blocks (numba's
    ``prange``) compiled run_lanes a second time inside it: a cold first use of the
    paper's loop took 41 s instead of 19.
    """
    count = len(block_loop)
    threads = min(count, nb.get_num_threads())
    if threads <= 1:
        run_lanes(np.arange(count), block_loop, block_start, block_size, *args)
        return
    futures = [_pool().submit(run_lanes, np.arange(t * count // threads,
                                                   (t + 1) * count // threads),
                              block_loop, block_start, block_size, *args)
               for t in range(threads)]
    for f in futures:
        f.result()


@cache
def _pool() -> ThreadPoolExecutor:
    """The threads that run blocks (as many as numba may use; created on first use)."""
    return ThreadPoolExecutor(max_workers=nb.config.NUMBA_NUM_THREADS,
                              thread_name_prefix="smartbeam-blocks")


@cache
def kernel(n: int, m: int, no: int | None = None, nv: int = 1, unrolled: bool = True) -> Kernel:
    """The compiled loop for loops of ``n`` states, ``m`` sensors and observer shape.

    With ``unrolled=False`` (or beyond :data:`WIDE_STATES` states) the shapes are arrays:
    one compiled loop serves every shape, ~4x slower per sample-step at 4 states, and
    bit for bit the same numbers (the same operations in the same order; see
    :func:`smartbeam_cli.batch.kernel_for`, which chooses).

    ``no`` is the observer's number of states (default ``n``) and ``nv`` its number
    of measurement channels (1, or ``m`` for a vector measurement). They are
    compile-time constants of the compiled code (the lengths of tuples it is
    passed; numba compiles and caches each shape once). That lets numba unroll the
    loops over states and sensors and keep the loop's matrices in registers
    (tuples), so that each stage of a sample is one loop over the runs that LLVM
    vectorises: 1.4-1.5x faster per run-sample than a loop per matrix-vector
    product, which LLVM could not fuse.
    """
    no = n if no is None else no
    sizes = (n, m, n * n, m * n, no, no * no, nv, no * nv)
    if n > WIDE_STATES or not unrolled:
        # Beyond WIDE_STATES the unrolled loop's compile time grows fast (n = 12: ~100 s
        # with the former parallel loop): the shapes are then arrays, one compiled loop
        # serves every size, and each product is a loop.
        like = tuple(np.zeros(k) for k in sizes)
    else:
        like = tuple((0.0,) * k for k in sizes)

    lock = _compile_lock_path(sizes, n > WIDE_STATES or not unrolled)
    ready = [False]  # run_lanes compiled (or loaded) for these arguments, in this process

    def prepared(lane_args):
        # Compiled under a lock shared with other processes, before the call runs: the
        # lock is held for the compile (or the load from numba's cache) only.
        if not ready[0]:
            sig = tuple(run_lanes.typeof_pyval(a) for a in lane_args)
            with _held(lock):
                run_lanes.compile(sig)
            ready[0] = True

    @wraps(run_lanes.py_func)
    def lanes(*args):
        prepared((*args, *like))
        return run_lanes(*args, *like)

    @wraps(run_blocks)
    def blocks(*args):
        prepared((np.arange(1), *args, *like))  # run_blocks' calls' first argument
        return run_blocks(*args, *like)

    return Kernel(lanes, blocks)


def _compile_lock_path(sizes: tuple, looped: bool) -> str:
    """The lock file of one compiled loop: held, across processes, by its first call.

    Processes that start together on a fresh cache (a sweep's or tune's worker
    processes, two commands, the test suite's workers) would each compile the same loop,
    ~15-20 s of a core each. With the lock, one compiles and writes numba's cache; the
    others wait for it, then load the loop from the cache (~0.3 s).
    """
    import getpass
    import hashlib
    import os
    import tempfile

    src = os.stat(__file__)
    what = repr(("looped" if looped else sizes, src.st_mtime_ns, src.st_size, nb.__version__,
                 os.environ.get("NUMBA_CACHE_DIR", ""), nb.config.CPU_NAME))
    try:
        user = getpass.getuser()
    except (KeyError, OSError):  # no name for this uid (a container)
        user = str(os.getuid()) if hasattr(os, "getuid") else "user"
    digest = hashlib.sha256(f"{user}:{what}".encode()).hexdigest()[:20]
    return os.path.join(tempfile.gettempdir(), f"smartbeam-compile-{digest}.lock")


class _held:
    """An exclusive advisory lock on ``path`` (fcntl's flock) for a ``with`` block.

    Where it cannot be taken (no fcntl, an unwritable temporary folder) the block runs
    unlocked: the lock only saves a duplicate compile, it guards no data.
    """

    def __init__(self, path: str):
        self.path, self.fh = path, None

    def __enter__(self):
        try:
            import fcntl

            self.fh = open(self.path, "a")  # noqa: SIM115 - closed in __exit__
            fcntl.flock(self.fh.fileno(), fcntl.LOCK_EX)
        except (ImportError, OSError):
            if self.fh is not None:
                self.fh.close()
            self.fh = None
        return self

    def __exit__(self, *exc):
        if self.fh is not None:
            self.fh.close()  # releases the lock
        return False
