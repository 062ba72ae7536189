"""The controller interface shared by every controller kind."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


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


class OpenLoop(Controller):
    """No control: ``u = 0`` (the paper's Fig. 2)."""

    kind = "none"

    def control(self, x_hat, d_ff):
        return 0.0, float("nan")

    def design_report(self):
        return {"kind": "none", "checks": []}
