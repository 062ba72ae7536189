r"""Implicit (backward-Euler) discretisation of the super-twisting algorithm.

The super-twisting algorithm of Eq. 12 (paper, Section 3.1) acting on the
sliding variable :math:`e` (the output estimation error) is

.. math::

    \dot e = f(t) + v, \qquad v = -\lambda |e|^{\rho}\,\mathrm{sgn}(e) + z,
    \qquad \dot z = -W\,\mathrm{sgn}(e).

An explicit Euler step at tau = 0.01 s with lambda = 14, W = 4 chatters: the
discrete gain :math:`\tau\lambda |e|^{\rho-1}` exceeds 2 near :math:`e = 0`.
The implicit step evaluates both discontinuous terms at the *new* error,
with :math:`\mathrm{sgn}` the set-valued sign (Acary and Brogliato 2010;
Brogliato, Polyakov and Efimov, IEEE TAC 2020):

.. math::

    e_{k+1} = \tilde e_{k+1} + \tau v_{k+1}, \quad
    v_{k+1} = -\lambda |e_{k+1}|^{\rho} \sigma_{k+1} + z_{k+1}, \quad
    z_{k+1} = z_k - \tau W \sigma_{k+1}, \quad
    \sigma_{k+1} \in \mathrm{Sgn}(e_{k+1})

where :math:`\tilde e_{k+1}` is the error the step would end with without
injection. With :math:`w = \tilde e_{k+1} + \tau z_k` it has a unique solution:

- :math:`|w| \le \tau^2 W`: :math:`e_{k+1} = 0`, :math:`\sigma = w/(\tau^2 W)`
  (exact sliding in one step, no chattering);
- otherwise :math:`\sigma = \mathrm{sgn}(w)` and :math:`r = |e_{k+1}|` solves
  :math:`r + \tau\lambda r^{\rho} = |w| - \tau^2 W`; for
  :math:`\rho = 1/2` this is a quadratic in :math:`\sqrt r`.

:func:`implicit_super_twisting_step` is the plain step (numpy);
:func:`st_lanes` the same step over the compiled loop's lanes (numba source,
compiled by :mod:`smartbeam_cli._kernel`); :func:`c_step` the same step in C for
``smartbeam export``. This module may import numpy, math and :mod:`smartbeam_cli._c` only.
"""

from __future__ import annotations

import math

import numpy as np

from smartbeam_cli._c import literal


def implicit_super_twisting_step(e_free, z, tau, lam, W, rho):
    r"""One implicit super-twisting step.

    Parameters
    ----------
    e_free : float or ndarray
        Error the step would end with without injection, :math:`\tilde e_{k+1}`.
    z : float or ndarray
        Integral term :math:`z_k` before the step (units of e per s).
    tau : float
        Step, s.
    lam, W : float
        Gains :math:`\lambda` (units of e^(1-rho)/s) and :math:`W` (units of e/s^2).
    rho : float
        Exponent, ``0 < rho <= 0.5``.

    Returns
    -------
    e_new, v, z_new : ndarray
        Error after the step, injection :math:`v_{k+1}` applied over the step
        (``e_new = e_free + tau * v``), and the new integral term.
    """
    e_free = np.asarray(e_free, dtype=float)
    w = e_free + tau * np.asarray(z, dtype=float)
    dead = tau * tau * W
    excess = np.maximum(np.abs(w) - dead, 0.0)
    if rho == 0.5:
        root = 0.5 * (-tau * lam + np.sqrt((tau * lam) ** 2 + 4.0 * excess))
        r = root * root
    else:
        r = _solve_power(excess, tau * lam, rho)
    inside = np.abs(w) <= dead
    sigma = np.where(inside, w / dead, np.sign(w))
    e_new = np.where(inside, 0.0, np.sign(w) * r)
    z_new = z - tau * W * sigma
    v = (e_new - e_free) / tau
    return e_new, v, z_new


def _solve_power(b, a, rho, iterations=200):
    """Solve ``r + a * r**rho = b`` for ``r >= 0`` by bisection (monotone in r)."""
    lo = np.zeros_like(b)
    hi = np.array(b, dtype=float)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        too_big = mid + a * mid**rho > b
        hi = np.where(too_big, mid, hi)
        lo = np.where(too_big, lo, mid)
    return 0.5 * (lo + hi)


def st_lanes(S, L, E_FREE, Z_INT, TAU_V, R, tau, lam, W, rho):
    """Implicit super-twisting step of every lane (compiled by :mod:`smartbeam_cli._kernel`).

    Rows of the state buffer ``S``: ``E_FREE`` each lane's error without
    injection; ``Z_INT`` is updated in place and ``TAU_V`` receives tau times
    the injection; ``R`` is scratch.
    """
    dead = tau * tau * W
    tl = tau * lam
    tl2 = tl * tl
    # r = |e_new| solves r + tau lam r^rho = excess; closed form for rho = 1/2,
    # in its own loop so that it vectorises across lanes.
    for ln in range(L):
        w = S[E_FREE, ln] + tau * S[Z_INT, ln]
        excess = max(abs(w) - dead, 0.0)
        if rho == 0.5:
            root = 0.5 * (-tl + math.sqrt(tl2 + 4.0 * excess))
            S[R, ln] = root * root
        else:
            S[R, ln] = excess
    if rho != 0.5:
        for ln in range(L):
            target = S[R, ln]
            lo, hi = 0.0, target
            for _ in range(200):
                mid = 0.5 * (lo + hi)
                if mid + tl * mid**rho > target:
                    hi = mid
                else:
                    lo = mid
            S[R, ln] = 0.5 * (lo + hi)
    for ln in range(L):
        e_free = S[E_FREE, ln]
        w = e_free + tau * S[Z_INT, ln]
        sg = 1.0 if w > 0 else -1.0
        inside = abs(w) <= dead
        sigma = w / dead if inside else sg
        e_new = 0.0 if inside else sg * S[R, ln]
        v = (e_new - e_free) / tau
        S[Z_INT, ln] = S[Z_INT, ln] - tau * W * sigma
        S[TAU_V, ln] = tau * v


def c_step(tau, lam, W, rho, precision="double") -> str:
    """:func:`st_lanes` for one run in C99: ``sb_super_twisting(e_free, &z_int, &tau_v)``.

    The same operations in the same order (the exported controller computes the engines'
    numbers); ``sb_real``, ``SB_MAX``, ``SB_FABS``, ``SB_SQRT`` and ``SB_POW`` are the
    composing source's (:mod:`smartbeam_cli.export`).
    """
    def c(x):
        return literal(x, precision)

    if rho == 0.5:
        solve = (f"    root = {c(0.5)} * (-tl + SB_SQRT(tl * tl + {c(4.0)} * excess));\n"
                 "    r = root * root;\n")
    else:  # r + tau lam r^rho = excess, by bisection as the engines solve it
        solve = ("    lo = 0; hi = excess;\n"
                 "    for (i = 0; i < 200; ++i) {\n"
                 f"        mid = {c(0.5)} * (lo + hi);\n"
                 f"        if (mid + tl * SB_POW(mid, {c(rho)}) > excess) hi = mid;\n"
                 "        else lo = mid;\n"
                 "    }\n"
                 f"    r = {c(0.5)} * (lo + hi);\n")
    locals_ = "sb_real root;" if rho == 0.5 else "sb_real lo, hi, mid; int i;"
    return (
        "/* Implicit super-twisting step (smartbeam_cli.observers.super_twisting): the error\n"
        "   without injection in, the integral term updated, tau times the injection out. */\n"
        "static void sb_super_twisting(sb_real e_free, sb_real *z_int, sb_real *tau_v)\n{\n"
        f"    const sb_real tau = {c(tau)}, W = {c(W)};\n"
        f"    const sb_real dead = tau * tau * W, tl = tau * {c(lam)};\n"
        f"    sb_real w, excess, r, sg, sigma, e_new, v; {locals_}\n"
        "    w = e_free + tau * *z_int;\n"
        f"    excess = SB_MAX(SB_FABS(w) - dead, {c(0.0)});\n"
        + solve +
        f"    sg = w > 0 ? {c(1.0)} : {c(-1.0)};\n"
        "    sigma = SB_FABS(w) <= dead ? w / dead : sg;\n"
        f"    e_new = SB_FABS(w) <= dead ? {c(0.0)} : sg * r;\n"
        "    v = (e_new - e_free) / tau;\n"
        "    *z_int = *z_int - tau * W * sigma;\n"
        "    *tau_v = tau * v;\n"
        "}\n")
