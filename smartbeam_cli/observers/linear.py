r"""Linear observers: the step shared by the Luenberger observer and the Kalman filter.

A linear observer holds a state :math:`w` whose first ``n`` entries estimate
:math:`x` (further entries: a disturbance model's states). Each sample, with the
measurement :math:`\mu(k)` (one number, or every sensor's reading):

.. math::

    \hat w(k) &= w(k) + M\,\big(\mu(k) - H w(k)\big)
        \quad\text{(current form; } M = 0 \text{ in prediction form)} \\
    w(k+1) &= A_w \hat w(k) + B_w u(k) - G\,\big(H \hat w(k) - \mu(k)\big)

and the controller reads :math:`\hat x(k) = \hat w_{1..n}(k)`. The compiled lane
step of the same equations is :func:`injection_lanes` (compiled by
:mod:`smartbeam_cli._kernel`, which composes it with the other blocks); :func:`c_steps`
writes them in C for ``smartbeam export`` (:mod:`smartbeam_cli.export`).

This module may import numpy, :mod:`smartbeam_cli._c` and
:mod:`smartbeam_cli.observers.base` only.
"""

from __future__ import annotations

import numpy as np

from smartbeam_cli._c import array, dot, literal
from smartbeam_cli.observers.base import (
    STEP_LINEAR_CURRENT,
    STEP_PREDICTION,
    STEP_SUPER_TWISTING,
    Observer,
)


class LinearObserver(Observer):
    """A linear observer given by its matrices (see the module docstring).

    Parameters
    ----------
    n : int
        Number of plant states (the first entries of ``w``).
    Aw : ndarray (n_w, n_w)
    Bw : ndarray (n_w,)
    H : ndarray (NV, n_w)
        Measurement rows of ``w``.
    M, G : ndarray (n_w, NV)
        Current-form correction gain (zeros in prediction form) and prediction gain.
    vector : bool
        The measurement is every sensor's reading, not one number.
    Dprev, Dff : ndarray (n_w,), optional
        Rows of ``w_hat`` estimating ``d(k-1)`` and ``d(k)`` (none by default).
    """

    def __init__(self, n, Aw, Bw, H, M, G, vector=False, Dprev=None, Dff=None):
        self.n = int(n)
        self.Aw = np.asarray(Aw, dtype=float)
        self.n_state = self.Aw.shape[0]
        self.Bw = np.asarray(Bw, dtype=float).reshape(self.n_state)
        self.H = np.atleast_2d(np.asarray(H, dtype=float))
        self.M = np.asarray(M, dtype=float).reshape(self.n_state, -1)
        self.G = np.asarray(G, dtype=float).reshape(self.n_state, -1)
        self.vector = bool(vector)
        self.form = "current" if np.any(self.M) else "prediction"
        self.has_disturbance_estimate = Dprev is not None
        self.Dprev = np.zeros(self.n_state) if Dprev is None else np.asarray(Dprev, float)
        self.Dff = self.Dprev if Dff is None else np.asarray(Dff, float)

    def initial_state(self, x_hat0):
        w = np.zeros(self.n_state)
        w[: self.n] = x_hat0
        return w

    def correct(self, state, y_meas, use=True):
        if self.form == "prediction":
            return state, state[: self.n]
        innovation = np.where(use, np.atleast_1d(y_meas) - self.H @ state, 0.0)
        w_hat = state + self.M @ innovation
        return w_hat, w_hat[: self.n]

    def predict(self, state, x_hat, y_meas, u, use=True):
        residual = np.where(use, self.H @ state - np.atleast_1d(y_meas), 0.0)
        return self.Aw @ state + u * self.Bw - self.G @ residual

    def disturbance_estimate(self, state):
        return float(self.Dprev @ state)

    def disturbance_feedforward(self, state, k):
        return float(self.Dff @ state)

    def packing(self):
        return {"step": STEP_LINEAR_CURRENT if self.form == "current" else STEP_PREDICTION,
                "H": self.H, "Aw": self.Aw, "Bw": self.Bw, "M": self.M, "G": self.G,
                "Dprev": self.Dprev, "Dff": self.Dff, "vector": self.vector,
                "has_estimate": self.has_disturbance_estimate, "st": np.zeros(5)}


def injection_lanes(S, L, W, XH, V, M_t, NO, NV):
    """Every lane's corrected state ``XH = W + M V`` (rows of ``S``; ``M_t`` row-major).

    The compiled counterpart of the correction above and of the HOSM's
    ``x_prior + tau v G_n`` (with ``V`` holding tau v and ``M = G_n``); numba
    source, compiled by :mod:`smartbeam_cli._kernel` (plain Python runs it too).
    """
    for i in range(NO):
        for ln in range(L):
            a = S[W + i, ln] + S[V, ln] * M_t[i * NV]
            for j in range(1, NV):
                a += S[V + j, ln] * M_t[i * NV + j]
            S[XH + i, ln] = a


def innovation_lanes(S, L, W, V, Z, Y_MEAS, MASK, H_t, NO, NV, vector):
    """Every lane's innovation ``V = mu - H W``: ``mu`` the sensors ``Z`` or ``Y_MEAS``.

    A channel whose mask (row ``MASK + j`` for a vector measurement, ``MASK`` for the
    one measurement) is 0 has no reading this sample: its innovation is 0.
    """
    for j in range(NV):
        for ln in range(L):
            p = H_t[j * NO] * S[W, ln]
            for i in range(1, NO):
                p += H_t[j * NO + i] * S[W + i, ln]
            mu = S[Z + j, ln] if vector else S[Y_MEAS, ln]
            used = S[MASK + j, ln] if vector else S[MASK, ln]
            S[V + j, ln] = mu - p if used > 0 else 0.0


def c_steps(pack: dict, masked: bool, precision: str = "double") -> dict:
    """The observer's correction, estimate rows and prediction in C (its ``packing()``).

    Returns the constants and the code of each phase, in the compiled loop's order of
    operations: ``innovation`` (current form: ``v = mu - H w``, 0 for a missing
    channel), ``injection`` (``w_hat = w + M v``, or ``w`` itself in prediction form),
    ``estimates`` (a disturbance model's rows ``Dff``, ``Dprev``), ``residual`` (``H w_hat
    - mu``) and ``prediction`` (``w(k+1) = Aw w_hat + Bw u - G r``). Names of the composing
    source (:mod:`smartbeam_cli.export`): ``s->w``, ``xh``, ``v``, ``res``, ``mu(j)``,
    ``used(j)``, ``ua`` (the applied u).
    """
    H, Aw, M, G = (np.atleast_2d(pack[k]) for k in ("H", "Aw", "M", "G"))
    no, nv = Aw.shape[0], H.shape[0]
    consts = [array("SB_H", H, precision), array("SB_AW", Aw, precision),
              array("SB_BW", pack["Bw"], precision), array("SB_G", G, precision)]
    code = {"innovation": "", "injection": "", "estimates": ""}
    zero = literal(0.0, precision)
    if pack["step"] == STEP_LINEAR_CURRENT:
        code["innovation"] = (
            "    /* Current-form innovation v = mu - H w (0 where a channel has no reading). */\n"
            "    for (j = 0; j < SB_NV; ++j) {\n"
            "    " + dot("SB_H[j]", "s->w", no, "p") + "\n"
            f"        v[j] = used(j) ? mu(j) - p : {zero};\n"
            "    }\n")
    if pack["step"] == STEP_PREDICTION:
        code["injection"] = "    for (i = 0; i < SB_NW; ++i) xh[i] = s->w[i];\n"
    else:
        consts.append(array("SB_M", M, precision))
        code["injection"] = (
            "    /* The corrected state w_hat = w + M v. */\n"
            "    for (i = 0; i < SB_NW; ++i) {\n"
            "        a = s->w[i] + v[0] * SB_M[i][0];\n"
            "        for (j = 1; j < SB_NV; ++j) a += v[j] * SB_M[i][j];\n"
            "        xh[i] = a;\n"
            "    }\n")
    if pack["has_estimate"] and pack["step"] != STEP_SUPER_TWISTING:
        consts += [array("SB_DFF", pack["Dff"], precision),
                   array("SB_DPREV", pack["Dprev"], precision)]
        code["estimates"] = (
            "    /* The disturbance model's estimates of d(k) (feed-forward) and d(k-1). */\n"
            "    " + dot("SB_DFF", "xh", no, "s->d_ff") + "\n"
            "    if (s->started) {\n"
            "    " + dot("SB_DPREV", "xh", no, "s->d_hat") + "\n"
            "    }\n")
    mask = (f"        if (!used(j)) r = {zero};\n" if masked else "")
    code["residual"] = (
        "    /* The residual after correction, fed back by the prediction. */\n"
        "    for (j = 0; j < SB_NV; ++j) {\n"
        "    " + dot("SB_H[j]", "xh", no, "r") + "\n"
        "        r = r - mu(j);\n" + mask +
        "        res[j] = r;\n"
        "    }\n")
    code["prediction"] = (
        "    /* The prediction w(k+1) = Aw w_hat + Bw u - G r. */\n"
        "    for (i = 0; i < SB_NW; ++i) {\n"
        "    " + dot("SB_AW[i]", "xh", no, "a") + "\n"
        "        a = a + ua * SB_BW[i];\n"
        "        for (j = 0; j < SB_NV; ++j) a = a - res[j] * SB_G[i][j];\n"
        "        wn[i] = a;\n"
        "    }\n"
        "    for (i = 0; i < SB_NW; ++i) s->w[i] = wn[i];\n")
    return {"consts": "\n".join(consts), "nw": no, "nv": nv, **code}
