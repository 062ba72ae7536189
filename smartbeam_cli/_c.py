"""C99 text helpers for the blocks' exported steps: literals, constant arrays, min/max.

Each block writes its own C form (beside its plain step and its compiled lane step);
:mod:`smartbeam_cli.export` composes them. A number is written so that the C compiler
reads back exactly the double (17 significant digits) or the float (9, with ``f``)
that smartbeam computed. This module may import numpy and math only.
"""

from __future__ import annotations

import math

import numpy as np

#: C type of each precision.
TYPES = {"double": "double", "single": "float"}


def literal(x: float, precision: str = "double") -> str:
    """``x`` as a C literal of the precision's type, read back exactly."""
    x = float(x)
    if math.isnan(x):
        return "NAN"
    if math.isinf(x):
        return "INFINITY" if x > 0 else "-INFINITY"
    if precision == "single":
        text = repr(float(np.float32(x)))
        return (text if ("e" in text or "." in text) else text + ".0") + "f"
    text = repr(x)
    return text if ("e" in text or "." in text) else text + ".0"


def array(name: str, values, precision: str = "double") -> str:
    """A ``static const`` array definition of ``values`` (1-D, or 2-D as rows)."""
    a = np.asarray(values, dtype=float)
    kind = TYPES[precision]
    if a.ndim == 1:
        body = ", ".join(literal(v, precision) for v in a)
        return f"static const {kind} {name}[{a.size}] = {{{body}}};"
    rows = ",\n    ".join("{" + ", ".join(literal(v, precision) for v in row) + "}" for row in a)
    return f"static const {kind} {name}[{a.shape[0]}][{a.shape[1]}] = {{\n    {rows}}};"


def dot(row: str, vec: str, count: int, target: str) -> str:
    """``target = row[0]*vec[0]; target += row[q]*vec[q] ...``: summed left to right.

    The order of the compiled loop (:mod:`smartbeam_cli._kernel`), so that the exported
    step computes the same numbers as the engines.
    """
    return (f"{target} = {row}[0] * {vec}[0];\n"
            f"    for (q = 1; q < {count}; ++q) {target} += {row}[q] * {vec}[q];")


#: Python's ``max(a, b)`` and ``min(a, b)`` (the first argument unless the second is
#: strictly beyond it), which the engines use for the limits; C's fmax/fmin differ on NaN.
MINMAX = ("#define SB_MAX(a, b) ((b) > (a) ? (b) : (a))\n"
          "#define SB_MIN(a, b) ((b) < (a) ? (b) : (a))")
