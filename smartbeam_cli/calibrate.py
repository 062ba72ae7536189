r"""Finite-element model updating: a beam's parameters adjusted until its modes match targets.

The free parameters :math:`p_j` (any numeric key of ``plant.beam`` or of a patch,
``plant.patches.<i>.<key>``, or of every patch at once, ``plant.patches.*.<key>``) are
found by bounded nonlinear least squares (:func:`scipy.optimize.least_squares`, trust
region reflective) on the relative frequency residuals

.. math::

    r_i(\theta) = \frac{f_i(p) - F_i}{F_i}, \qquad p_j = p_{j,0}\, e^{\theta_j},

where :math:`f_i` is the finite-element model's i-th natural frequency and :math:`F_i`
the target. The logarithmic parameters keep each :math:`p_j` positive and make the
Jacobian dimensionless. With a relative uncertainty :math:`\sigma` of the targets, the
estimates' covariance is :math:`\sigma^2 (J^T J)^{-1}` in :math:`\theta` (so the standard
error of :math:`p_j` is :math:`p_j \sigma \sqrt{[(J^TJ)^{-1}]_{jj}}`, to first order). Two
parameters the targets cannot tell apart (thickness and Young's modulus both scale every
frequency) give a nearly singular :math:`J^T J`: its condition number and the
correlations of the estimates are reported, never hidden. Modal damping is a given of the
finite-element model (``plant.damping``), not a result of it: target damping ratios are
written into the calibrated scenario as they are.

This module may import numpy, scipy and the beam; it reads and writes no file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from smartbeam_cli.errors import DesignError

#: Largest condition number of J^T J (the dimensionless Jacobian's) for which the free
#: parameters count as told apart (their effects on the modes differ by more than ~1 %);
#: beyond, the estimates are reported with a warning.
ILL_CONDITIONED = 1e4
#: Largest |correlation| of two estimates before they are reported as not told apart.
CORRELATED = 0.99


@dataclass(frozen=True)
class Free:
    """One free parameter: its key, its starting value and its bounds (same units)."""

    key: str
    start: float
    low: float
    high: float


def parse_free(spec: str, plant) -> Free:
    """``KEY`` or ``KEY=LOW:HIGH`` of a ``model: beam`` plant spec; default bounds x0.5..x2.

    Raises
    ------
    DesignError
        Not a numeric key of the beam or of a patch, or bad bounds.
    """
    key, sep, bounds = spec.partition("=")
    start = _value(plant, key)
    if not start > 0:
        raise DesignError(f"only a positive quantity can be freed (it is fitted on a "
                          f"logarithmic scale); this one is {start:g}", key=f"--free {key}")
    if sep:
        try:
            low, high = (float(v) for v in bounds.split(":"))
        except ValueError:
            raise DesignError(f"bounds must look like LOW:HIGH, got {bounds!r}",
                              key=f"--free {key}") from None
    else:
        low, high = 0.5 * start, 2.0 * start
    if not (0 < low <= start <= high and math.isfinite(high)):
        raise DesignError(f"bounds must satisfy 0 < LOW <= {start:g} (the scenario's value) "
                          f"<= HIGH < inf, got {low:g}:{high:g}", key=f"--free {key}")
    return Free(key, start, low, high)


def _parts(key: str) -> list[str]:
    parts = key.split(".")
    ok = (len(parts) == 3 and parts[:2] == ["plant", "beam"]) or (
        len(parts) == 4 and parts[:2] == ["plant", "patches"])
    if not ok:
        raise DesignError("must be plant.beam.<key>, plant.patches.<i>.<key> or "
                          "plant.patches.*.<key>", key=f"--free {key}")
    return parts


def _patches(plant, index: str, key: str) -> list[int]:
    if index == "*":
        if not plant.patches:
            raise DesignError("the beam has no patches", key=f"--free {key}")
        return list(range(len(plant.patches)))
    if not index.isdigit() or int(index) >= len(plant.patches):
        raise DesignError(f"no patch {index} (the beam has {len(plant.patches)})",
                          key=f"--free {key}")
    return [int(index)]


_NOT_FREE = {"name", "role", "side"}


def _value(plant, key: str) -> float:
    """The scenario's value of ``key`` (the first patch's for ``*``)."""
    parts = _parts(key)
    if parts[1] == "beam":
        obj, name = plant.beam, parts[2]
    else:
        obj, name = plant.patches[_patches(plant, parts[2], key)[0]], parts[3]
    value = getattr(obj, name, None) if name not in _NOT_FREE else None
    if not isinstance(value, float):
        raise DesignError(f"{name!r} is not a numeric key of the "
                          f"{'beam' if parts[1] == 'beam' else 'patch'}", key=f"--free {key}")
    if parts[1] == "patches" and parts[2] == "*":
        values = {getattr(q, name) for q in plant.patches}
        if len(values) > 1:
            raise DesignError(f"the patches' {name} differ ({sorted(values)}): free them one "
                              "by one", key=f"--free {key}")
    return value


def _no_overlap(plant, keys: list[str]) -> None:
    """Refuse two keys that set the same quantity (a patch's and every patch's)."""
    seen: dict = {}
    for key in keys:
        parts = _parts(key)
        targets = ([("beam", parts[2])] if parts[1] == "beam" else
                   [(i, parts[3]) for i in _patches(plant, parts[2], key)])
        for t in targets:
            if t in seen:
                raise DesignError(f"{seen[t]} and {key} set the same quantity", key="--free")
            seen[t] = key


def with_values(plant, values: dict[str, float]):
    """The plant spec with each free key set to its value (a copy; nothing validated)."""
    beam, patches = plant.beam, list(plant.patches)
    for key, value in values.items():
        parts = _parts(key)
        if parts[1] == "beam":
            beam = beam.model_copy(update={parts[2]: float(value)})
        else:
            for i in _patches(plant, parts[2], key):
                patches[i] = patches[i].model_copy(update={parts[3]: float(value)})
    return plant.model_copy(update={"beam": beam, "patches": patches})


def frequencies(plant, count: int) -> np.ndarray:
    """The first ``count`` natural frequencies of a ``model: beam`` spec, Hz."""
    from smartbeam_cli.beam import Beam, Patch, assemble

    fe = assemble(Beam(**plant.beam.model_dump()),
                  [Patch(**q.model_dump()) for q in plant.patches], plant.elements)
    if count > fe.K.shape[0]:
        raise DesignError(f"{count} target frequencies, but the mesh has {fe.K.shape[0]} "
                          "degrees of freedom", key="--target-frequencies")
    return fe.frequencies_hz(count)


def calibrate(plant, targets_hz, free: list[Free], uncertainty: float = 0.01) -> dict:
    """Fit the free parameters to the target frequencies (module docstring).

    Parameters
    ----------
    plant : PlantSpec
        A ``model: beam`` plant.
    targets_hz : sequence of float
        The first modes' target frequencies, Hz, in order.
    free : list of Free
    uncertainty : float
        Relative standard deviation of each target (for the standard errors).

    Returns
    -------
    dict
        ``parameters`` (key, start, estimate, bounds, standard error, at a bound),
        ``frequencies`` (target, before, after, residual %), ``condition_number``,
        ``correlation``, ``warnings``, ``status`` and ``evaluations``.
    """
    import scipy.optimize

    if plant.model != "beam":
        raise DesignError("calibrate updates a finite-element beam: the plant must be "
                          "model: beam", key="plant.model")
    F = np.asarray(targets_hz, dtype=float)
    if F.size == 0 or not np.all(np.isfinite(F) & (F > 0)):
        raise DesignError("must be finite frequencies > 0, Hz", key="--target-frequencies")
    if np.any(np.diff(F) <= 0):
        raise DesignError("must increase: the i-th target is the model's i-th mode",
                          key="--target-frequencies")
    if not free:
        raise DesignError("give at least one parameter to adjust", key="--free")
    keys = [f.key for f in free]
    _no_overlap(plant, keys)
    p0 = np.array([f.start for f in free])

    def model_hz(theta):
        return frequencies(with_values(plant, dict(zip(keys, p0 * np.exp(theta),
                                                       strict=True))), F.size)

    def residual(theta):
        return (model_hz(theta) - F) / F

    lo = np.log([f.low / f.start for f in free])
    hi = np.log([f.high / f.start for f in free])
    # A bound equal to the start (LOW = value) needs a sliver of room for the solver.
    lo, hi = np.minimum(lo, -1e-12), np.maximum(hi, 1e-12)
    before = model_hz(np.zeros(len(free)))
    # The finite-element frequencies are accurate to ~1e-8 relative (the lowest
    # eigenvalues of a stiff pencil), so the Jacobian's differences take steps of 1e-4 in
    # ln p (central: truncation ~1e-8, rounding ~1e-4 of each entry), not scipy's 1e-8.
    fit = scipy.optimize.least_squares(residual, np.zeros(len(free)), bounds=(lo, hi),
                                       jac="3-point", diff_step=1e-4, x_scale=1.0,
                                       xtol=1e-12, ftol=1e-12, gtol=1e-12)
    p = p0 * np.exp(fit.x)
    after = model_hz(fit.x)
    # The Jacobian at the estimate for the errors and the conditioning: central differences
    # of 1e-3 in ln p (truncation ~1e-6, the frequencies' ~1e-8 rounding ~1e-5 of each
    # entry), steadier than the solver's own steps of 1e-4.
    J = np.column_stack([(residual(fit.x + h) - residual(fit.x - h)) / 2e-3
                         for h in 1e-3 * np.eye(len(free))])
    sv = np.linalg.svd(J, compute_uv=False)
    cond = float((sv[0] / sv[-1]) ** 2) if sv[-1] > 0 else math.inf
    warnings = []
    if F.size > plant.modes:
        warnings.append(f"{F.size} targets, but the scenario simulates {plant.modes} modes "
                        "(plant.modes): the others are fitted and not simulated")
    if len(free) > F.size:
        warnings.append(f"{len(free)} free parameters for {F.size} targets: at most "
                        f"{F.size} can be determined")
    JtJ = J.T @ J
    correlation = None
    se = [None] * len(free)
    if math.isfinite(cond) and cond < 1e14:
        cov = uncertainty**2 * np.linalg.inv(JtJ)
        d = np.sqrt(np.diag(cov))
        se = (p * d).tolist()
        correlation = (cov / np.outer(d, d)).tolist()
    if not cond < ILL_CONDITIONED:
        warnings.append(f"the targets cannot tell the free parameters apart (condition "
                        f"number of J^T J {cond:.3g}): only a combination of them is "
                        "determined; free fewer")
    if correlation is not None:
        for i in range(len(free)):
            for j in range(i + 1, len(free)):
                if abs(correlation[i][j]) > CORRELATED:
                    warnings.append(f"{keys[i]} and {keys[j]} cannot be told apart "
                                    f"(correlation {correlation[i][j]:+.4f})")
    # Within 1e-6 of a bound in ln p (1e-6 relative): the solver stops just inside.
    at_bound = [bool(x - a <= 1e-6 or b - x <= 1e-6)
                for x, a, b in zip(fit.x, lo, hi, strict=True)]
    for key, hit in zip(keys, at_bound, strict=True):
        if hit:
            warnings.append(f"{key} stopped at a bound: the targets want it beyond")
    return {
        "parameters": [{"key": f.key, "start": f.start, "estimate": float(v),
                        "change_percent": 100 * (float(v) / f.start - 1),
                        "bounds": [f.low, f.high], "standard_error": s, "at_bound": b}
                       for f, v, s, b in zip(free, p, se, at_bound, strict=True)],
        "frequencies": [{"mode": i + 1, "target_hz": float(t), "before_hz": float(b),
                         "after_hz": float(a), "residual_percent": 100 * float(a / t - 1)}
                        for i, (t, b, a) in enumerate(zip(F, before, after, strict=True))],
        "target_uncertainty": uncertainty,
        "condition_number": cond if math.isfinite(cond) else None,
        "correlation": correlation, "jacobian_singular_values": sv.tolist(),
        "warnings": warnings, "status": fit.message, "evaluations": int(fit.nfev),
    }
