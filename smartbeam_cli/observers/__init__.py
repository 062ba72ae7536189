"""Observers: the registry maps a scenario's ``observer.kind`` to a class."""

from smartbeam_cli.observers.base import Observer
from smartbeam_cli.observers.hosm import HOSMObserver
from smartbeam_cli.observers.luenberger import LuenbergerObserver

OBSERVERS = {"hosm": HOSMObserver, "luenberger": LuenbergerObserver}

__all__ = ["OBSERVERS", "HOSMObserver", "LuenbergerObserver", "Observer"]
