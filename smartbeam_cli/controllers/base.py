"""The controller interface shared by every controller kind.

The compiled loop (:mod:`smartbeam_cli._kernel`) runs every controller as one
step, :data:`STEP_FEEDBACK`: ``u = F x_hat + gamma sgn(c x_hat) + d_gain d_ff``
(a linear state feedback has ``gamma = 0``), or :data:`STEP_OPEN` (u = 0); see
:meth:`Controller.packing`; :func:`c_control` writes that step in C for ``smartbeam
export``. This module may import numpy and :mod:`smartbeam_cli._c` only.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from smartbeam_cli._c import array, dot, literal

#: The compiled loop's controller steps (see the module docstring).
STEP_OPEN, STEP_FEEDBACK = 0, 1


class Controller(ABC):
    """A discrete state-feedback controller.

    Attributes
    ----------
    kind : str
        The scenario's ``controller.kind`` (``"none"`` for no control).
    feedforward : {"none", "estimated", "measured"}
        Which disturbance signal the engine passes as ``d_ff`` to :meth:`control`.
    """

    kind: str = ""
    feedforward: str = "none"

    @abstractmethod
    def control(self, x_hat: np.ndarray, d_ff: float) -> tuple[float, float]:
        """Return ``(u(k), s(k))``: control input (V) and sliding variable (NaN if none)."""

    def design_report(self) -> dict:
        """Gains, eigenvalues and checks of the design."""
        return {}

    def packing(self, n: int) -> dict:
        """The controller as the compiled loop's step (module docstring).

        Returns
        -------
        dict
            ``step`` (a ``STEP_*`` code), ``c``, ``F`` (n,), ``gamma``, ``d_gain``
            and ``sliding`` (whether ``s = c x_hat`` is the controller's sliding
            variable, recorded as ``s``).
        """
        raise NotImplementedError(f"{type(self).__name__} has no compiled step")


class OpenLoop(Controller):
    """No control: ``u = 0`` (the paper's Fig. 2)."""

    kind = "none"

    def control(self, x_hat, d_ff):
        return 0.0, float("nan")

    def design_report(self):
        return {"kind": "none", "checks": []}

    def packing(self, n):
        return {"step": STEP_OPEN, "c": np.zeros(n), "F": np.zeros(n), "gamma": 0.0,
                "d_gain": 0.0, "sliding": False}


def c_control(pack: dict, feedforward: str, n: int, precision: str = "double") -> tuple[str, str]:
    """The controller's step (its ``packing()``) in C: (constants, code) setting ``s->u_command``.

    ``u = F x_hat + gamma sgn(c x_hat) + d_gain d_ff`` as the compiled loop sums it;
    ``d_ff`` is the argument ``d_measured`` (``feedforward: measured``) or the observer's
    estimate ``s->d_ff``; the sliding variable is kept in ``s->s``.
    """
    zero = literal(0.0, precision)
    if pack["step"] == STEP_OPEN:
        return "", f"    /* No control. */\n    s->u_command = {zero};\n"
    consts = [array("SB_F", np.asarray(pack["F"])[:n], precision)]
    code = "    /* The control law (smartbeam_cli.controllers). */\n"
    code += "    " + dot("SB_F", "xh", n, "ux") + "\n"
    law = "ux"
    if pack["sliding"]:
        consts.append(array("SB_C", np.asarray(pack["c"])[:n], precision))
        one = literal(1.0, precision)
        code += ("    " + dot("SB_C", "xh", n, "s->s") + "\n"
                 f"    sgn = s->s > 0 ? {one} : (s->s < 0 ? -{one} : {zero});\n")
        law += f" + {literal(pack['gamma'], precision)} * sgn"
    if feedforward != "none":
        d_ff = "d_measured" if feedforward == "measured" else "s->d_ff"
        law += f" + {literal(pack['d_gain'], precision)} * {d_ff}"
    return "\n".join(consts), code + f"    s->u_command = {law};\n"
