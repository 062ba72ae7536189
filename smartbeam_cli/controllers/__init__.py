"""Controllers: the registry maps a scenario's ``controller.kind`` to a class."""

from smartbeam_cli.controllers.base import Controller, OpenLoop
from smartbeam_cli.controllers.dsmc import ReachingLawDSMC

CONTROLLERS = {"dsmc": ReachingLawDSMC, "none": OpenLoop}

__all__ = ["CONTROLLERS", "Controller", "OpenLoop", "ReachingLawDSMC"]
