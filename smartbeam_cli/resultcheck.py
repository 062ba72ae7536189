"""The change detector's rules: does a reproduction say what another says, up to the CPU.

``smartbeam reproduce --check`` and ``tests/test_reproduce.py`` compare a fresh
reproduction with a committed one by these rules. Every file of the reference is
compared and every mismatch is reported (none stops the comparison). This module reads
the two folders it is given and writes nothing; it imports nothing of smartbeam's but
its errors.

Why rules, not equality: the same code on another CPU rounds differently in the last
bit (OpenBLAS picks its kernels per CPU, numpy dispatches its math per instruction set,
LAPACK's eigen and Riccati solvers follow), and docs/testing.md records by how much,
measured by ``benchmarks/cpu_spread.py`` under emulated machines. Two kinds of number:

- **deterministic**: loops that are linear or smooth (the paper's six cases, the
  Kalman/LQR baselines, the physical beam). A last-bit change stays a last-bit change,
  so they are compared to a relative tolerance a hundred or more times the spread
  measured across machines, and still far below what a real change of the code moves.
- **Monte-Carlo statistics of switching loops** (``hardware.csv``): a quantiser, an
  actuator limit or a gate switches on the state, so a last-bit difference flips a
  level, and the realisation then follows another trajectory; its mean over the
  realisations moves within its standard error. These are compared within
  :data:`K_SIGMA` standard errors of the difference, from both files' ``*_sem``
  columns.

A number that is NaN in one file and not in the other, a text cell that differs, a
missing or extra column, row or file is always a mismatch.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from smartbeam_cli.errors import SmartbeamError

#: Standard errors within which a Monte-Carlo mean may move (two-sided; for a normal
#: difference 6e-5 per comparison, and the realisations of two machines are strongly
#: correlated, which makes the bound conservative).
K_SIGMA = 4.0


@dataclass(frozen=True)
class Rule:
    """How the numbers of one file are compared.

    Attributes
    ----------
    rtol : float
        Relative tolerance: ``|got - want| <= rtol * (|want| + scale)``, with ``scale``
        one thousandth of the column's largest magnitude, so that a value near 0 in a
        column of large values (a dB change near 0) is held to the column's scale.
    statistical : bool
        ``*_mean`` columns are compared within ``K_SIGMA`` standard errors (their
        ``*_sem`` columns), and the ``*_sem`` columns within ``K_SIGMA`` standard errors
        of a standard error, ``sem / sqrt(2 (n - 1))`` (n: the ``realisations`` column);
        other columns by ``rtol``.
    reason : str
        Why, in a few words: printed with each mismatch.
    """

    rtol: float
    statistical: bool = False
    reason: str = ""


#: The paper's six cases with smooth or linear loops: identical to 10 digits across the
#: emulated machines (docs/testing.md); held to 1e-7.
_DETERMINISTIC = Rule(1e-7, reason="a deterministic loop: measured spread across machines "
                                   "< 1e-9 relative")
#: File -> rule. A file not listed is compared by _DETERMINISTIC.
RULES = {
    "beyond_the_paper.csv": Rule(1e-6, reason="Riccati designs (LAPACK): measured spread "
                                              "6e-9 relative"),
    "physical.csv": Rule(1e-5, reason="the beam's eigenvectors (LAPACK) and a diverging "
                                      "loop: measured spread 1e-7 relative"),
    "calibration.csv": Rule(1e-3, reason="least-squares fits of finite-element frequencies "
                                         "(LAPACK eigh, ~1e-8): measured spread 2e-5 in the "
                                         "estimates, 3e-4 in the small residuals"),
    "physical_calibrated.csv": Rule(1e-5, reason="as physical.csv, on the calibrated beam"),
    "tuned.csv": Rule(1e-6, reason="Monte-Carlo means at the points Optuna's TPE chose, "
                                   "which reads the values only through their order; "
                                   "Riccati designs: measured spread 6e-9 relative"),
    "hardware.csv": Rule(1e-6, statistical=True,
                         reason="quantisers, limits and gates switch on the state: "
                                "Monte-Carlo means, compared by their standard errors"),
}
#: Files compared as text only where they are not numbers (REPORT.md and the figures are
#: made from the tables compared here).
SKIPPED_SUFFIXES = (".md", ".png", ".svg")


@dataclass(frozen=True)
class Mismatch:
    """One difference: where, the two values, what the rule allowed, and why that rule."""

    file: str
    row: str
    column: str
    got: object
    want: object
    allowed: str
    reason: str

    def line(self) -> str:
        """One line for a person."""
        return (f"{self.file} [{self.row}] {self.column}: {self.got} vs {self.want} "
                f"(allowed {self.allowed}; {self.reason})")


def compare_folders(got: Path, want: Path) -> tuple[list[str], list[Mismatch]]:
    """Compare every table of ``want`` with the file of the same name in ``got``.

    Returns
    -------
    compared : list of str
        The names of the files compared.
    mismatches : list of Mismatch
        Every difference beyond its file's rule, in file order.

    Raises
    ------
    SmartbeamError
        ``want`` holds no table to compare.
    """
    got, want = Path(got), Path(want)
    names = sorted(p.name for p in want.iterdir() if p.is_file()
                   and p.suffix in (".csv", ".json") and not p.name.startswith("."))
    if not names:
        raise SmartbeamError("holds no table of a reproduction (*.csv, *.json) to compare",
                             source=str(want))
    out: list[Mismatch] = []
    for name in names:
        if not (got / name).is_file():
            out.append(Mismatch(name, "", "", "missing", "present", "the file", "every file"))
            continue
        if name.endswith(".json"):
            out += compare_json(name, json.loads((got / name).read_text(encoding="utf-8")),
                                json.loads((want / name).read_text(encoding="utf-8")))
        else:
            import pandas as pd

            out += compare_frames(name, pd.read_csv(got / name), pd.read_csv(want / name))
    return names, out


def _rule(name: str) -> Rule:
    # A table's JSON twin (table3.json) follows its CSV's rule.
    stem = name.removesuffix(".json").removesuffix(".csv")
    return RULES.get(stem + ".csv", _DETERMINISTIC)


def _close(a: float, b: float, rtol: float, scale: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= rtol * (abs(b) + 1e-3 * scale)


def compare_frames(name: str, got, want) -> list[Mismatch]:
    """Compare two tables (pandas DataFrames) cell by cell by ``name``'s rule."""
    import numpy as np
    import pandas as pd

    rule = _rule(name)
    if list(got.columns) != list(want.columns):
        return [Mismatch(name, "", "columns", list(got.columns), list(want.columns),
                         "the same columns", "every column")]
    if len(got) != len(want):
        return [Mismatch(name, "", "rows", len(got), len(want), "the same rows", "every row")]
    numeric = {c for c in want.columns if pd.api.types.is_numeric_dtype(want[c])
               and not pd.api.types.is_bool_dtype(want[c])}
    keys = [c for c in want.columns if c not in numeric][:3]

    def label(i: int) -> str:
        return ", ".join(str(want[c].iloc[i]) for c in keys) if keys else f"row {i}"

    out = []
    for col in want.columns:
        if col not in numeric:
            for i, (a, b) in enumerate(zip(got[col].astype(str), want[col].astype(str),
                                           strict=True)):
                if a != b:
                    out.append(Mismatch(name, label(i), col, a, b, "the same text",
                                        "text is exact"))
            continue
        a = pd.to_numeric(got[col], errors="coerce").to_numpy(float)
        b = want[col].to_numpy(float)
        finite = b[np.isfinite(b)]
        scale = float(np.abs(finite).max()) if finite.size else 0.0
        for i in range(len(b)):
            ok, allowed = _cell(rule, col, i, a[i], b[i], scale, got, want)
            if not ok:
                out.append(Mismatch(name, label(i), col, f"{a[i]:.10g}", f"{b[i]:.10g}",
                                    allowed, rule.reason))
    return out


def _cell(rule: Rule, col: str, i: int, a: float, b: float, scale: float, got, want):
    """(within the rule, what was allowed) for one numeric cell."""
    if rule.statistical and (col.endswith("_mean") or col.endswith("_sem")
                             or col == "attenuation_change_db"):
        stem = col.removesuffix("_mean").removesuffix("_sem")
        sem_col = f"{stem}_sem"
        if sem_col in want.columns and sem_col in got.columns:
            sa, sb = float(got[sem_col].iloc[i]), float(want[sem_col].iloc[i])
            if math.isnan(a) or math.isnan(b) or math.isnan(sa) or math.isnan(sb):
                return _close(a, b, rule.rtol, scale), f"rtol {rule.rtol:g} (no standard error)"
            sigma = math.hypot(sa, sb)
            if col.endswith("_sem"):
                n = float(want["realisations"].iloc[i]) if "realisations" in want else 2.0
                sigma /= math.sqrt(2.0 * max(n - 1.0, 1.0))
            bound = K_SIGMA * sigma + rule.rtol * (abs(b) + 1e-3 * scale)
            return abs(a - b) <= bound, f"{K_SIGMA:g} standard errors = {bound:.3g}"
    return _close(a, b, rule.rtol, scale), f"rtol {rule.rtol:g}"


def compare_json(name: str, got, want, path: str = "") -> list[Mismatch]:
    """Compare two JSON documents: the same structure and text, numbers by ``name``'s rule."""
    rule = _rule(name)
    where = path or "document"
    if isinstance(want, dict):
        if not isinstance(got, dict) or sorted(got) != sorted(want):
            return [Mismatch(name, where, "keys", sorted(got) if isinstance(got, dict) else got,
                             sorted(want), "the same keys", "structure is exact")]
        return [m for k in want for m in compare_json(name, got[k], want[k], f"{path}.{k}"
                                                      if path else str(k))]
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            return [Mismatch(name, where, "length", len(got) if isinstance(got, list) else got,
                             len(want), "the same length", "structure is exact")]
        return [m for j, (g, w) in enumerate(zip(got, want, strict=True))
                for m in compare_json(name, g, w, f"{path}[{j}]")]
    number = (int, float)
    if isinstance(want, number) and not isinstance(want, bool):
        if isinstance(got, number) and not isinstance(got, bool) and _close(
                float(got), float(want), rule.rtol, abs(float(want))):
            return []
        return [Mismatch(name, where, "", got, want, f"rtol {rule.rtol:g}", rule.reason)]
    if got != want:
        return [Mismatch(name, where, "", got, want, "the same value", "text is exact")]
    return []
