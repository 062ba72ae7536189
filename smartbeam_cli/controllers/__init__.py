"""Controllers: the registry maps a scenario's ``controller.kind`` to a class."""

from smartbeam_cli.controllers.base import Controller, OpenLoop
from smartbeam_cli.controllers.dsmc import ReachingLawDSMC
from smartbeam_cli.controllers.linear import LQR, StateFeedback

CONTROLLERS = {"dsmc": ReachingLawDSMC, "lqr": LQR, "state_feedback": StateFeedback,
               "none": OpenLoop}

__all__ = ["CONTROLLERS", "LQR", "Controller", "OpenLoop", "ReachingLawDSMC", "StateFeedback"]
