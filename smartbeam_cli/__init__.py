"""smartbeam: active vibration control of piezo-actuated smart structures.

The Python API (:mod:`smartbeam_cli.api`; its documented import is ``import smartbeam``):
``load`` a scenario (a path, a mapping or
YAML text, with ``--set``-style overrides), ``run`` it (a :class:`~.api.Run` with
``.metrics``, ``.to_pandas()``, ``.plot()``, ``.design``), ``run_many`` seeds and grid
points as one batch (a pandas DataFrame), ``tune`` scenario fields with Optuna.

The library is organised one module per block of the loop: :mod:`.plant`,
:mod:`.sensors`, :mod:`.fusion`, :mod:`.observers`, :mod:`.controllers`,
:mod:`.actuator`, :mod:`.adc`, :mod:`.faults`, :mod:`.excitation`, :mod:`.metrics`,
composed by :mod:`.engine` (and its compiled twin :mod:`.batch`). The scenario layer
(:mod:`.scenario`, :mod:`.experiment`) turns a YAML file into those blocks; the CLI
(:mod:`.cli`) is a thin shell around both.
"""

__version__ = "0.1.0"

# Not export: that name is the module smartbeam_cli.export (`import smartbeam as sb` has
# the function sb.export).
__all__ = ["Design", "Run", "Tuned", "__version__", "design", "load", "run", "run_many",
           "tune"]


def __getattr__(name):
    # Imported on first use: `smartbeam --help` must not pay for numpy and scipy.
    if name in ("Design", "Run", "Tuned", "design", "load", "run", "run_many", "tune"):
        from smartbeam_cli import api

        return getattr(api, name)
    raise AttributeError(f"module 'smartbeam_cli' has no attribute {name!r}")


def __dir__() -> list[str]:
    # Tab completion lists the lazily loaded names too.
    return sorted(set(globals()) | set(__all__))
