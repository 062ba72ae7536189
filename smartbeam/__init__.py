"""smartbeam: active vibration control of piezo-actuated smart structures.

The documented import of the Python API (``import smartbeam as sb``)::

    import smartbeam as sb
    r = sb.run("scenarios/fused_hosm.yaml", seed=3, overrides={"observer.lam": 12})
    r.metrics["attenuation_db"], r.to_pandas(), r.design.plant.Phi_tau
    table = sb.run_many("scenarios/fused_hosm.yaml", seeds=100,
                        grid={"observer.lam": [10, 14, 20]})

Every name here is :mod:`smartbeam_cli.api`'s (or its errors'), loaded on first use so
that importing this package costs nothing until a name is used; ``smartbeam_cli``
stays the package that holds the code, and ``import smartbeam_cli`` keeps working.
This module imports nothing else.
"""

from smartbeam_cli import __version__

#: The public names: the API's functions and results, and the errors it raises.
__all__ = [
    "Design",
    "DesignError",
    "Experiment",
    "Run",
    "ScenarioError",
    "SimulationError",
    "SimulationResult",
    "SmartbeamError",
    "Tuned",
    "__version__",
    "design",
    "export",
    "load",
    "run",
    "run_many",
    "to_control",
    "tune",
]

_FROM = {
    "load": "api", "run": "api", "design": "api", "Design": "api", "export": "api",
    "to_control": "api", "run_many": "api", "tune": "api", "Run": "api",
    "Tuned": "api", "Experiment": "experiment", "SimulationResult": "engine",
    "SmartbeamError": "errors", "ScenarioError": "errors", "DesignError": "errors",
    "SimulationError": "errors",
}


def __getattr__(name: str):
    module = _FROM.get(name)
    if module is None:
        raise AttributeError(f"module 'smartbeam' has no attribute {name!r}")
    from importlib import import_module

    value = getattr(import_module(f"smartbeam_cli.{module}"), name)
    globals()[name] = value  # the next look-up is a plain attribute
    return value


def __dir__() -> list[str]:
    # Tab completion in a notebook lists the lazily loaded names too.
    return sorted(set(globals()) | set(__all__))
