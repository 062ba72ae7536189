r"""Subspace identification of a discrete state-space model from measured inputs and outputs.

The past-output MOESP method (Verhaegen, Int. J. Control 1994; Verhaegen and Verdult,
*Filtering and System Identification*, 2007, Ch. 9) identifies

.. math::

    x(k+1) = A x(k) + B u(k), \qquad y(k) = C x(k) + D u(k) + v(k)

of order ``n`` from ``N`` samples of the inputs ``u`` (m) and the outputs ``y`` (l), with
``v`` white measurement noise (output error), in four steps:

1. The block Hankel matrices of ``s`` block rows of the future inputs :math:`U_f`, the
   past inputs and outputs :math:`Z_p = [U_p; Y_p]` (the instrument) and the future
   outputs :math:`Y_f` are factored together, :math:`[U_f; Z_p; Y_f] = L Q^T` (an LQ
   factorisation: the QR factorisation of the transpose, :func:`scipy.linalg.qr`).
2. :math:`L_{32}`, the part of :math:`Y_f` that :math:`Z_p` explains once :math:`U_f` is
   projected out, has the column space of the extended observability matrix
   :math:`\mathcal O_s = [C; CA; \dots; CA^{s-1}]`: its SVD :math:`U \Sigma V^T` gives
   :math:`\mathcal O_s = U_n \Sigma_n^{1/2}`. The singular values :math:`\Sigma` show the
   order: ``n`` of them stand above the noise floor.
3. :math:`C` is the first block row of :math:`\mathcal O_s`, and :math:`A` solves the
   shift equation :math:`\mathcal O_s^{\uparrow} A = \mathcal O_s^{\downarrow}` in the
   least-squares sense.
4. With A and C fixed, the output is linear in ``B``, ``D`` and the initial state
   :math:`x(0)`: :math:`y(k) = C A^k x(0) + \sum_{t<k} C A^{k-1-t} B u(t) + D u(k)`,
   solved by linear least squares (:func:`numpy.linalg.lstsq`) over the whole record.

A sampled structure (zero-order hold, output read before the input changes) has
``D = 0``, the default. The modes are those of the eigenvalues ``z`` of A:
:math:`s = \ln z / \tau`, frequency :math:`|s| / 2\pi`, damping ratio :math:`-\mathrm{Re}\,s
/ |s|`; the continuous model is :math:`A_c = \mathrm{logm}(A)/\tau`, :math:`B_c = (A - I)^{-1}
A_c B` (the exact inverse of the zero-order hold), where the logarithm is real.

This module may import numpy and scipy; it reads no file (see
:func:`smartbeam_cli.excitation.read_columns`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from smartbeam_cli.errors import DesignError


@dataclass(frozen=True)
class Model:
    """An identified discrete model ``x(k+1) = A x + B u``, ``y = C x + D u``.

    Attributes
    ----------
    A, B, C, D : ndarray
        (n, n), (n, m), (l, n), (l, m).
    tau : float
        Sampling interval, s.
    x0 : ndarray (n,)
        Initial state of the estimation record.
    singular_values : ndarray
        Of step 2 (module docstring), largest first, of the data scaled to unit largest
        deviation from the mean: the order's evidence.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    tau: float
    x0: np.ndarray
    singular_values: np.ndarray

    @property
    def order(self) -> int:
        """Number of states, n."""
        return self.A.shape[0]

    def simulate(self, u: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """Outputs (N, l) for inputs ``u`` (N, m) from ``x0`` (default zeros), noise-free."""
        import scipy.signal

        u = np.asarray(u, dtype=float).reshape(len(u), -1)
        x0 = np.zeros(self.order) if x0 is None else x0
        _, y, _ = scipy.signal.dlsim((self.A, self.B, self.C, self.D, self.tau), u, x0=x0)
        return np.asarray(y).reshape(len(u), -1)

    def modes(self) -> list[dict]:
        r"""Each oscillating mode (one of each conjugate pair) and each real pole.

        ``frequency_hz`` (the undamped natural frequency :math:`|s|/2\pi`),
        ``damping_ratio`` and the discrete eigenvalue, lowest frequency first.
        """
        out = []
        for z in np.linalg.eigvals(self.A):
            if z.imag < -1e-12 * abs(z):
                continue
            s = np.log(complex(z)) / self.tau
            wn = abs(s)
            out.append({"frequency_hz": wn / (2 * np.pi),
                        "damping_ratio": -s.real / wn if wn > 0 else float("nan"),
                        "eigenvalue": [float(z.real), float(z.imag)]})
        return sorted(out, key=lambda mode: mode["frequency_hz"])

    def response(self, frequency: np.ndarray) -> np.ndarray:
        """Frequency response (len(f), l, m) at ``frequency`` (Hz): ``C (zI - A)^-1 B + D``.

        One linear solve per frequency on the state space (a transfer function of a
        lightly damped model is badly conditioned).
        """
        z = np.exp(2j * np.pi * np.asarray(frequency, dtype=float) * self.tau)
        eye = np.eye(self.order)
        return np.array([self.C @ np.linalg.solve(zk * eye - self.A, self.B) + self.D
                         for zk in z])

    def continuous(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(A_c, B_c)`` of the zero-order-hold model this is, or None where none is real.

        None when an eigenvalue of A lies on the closed negative real axis (no real
        logarithm) or at 1 (an integrator: ``A - I`` is singular).
        """
        import scipy.linalg

        z = np.linalg.eigvals(self.A)
        if np.any((np.abs(z.imag) <= 1e-9 * np.maximum(np.abs(z), 1e-300)) & (z.real <= 0)):
            return None
        if np.min(np.abs(z - 1.0)) < 1e-9:
            return None
        Ac = scipy.linalg.logm(self.A) / self.tau
        if np.max(np.abs(np.imag(Ac))) > 1e-9 * max(np.max(np.abs(Ac)), 1e-300):
            return None
        Ac = np.real(Ac)
        Bc = np.linalg.solve(self.A - np.eye(self.order), Ac @ self.B)
        return Ac, Bc


def _hankel(w: np.ndarray, start: int, rows: int, cols: int) -> np.ndarray:
    """Block Hankel matrix of ``rows`` block rows of ``w`` (N, c) from sample ``start``."""
    return np.vstack([w[start + r: start + r + cols].T for r in range(rows)])


def moesp(u: np.ndarray, y: np.ndarray, order: int, tau: float, horizon: int | None = None,
          feedthrough: bool = False) -> Model:
    """Identify a model of ``order`` states by past-output MOESP (module docstring).

    Parameters
    ----------
    u : ndarray (N, m)
        Inputs, V.
    y : ndarray (N, l)
        Outputs, V.
    order : int
        States of the model, ``n``.
    tau : float
        Sampling interval, s.
    horizon : int, optional
        Block rows ``s`` of the Hankel matrices (default ``max(2 n, 20)``); more
        averages the noise better, and needs ``s > n``.
    feedthrough : bool
        Estimate ``D`` (default: ``D = 0``, as for a sampled structure).

    Raises
    ------
    DesignError
        The record is too short for the horizon, an input is constant (it excites
        nothing), or the order exceeds what the data can show.
    """
    import scipy.linalg

    u = np.asarray(u, dtype=float).reshape(len(u), -1)
    y = np.asarray(y, dtype=float).reshape(len(y), -1)
    N, m = u.shape
    ny = y.shape[1]
    s = max(2 * order, 20) if horizon is None else int(horizon)
    if order < 1:
        raise DesignError(f"must be at least 1, got {order}", key="--order")
    if s <= order:
        raise DesignError(f"must exceed the order {order}, got {s}", key="--horizon")
    cols = N - 2 * s + 1
    if cols < 2 * s * (m + ny):
        raise DesignError(f"{N} samples are too few for a horizon of {s} block rows (need "
                          f"at least {2 * s * (m + ny) + 2 * s - 1}; a smaller --order or "
                          "--horizon needs fewer)", key="--horizon" if horizon else "--order")
    # Each signal scaled by its largest deviation from its mean (the factorisations then
    # see numbers of one size whatever the units, 1e-200 V or 1e200 V: a variance of
    # 1e-200 V would underflow), the model scaled back at the end.
    su = np.max(np.abs(u - u.mean(axis=0)), axis=0)
    sy = np.max(np.abs(y - y.mean(axis=0)), axis=0)
    for i in range(m):
        if not su[i] > 0:
            raise DesignError(f"input {i + 1} is constant: it excites nothing", key="--input")
    for i in range(ny):
        if not sy[i] > 0:
            raise DesignError(f"output {i + 1} is constant: it shows nothing", key="--output")
    u, y = u / su, y / sy
    if m > 1 and np.linalg.cond(np.corrcoef(u.T)) > 1e10:
        raise DesignError("the inputs are collinear (one is a multiple of another): their "
                          "effects cannot be told apart", key="--input")
    H = np.vstack([_hankel(u, s, s, cols), _hankel(u, 0, s, cols), _hankel(y, 0, s, cols),
                   _hankel(y, s, s, cols)]) / math.sqrt(cols)
    L = scipy.linalg.qr(H.T, mode="r")[0][: H.shape[0]].T
    sm, sl = s * m, s * ny
    L32 = L[2 * sm + sl:, sm: 2 * sm + sl]
    U, sv, _ = np.linalg.svd(L32)
    if order > min(L32.shape):
        raise DesignError(f"must be at most {min(L32.shape)} for this horizon", key="order")
    Os = U[:, :order] * np.sqrt(sv[:order])
    C = Os[:ny]
    A = np.linalg.lstsq(Os[:-ny], Os[ny:], rcond=None)[0]
    B, D, x0 = _input_matrices(A, C, u, y, feedthrough)
    return Model(A, B / su, C * sy[:, None], D * sy[:, None] / su, float(tau), x0, sv)


def _input_matrices(A, C, u, y, feedthrough):
    """Step 4 (module docstring): ``B``, ``D`` and ``x(0)`` by linear least squares."""
    n, (N, m), ny = A.shape[0], u.shape, C.shape[0]
    # Every regressor's state at once: column p + n q of Z is the state driven by u_q
    # into state p alone, the last n columns A^k (the initial state's).
    Z = np.zeros((n, n * m + n))
    Z[:, n * m:] = np.eye(n)
    inject = np.zeros((n, n * m + n))
    rows = np.empty((N, ny, n * m + n))
    for k in range(N):
        rows[k] = C @ Z
        for q in range(m):
            inject[:, q * n:(q + 1) * n] = u[k, q] * np.eye(n)
        Z = A @ Z + inject
    regress = rows.reshape(N * ny, -1)
    if feedthrough:  # y(k) gets D u(k): column (i, q) is u_q(k) on output i
        extra = np.zeros((N, ny, ny * m))
        for i in range(ny):
            extra[:, i, i * m:(i + 1) * m] = u
        regress = np.hstack([regress, extra.reshape(N * ny, -1)])
    theta = np.linalg.lstsq(regress, y.reshape(-1), rcond=None)[0]
    B = theta[: n * m].reshape(m, n).T
    x0 = theta[n * m: n * m + n]
    D = theta[n * m + n:].reshape(ny, m) if feedthrough else np.zeros((ny, m))
    return B, D, x0


def fit(y: np.ndarray, y_model: np.ndarray) -> dict[str, list[float]]:
    """Per output, in %: the NRMSE fit and the variance accounted for.

    ``nrmse_fit`` = 100 (1 - |y - y_model| / |y - mean y|) (MATLAB's ``compare``) and
    ``vaf`` = 100 (1 - var(y - y_model) / var(y)).
    """
    y = np.asarray(y, float).reshape(len(y), -1)
    e = y - np.asarray(y_model, float).reshape(y.shape)
    scale = np.max(np.abs(y), axis=0)  # squares of 1e-200 V would underflow
    scale = np.where(scale > 0, scale, 1.0)
    y, e = y / scale, e / scale
    spread = np.linalg.norm(y - y.mean(axis=0), axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        nrmse = 100 * (1 - np.linalg.norm(e, axis=0) / spread)
        vaf = 100 * (1 - e.var(axis=0) / y.var(axis=0))
    # None where the part has no spread (one sample, a constant output): no fit is defined.
    return {name: [float(v) if np.isfinite(v) else None for v in values]
            for name, values in (("nrmse_fit", nrmse), ("vaf", vaf))}


#: The input roles of a plant block: the control input (``B``) and the disturbance (``E``).
ROLES = ("u", "d")


def parse_inputs(specs: list[str]) -> list[tuple[str, str | None]]:
    """``--input`` values as ``(column, role)``: ``COL``, ``u=COL`` or ``d=COL``.

    A column named ``u`` or ``d`` has that role; otherwise the first unnamed input is the
    control input and the second the disturbance.

    Raises
    ------
    DesignError
        An unknown role, a role or a column given twice.
    """
    parsed = []
    for spec in specs:
        role, sep, column = spec.partition("=")
        if not sep:
            role, column = None, spec
        elif role not in ROLES:
            raise DesignError(f"role must be one of {ROLES} (u: the control input, d: the "
                              f"disturbance), got {role!r} in {spec!r}", key="--input")
        if not column:
            raise DesignError(f"no column in {spec!r}", key="--input")
        parsed.append((column, role if role else (column if column in ROLES else None)))
    if len(parsed) > len(ROLES):
        raise DesignError(f"a plant has {len(ROLES)} inputs, the control input u and the "
                          f"disturbance d; got {len(parsed)}", key="--input")
    free = iter(r for r in ROLES if r not in {role for _, role in parsed})
    parsed = [(c, role if role else next(free, None)) for c, role in parsed]
    for what, values in (("column", [c for c, _ in parsed]), ("role", [r for _, r in parsed])):
        twice = next((v for v in values if v is not None and values.count(v) > 1), None)
        if twice is not None:
            raise DesignError(f"the {what} {twice!r} is given twice", key="--input")
    return parsed


def even_step(t: np.ndarray, key: str) -> float:
    """The sampling interval of the times ``t``, s; DesignError unless evenly spaced."""
    if len(t) < 2:
        raise DesignError(f"needs at least two rows, got {len(t)}", key="DATA")
    steps = np.diff(t)
    if not np.all(steps > 0):
        row = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise DesignError(f"line {row + 2}: time does not increase", key=key)
    typical = float(np.median(steps))
    off = np.flatnonzero(np.abs(steps - typical) > 1e-6 * typical)
    if off.size:
        row = int(off[0]) + 1
        raise DesignError(f"line {row + 2}: samples are not evenly spaced (a step "
                          f"of {steps[off[0]]:.6g} s, most are {typical:.6g} s); resample the "
                          "record, or give --tau and no time column", key=key)
    # The mean step, to 12 digits: times printed to ~10 digits round each step differently.
    return float(f"{(t[-1] - t[0]) / (len(t) - 1):.12g}")


def check_tau(tau: float, t: np.ndarray, time_column: str) -> None:
    """DesignError unless evenly spaced times ``t`` step by ``tau`` s (given as --tau).

    Times that are not evenly spaced (:func:`even_step` refuses them) pass: --tau is then
    the record's interval, as that error suggests.
    """
    try:
        step = even_step(t, "--time-column")
    except DesignError:
        return
    if abs(step - tau) > 1e-6 * tau:
        raise DesignError(f"{tau:g} s, but the time column {time_column!r} steps by "
                          f"{step:.6g} s: give one of the two", key="--tau")


def study(u: np.ndarray, y: np.ndarray, tau: float, order: int, inputs, outputs,
          validation: float = 0.3, horizon: int | None = None) -> tuple[Model, dict]:
    """Identify on the first ``1 - validation`` of the record, check on the rest.

    Returns the model and the document of ``identify.json``: the fit per output on the
    estimation and the validation parts (the model run free from its estimated initial
    state over the whole record), the singular values, the modes, the estimated noise
    variance of each output (its residual's variance on the estimation part), and the
    continuous model where it exists.
    """
    if not 0 <= validation < 1:
        raise DesignError(f"must be in [0, 1), got {validation}", key="--validation")
    N = len(u)
    n_est = int(round(N * (1 - validation)))
    if 0 < N - n_est < 2:
        raise DesignError(f"leaves {N - n_est} sample of {N} for validation: give 0 (none) or "
                          "a larger share", key="--validation")
    try:
        model = moesp(u[:n_est], y[:n_est], order, tau, horizon)
    except DesignError as exc:
        for i, (column, role) in enumerate(inputs):
            if exc.reason.startswith(f"input {i + 1} is constant"):
                hint = (" (a smartbeam run has u = 0 without a controller: identify with "
                        "--input d alone, or drive the control actuator too; see "
                        "docs/identify.md)" if role == "u" else "")
                raise DesignError(f"the input {column!r} is constant: it excites nothing"
                                  f"{hint}", key="--input") from None
        for i, column in enumerate(outputs):
            if exc.reason.startswith(f"output {i + 1} is constant"):
                raise DesignError(f"the output {column!r} is constant: it shows nothing",
                                  key="--output") from None
        if validation and exc.key in ("--horizon", "--order") and "too few" in exc.reason:
            raise DesignError(f"the estimation part ({n_est} of {N} samples): "
                              f"{exc.reason}", key=exc.key) from None
        raise
    except np.linalg.LinAlgError as exc:
        raise DesignError(f"the identification failed ({exc}): check that the inputs vary "
                          "independently and that the order suits the data",
                          key="--order") from None
    y_model = model.simulate(u, model.x0)
    doc = {"method": "past-output MOESP", "order": order,
           "horizon": max(2 * order, 20) if horizon is None else int(horizon),
           "tau": tau, "samples": {"estimation": n_est, "validation": N - n_est},
           "inputs": [{"column": c, "role": r} for c, r in inputs], "outputs": list(outputs),
           "fit_estimation": fit(y[:n_est], y_model[:n_est]),
           "singular_values": model.singular_values.tolist(), "modes": model.modes(),
           "noise_variance": (y[:n_est] - y_model[:n_est]).var(axis=0).tolist(),
           "A": model.A.tolist(), "B": model.B.tolist(), "C": model.C.tolist(),
           "x0": model.x0.tolist()}
    if N - n_est > 0:
        doc["fit_validation"] = fit(y[n_est:], y_model[n_est:])
    cont = model.continuous()
    doc["continuous"] = None if cont is None else {"A": cont[0].tolist(),
                                                   "B": cont[1].tolist()}
    return model, doc


def model_yaml(model: Model, doc: dict, source: str) -> str | None:
    """The ``plant:`` block a scenario can use as is (or as its ``design_model:``).

    None without a continuous model or without both input roles (the reason is then
    in ``doc['model_yaml']``). ``C`` is the first output's row; every output's row is in
    a comment, with how far it is from the first.
    """
    import yaml

    roles = {r: i for i, (_, r) in enumerate((i["column"], i["role"]) for i in doc["inputs"])
             if r is not None}
    cont = model.continuous()
    if cont is None:
        doc["model_yaml"] = ("not written: the identified A has an eigenvalue on the negative "
                             "real axis or at 1 (no real continuous model)")
        return None
    if set(roles) != set(ROLES):
        doc["model_yaml"] = ("not written: a plant needs the control input (u) and the "
                             "disturbance (d); give both with --input")
        return None
    Ac, Bc = cont
    plant = {"tau": model.tau, "model": "matrices", "A": Ac.tolist(),
             "B": Bc[:, roles["u"]].tolist(), "E": Bc[:, roles["d"]].tolist(),
             "C": model.C[0].tolist(), "canonical": True}
    modes = ", ".join(f"{m['frequency_hz']:.5g} Hz ({m['damping_ratio']:.3g})"
                      for m in doc["modes"])
    lines = [f"# Identified by smartbeam identify from {source}: {doc['method']}, order "
             f"{doc['order']}, horizon {doc['horizon']}.",
             f"# Modes (damping ratio): {modes}.",
             "# A, B, E: the continuous model (the zero-order hold's exact inverse), 1/s; C: "
             f"the row of output {doc['outputs'][0]!r}."]
    first = np.abs(model.C[0]).max()
    for name, row, var in zip(doc["outputs"], model.C, doc["noise_variance"], strict=True):
        off = np.abs(row - model.C[0]).max() / first
        lines.append(f"# {name}: row {np.round(row, 12).tolist()} ({off:.2g} from the "
                     f"first), residual variance {var:.4g} V^2")
    lines.append("# canonical: the observable canonical form, in which a DSMC's c is given.")
    doc["model_yaml"] = "written"
    return "\n".join(lines) + "\n" + yaml.safe_dump({"plant": plant}, sort_keys=False)


def _poles(theta: np.ndarray, tau: float | None) -> np.ndarray:
    """Each mode's pole from (ln f_k, ln zeta_k): continuous s, or z = exp(s tau)."""
    K = len(theta) // 2
    wn = 2 * np.pi * np.exp(theta[:K])
    zeta = np.exp(theta[K:])
    s = -zeta * wn + 1j * wn * np.sqrt(np.maximum(1 - zeta**2, 0.0))
    return s if tau is None else np.exp(s * tau)


def _modal_basis(x: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """Real-coefficient columns of ``sum_k r_k / (x - p_k) + conj`` and a constant term."""
    cols = []
    for p in poles:
        a, b = 1 / (x - p), 1 / (x - np.conj(p))
        cols += [a + b, 1j * (a - b)]  # Re r_k, Im r_k
    cols.append(np.ones_like(x))  # the modes out of band, as one real constant
    return np.column_stack(cols)


def _residues(x, h, poles, weight):
    """The residues and constant that fit ``h`` best for ``poles`` (linear least squares)."""
    basis = _modal_basis(x, poles) * weight[:, None]
    target = h * weight
    stacked = np.vstack([basis.real, basis.imag])
    theta = np.linalg.lstsq(stacked, np.concatenate([target.real, target.imag]),
                            rcond=None)[0]
    return theta, stacked @ theta - np.concatenate([target.real, target.imag])


def modal_fit(frequency_hz, response, modes: int, tau: float | None = None) -> dict:
    r"""Modal parameters of a measured frequency response (least-squares modal fit).

    The response is fitted by ``modes`` pairs of complex-conjugate poles with their
    residues and a real constant (the modes out of the band),

    .. math::

        H(x) = \sum_k \Big(\frac{r_k}{x - p_k} + \frac{\bar r_k}{x - \bar p_k}\Big) + c,

    with :math:`x = j\omega` (a continuous structure) or, given ``tau``, :math:`x =
    e^{j\omega\tau}` (a sampled one: smartbeam's own FRFs, whose poles are
    :math:`e^{s\tau}`). The residues and ``c`` are linear given the poles and are solved
    for at each step (variable projection); the poles' frequencies and damping ratios
    (on logarithmic scales) by :func:`scipy.optimize.least_squares` on the residual
    relative to :math:`|H|`, from the largest peaks of :math:`|H|` and their half-power
    widths.

    Returns
    -------
    dict
        ``modes`` (frequency Hz, damping ratio, residue), ``constant``,
        ``relative_rms_error`` and the fitted response at the measured frequencies.
    """
    import scipy.optimize
    import scipy.signal

    f = np.asarray(frequency_hz, dtype=float)
    h = np.asarray(response, dtype=complex)
    if f.size != h.size or f.size < 4 * modes + 1:
        raise DesignError(f"{f.size} frequencies are too few for {modes} modes (need more "
                          f"than {4 * modes})", key="--modes")
    if modes < 1:
        raise DesignError(f"must be at least 1, got {modes}", key="--modes")
    if np.any(np.diff(f) <= 0) or not np.all(f > 0):
        raise DesignError("the frequencies must be > 0 and increase", key="--frf")
    if tau is not None and f[-1] >= 0.5 / tau:
        raise DesignError(f"the frequencies reach {f[-1]:g} Hz, at or above the Nyquist "
                          f"frequency {0.5 / tau:g} Hz of tau = {tau:g} s", key="--tau")
    mag = np.abs(h)
    if not np.all(np.isfinite(h)) or not np.all(mag > 0):
        raise DesignError("the response must be finite and nonzero", key="--frf")
    peaks, props = scipy.signal.find_peaks(np.log(mag), prominence=0)
    order = np.argsort(props["prominences"])[::-1][:modes] if peaks.size else []
    starts = sorted(f[peaks[i]] for i in order)
    while len(starts) < modes:  # fewer peaks than modes: spread the rest over the band
        starts.append(f[0] * (f[-1] / f[0]) ** ((len(starts) + 0.5) / modes))
    starts = np.sort(starts)
    zeta0 = []
    for fk in starts:
        i = int(np.argmin(np.abs(f - fk)))
        half = mag[i] / np.sqrt(2)
        lo = i
        while lo > 0 and mag[lo] > half:
            lo -= 1
        hi = i
        while hi < f.size - 1 and mag[hi] > half:
            hi += 1
        zeta0.append(float(np.clip((f[hi] - f[lo]) / (2 * fk), 1e-4, 0.5)))
    w = 2 * np.pi * f
    x = 1j * w if tau is None else np.exp(1j * w * tau)
    weight = 1 / mag

    def residual(theta):
        return _residues(x, h, _poles(theta, tau), weight)[1]

    theta0 = np.concatenate([np.log(starts), np.log(zeta0)])
    lo = np.concatenate([np.full(modes, np.log(f[0] / 2)), np.full(modes, np.log(1e-6))])
    hi = np.concatenate([np.full(modes, np.log(2 * f[-1] if tau is None else
                                               min(2 * f[-1], 0.5 / tau))),
                         np.full(modes, np.log(0.99))])
    fit = scipy.optimize.least_squares(residual, np.clip(theta0, lo + 1e-9, hi - 1e-9),
                                       bounds=(lo, hi), xtol=1e-14, ftol=1e-14, gtol=1e-14,
                                       max_nfev=2000)
    poles = _poles(fit.x, tau)
    coef, _ = _residues(x, h, poles, weight)
    fitted = _modal_basis(x, poles) @ coef
    found = [{"frequency_hz": float(np.exp(fit.x[k])), "damping_ratio": float(np.exp(
        fit.x[modes + k])), "residue": [float(coef[2 * k]), float(coef[2 * k + 1])]}
        for k in range(modes)]
    order = np.argsort([m["frequency_hz"] for m in found])
    return {"method": "modal least squares (variable projection)",
            "domain": "continuous" if tau is None else f"discrete, tau = {tau:g} s",
            "modes": [found[i] for i in order], "constant": float(coef[-1]),
            "relative_rms_error": float(np.sqrt(np.mean(np.abs((fitted - h) / h) ** 2))),
            "fitted": fitted, "status": fit.message}
