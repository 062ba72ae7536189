"""Observers: the registry maps a scenario's ``observer.kind`` to a class."""

from smartbeam_cli.observers.base import Observer
from smartbeam_cli.observers.hosm import HOSMObserver
from smartbeam_cli.observers.kalman import KalmanObserver
from smartbeam_cli.observers.linear import LinearObserver
from smartbeam_cli.observers.luenberger import LuenbergerObserver

OBSERVERS = {"hosm": HOSMObserver, "luenberger": LuenbergerObserver, "kalman": KalmanObserver}

__all__ = ["OBSERVERS", "HOSMObserver", "KalmanObserver", "LinearObserver",
           "LuenbergerObserver", "Observer"]
