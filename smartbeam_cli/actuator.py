r"""The actuation path from the controller to the plant: computation delay, rate limit, saturation.

A digital controller's command ``u_cmd(k)`` (V) reaches the piezo amplifier ``delay``
whole samples later; the amplifier then follows it at most ``slew_rate`` V/s and
saturates at ``u_max`` V:

.. math::

    u(k) = \mathrm{clip}\Big(\mathrm{clip}\big(u_{cmd}(k - \delta),\;
           u(k-1) - \tau \dot u_{max},\; u(k-1) + \tau \dot u_{max}\big),\;
           -u_{max},\; u_{max}\Big)

with :math:`u_{cmd}(j) = 0` for :math:`j < 0` and :math:`u(-1) = 0`. Both the plant
and the observer's model get the applied ``u(k)``: the controller knows what it
commanded and what its amplifier does with it. A sample is *at a limit* when
``u(k)`` differs from the delayed command (metric ``saturation_fraction``).

:class:`Actuation` holds the parameters and the plain step; :func:`actuation_lanes` is
the same step over the compiled loop's lanes (numba source, compiled by
:mod:`smartbeam_cli._kernel`); :meth:`Actuation.c_limits` the limits in C for ``smartbeam
export``, which applies them to the command before the delay
(:mod:`smartbeam_cli.digital`: the same u(k)). This module may import numpy, math and
:mod:`smartbeam_cli._c` only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from smartbeam_cli._c import literal


@dataclass
class Actuation:
    """Delay and limits of the actuation path (module docstring).

    Parameters
    ----------
    tau : float
        Sampling interval, s.
    u_max : float
        Saturation, V (``inf``: none).
    slew_rate : float
        Largest ``|du/dt|``, V/s (``inf``: none).
    delay : int
        Whole samples between measurement and actuation (0: the command of sample k
        acts at sample k).
    """

    tau: float
    u_max: float = math.inf
    slew_rate: float = math.inf
    delay: int = 0

    @property
    def limited(self) -> bool:
        """Whether any limit acts."""
        return math.isfinite(self.u_max) or math.isfinite(self.slew_rate)

    @property
    def step_bound(self) -> float:
        """Largest change of u in one sample, V (``inf`` without a rate limit)."""
        return self.slew_rate * self.tau

    def limit(self, u_cmd: float, last: float) -> float:
        """The limited command, V: ``u_cmd`` rate-limited about ``last``, then saturated.

        ``last`` is the previous limited command. The plain step of the limits
        (:mod:`smartbeam_cli.digital` applies it before the delay).
        """
        du = self.step_bound
        v = min(max(u_cmd, last - du), last + du)
        return min(max(v, -self.u_max), self.u_max)

    def c_limits(self, precision: str = "double") -> str:
        """The limits in C: ``cmd`` from ``s->u_command`` and the last limited ``s->v_last``.

        Only the limits that act are written (no code for a feature not used).
        """
        code = "    cmd = s->u_command;\n"
        if math.isfinite(self.slew_rate):
            du = literal(self.step_bound, precision)
            code += ("    /* Rate limit (smartbeam_cli.actuator). */\n"
                     f"    cmd = SB_MIN(SB_MAX(cmd, s->v_last - {du}), s->v_last + {du});\n")
        if math.isfinite(self.u_max):
            um = literal(self.u_max, precision)
            code += ("    /* Saturation (smartbeam_cli.actuator). */\n"
                     f"    cmd = SB_MIN(SB_MAX(cmd, -{um}), {um});\n")
        return code + "    s->v_last = cmd;\n"


def actuation_lanes(S, L, U_CMD, U, SAT, ubuf, k, delay, du, u_max):
    """Every lane's applied ``U`` from its command ``U_CMD`` (rows of ``S``; ``U`` holds u(k-1)).

    ``ubuf`` (max(delay, 1), lanes) is the ring of queued commands; ``SAT`` counts the
    samples at a limit.
    """
    slot = k % delay if delay > 0 else 0
    for ln in range(L):
        cmd = S[U_CMD, ln]
        if delay > 0:
            delayed = ubuf[slot, ln]
            ubuf[slot, ln] = cmd
        else:
            delayed = cmd
        last = S[U, ln]
        u = min(max(delayed, last - du), last + du)
        u = min(max(u, -u_max), u_max)
        if u != delayed:
            S[SAT, ln] += 1.0
        S[U, ln] = u


def max_abs_warning(max_abs_u: float, threshold: float = 200.0) -> str | None:
    """The warning for an unlimited actuator whose peak drive exceeds ``threshold`` V."""
    if np.isfinite(max_abs_u) and max_abs_u > threshold:
        return (f"peak control {max_abs_u:.4g} V exceeds {threshold:g} V, a typical piezo "
                "amplifier's range, and nothing limits it: add controller.limits: {u_max: ...}")
    return None
